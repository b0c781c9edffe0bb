"""ACT / DexVLA HDF5 episodes, raw RGB and JPEG-compressed, into robot steps.

Frame bounds: raw RGB frames stored as JPEG q95 4:4:4 must reach PSNR > 40 dB; compressed
frames must be stored byte for byte as the recorder's JPEG (q95 4:2:0, so > 30 dB against the
raw frame), without ACT's zero padding.
"""

from __future__ import annotations

import sys

import pytest

from ovla_data.capture.robot import UnknownCameraError, capture_robot
from ovla_data.capture.robot.hdf5 import DEFAULT_FPS
from ovla_data.errors import MissingDependencyError
from ovla_data.shards import read_manifest
from ovla_data.validate import validate_shard_set

from robot_datasets import (
    TASKS,
    build_hdf5,
    check_frames,
    check_hf_images,
    encode_jpeg,
    read_rows,
)

RAW_PSNR = 40.0
RECORDED_JPEG_PSNR = 30.0


@pytest.fixture(scope="module", autouse=True)
def _needs_h5py():
    pytest.importorskip("h5py")


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    return build_hdf5(tmp_path_factory.mktemp("act") / "act_raw")


@pytest.fixture(scope="module")
def compressed(tmp_path_factory):
    return build_hdf5(tmp_path_factory.mktemp("act") / "act_jpeg", compress=True)


@pytest.mark.parametrize("kind", ["raw", "compressed"])
def test_episodes_become_steps_with_qpos_action_and_instruction(kind, raw, compressed, tmp_path):
    built = raw if kind == "raw" else compressed
    summary = capture_robot(built.root, tmp_path / "out", workers=1)
    assert (summary.source_format, summary.episodes, summary.steps) == ("hdf5", 2, 22)
    assert summary.cameras == ["cam_high", "cam_right_wrist"]
    assert summary.annotated_camera == "cam_right_wrist"
    assert validate_shard_set(summary.out).ok
    rows = read_rows(summary.out)
    check_frames(rows, built, RAW_PSNR if kind == "raw" else RECORDED_JPEG_PSNR)
    row = next(r for r in rows if (r["episode_id"], r["frame_index"]) == ("episode_1", 4))
    assert row["state"] == pytest.approx([1.04, 1.041, 1.042, 1.043])
    assert row["action"] == pytest.approx([0.96, 0.961, 0.962, 0.963])
    assert row["timestamp"] == pytest.approx(4 / DEFAULT_FPS)
    assert (row["instruction"], row["object"]) == (TASKS[1], "banana")
    if kind == "compressed":  # the recorder's JPEG bytes, padding cut off
        for r in rows:
            for camera, image in zip(r["cameras"], r["images"], strict=True):
                source = built.frames[(r["episode_id"], camera)][r["frame_index"]]
                assert image["bytes"] == encode_jpeg(source)
    info = read_manifest(summary.out).info
    assert (info["source_format"], info["fps"]) == ("hdf5", DEFAULT_FPS)
    assert info["annotated_camera"] == "cam_right_wrist"


def test_every_reads_only_the_kept_steps(raw, tmp_path):
    rows = read_rows(capture_robot(raw.root, tmp_path / "out", every=4, workers=1,
                                   cameras=["cam_high"]).out)
    assert [(r["episode_id"], r["frame_index"]) for r in rows] == [
        ("episode_0", 0), ("episode_0", 4), ("episode_0", 8),
        ("episode_1", 0), ("episode_1", 4), ("episode_1", 8)]
    check_frames(rows, raw, RAW_PSNR)


def test_one_file_and_no_language_is_flagged_not_guessed(tmp_path):
    built = build_hdf5(tmp_path / "act", lengths=(5,), language=False)
    summary = capture_robot(built.root / "episode_0.hdf5", tmp_path / "out", workers=1)
    assert summary.flagged_episodes == ["episode_0"]
    row = read_rows(summary.out)[0]
    assert (row["instruction"], row["object"], row["flags"]) == ("", None,
                                                                 ["unparsed_instruction"])


def test_a_corrupt_file_is_quarantined(raw, tmp_path):
    import shutil

    root = shutil.copytree(raw.root, tmp_path / "act")
    (root / "episode_2.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    summary = capture_robot(root, tmp_path / "out", workers=1)
    assert (summary.episodes, summary.steps) == (2, 22)
    (entry,) = summary.quarantine
    assert entry.path.endswith("episode_2.hdf5") and entry.reason


def test_unknown_camera_lists_the_file_cameras(raw, tmp_path):
    with pytest.raises(UnknownCameraError, match="has: cam_high, cam_right_wrist"):
        capture_robot(raw.root, tmp_path / "out", cameras=["cam_left"])


def test_missing_h5py_names_the_extra(raw, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'ovla-data\[hdf5\]'"):
        capture_robot(raw.root, tmp_path / "out")


def test_hf_datasets_decodes_the_image_lists(compressed, tmp_path):
    pytest.importorskip("datasets")
    summary = capture_robot(compressed.root, tmp_path / "out", workers=1)
    check_hf_images(summary.out, cameras=2)

"""LeRobot v3.0 (AV1, multi-episode files) and v2.1 (H.264, parquet images) into robot steps.

Frame bounds: decoded video frames (AV1 and H.264 encoded at CRF 20/16, 4:2:0), stored as
JPEG q95 4:4:4, must reach PSNR > 30 dB against the source frame and beat its neighbours by
3 dB; parquet PNG images must be stored byte for byte.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from ovla_data.capture.robot import (
    NoEpisodesError,
    RobotDatasetError,
    UnknownCameraError,
    UnsupportedDatasetError,
    capture_robot,
)
from ovla_data.capture.robot import video as video_module
from ovla_data.records import make_sample_id
from ovla_data.shards import MANIFEST_NAME, read_manifest
from ovla_data.validate import validate_shard_set

from robot_datasets import (
    FPS,
    TASKS,
    build_lerobot,
    check_frames,
    check_hf_images,
    encode_png,
    encode_video,
    read_rows,
    truncate,
)

VIDEO_PSNR = 30.0


@pytest.fixture(scope="module")
def v3(tmp_path_factory):
    return build_lerobot(tmp_path_factory.mktemp("v3") / "pick_place", "v3.0", codec="av1")


@pytest.fixture(scope="module")
def v21(tmp_path_factory):
    return build_lerobot(tmp_path_factory.mktemp("v21") / "pick_v21", "v2.1", codec="h264",
                         videos=("right",), images=("wrist",))


@pytest.fixture(scope="module")
def v3_out(v3, tmp_path_factory):
    out = tmp_path_factory.mktemp("v3-out") / "steps"
    summary = capture_robot(v3.root, out, workers=1)
    return summary, read_rows(out)


def copy_dataset(built, tmp_path: Path) -> Path:
    return Path(shutil.copytree(built.root, tmp_path / built.root.name))


def test_v3_av1_rows_hold_the_right_frames_states_and_objects(v3, v3_out):
    summary, rows = v3_out
    assert (summary.source_format, summary.episodes, summary.steps) == ("lerobot-v3.0", 3, 36)
    assert summary.cameras == ["left", "right"] and summary.annotated_camera == "right"
    assert summary.flagged_episodes == ["episode_000002"]
    assert validate_shard_set(summary.out).ok
    check_frames(rows, v3, VIDEO_PSNR)
    by_id = {(r["episode_id"], r["frame_index"]): r for r in rows}
    first = by_id[("episode_000001", 3)]
    assert first["instruction"] == TASKS[1]
    assert (first["object"], first["object_from"], first["flags"]) == ("banana", "instruction",
                                                                       [])
    assert first["state"] == pytest.approx([1.03, 1.031, 1.032], abs=1e-6)
    assert first["action"] == pytest.approx([0.97, 0.971], abs=1e-6)
    assert first["timestamp"] == pytest.approx(0.3)
    assert first["annotated_camera"] == "right"
    assert first["sample_id"] == make_sample_id("robot", "pick_place", "episode_000001", "3")
    unparsed = by_id[("episode_000002", 0)]
    assert (unparsed["object"], unparsed["object_from"]) == (None, "none")
    assert unparsed["flags"] == ["unparsed_instruction"]
    info = read_manifest(summary.out).info
    assert info["annotated_camera"] == "right" and info["source_format"] == "lerobot-v3.0"
    assert info["fps"] == FPS and info["cameras"] == ["left", "right"]


def test_v21_h264_with_parquet_png_images(v21, tmp_path):
    summary = capture_robot(v21.root, tmp_path / "out", workers=1)
    rows = read_rows(summary.out)
    assert (summary.source_format, summary.episodes, summary.steps) == ("lerobot-v2.1", 3, 36)
    assert summary.cameras == ["right", "wrist"]
    assert validate_shard_set(summary.out).ok
    check_frames(rows, v21, VIDEO_PSNR)
    for row in rows:  # PNG bytes from the parquet are stored as they are
        source = v21.frames[(row["episode_id"], "wrist")][row["frame_index"]]
        assert row["images"][1]["bytes"] == encode_png(source)
    assert [r["instruction"] for r in rows if r["frame_index"] == 0] == list(TASKS)


def test_hf_datasets_decodes_the_image_lists(v3_out):
    pytest.importorskip("datasets")
    check_hf_images(v3_out[0].out, cameras=2)


def test_every_seeks_in_multi_episode_files_and_keeps_the_right_frames(tmp_path, monkeypatch):
    built = build_lerobot(tmp_path / "long", "v3.0", lengths=(60, 60), codec="av1",
                          videos=("right",))
    decoded = []
    read = video_module._OpenCvReader.read
    monkeypatch.setattr(video_module._OpenCvReader, "read",
                        lambda self: decoded.append(1) or read(self))
    summary = capture_robot(built.root, tmp_path / "out", every=30, workers=1)
    rows = read_rows(summary.out)
    assert [(r["episode_id"], r["frame_index"]) for r in rows] == [
        ("episode_000000", 0), ("episode_000000", 30),
        ("episode_000001", 0), ("episode_000001", 30)]
    check_frames(rows, built, VIDEO_PSNR)
    assert len(decoded) < 30, "seeking should skip most of the 120 frames"


@pytest.mark.parametrize("index_name", ["task", None])
def test_v3_task_text_is_the_tasks_index(tmp_path, index_name):
    built = build_lerobot(tmp_path / "ds", "v3.0", lengths=(4, 4), codec="av1",
                          videos=("right",), tasks_column=index_name)
    rows = read_rows(capture_robot(built.root, tmp_path / "out", workers=1).out)
    assert {r["instruction"] for r in rows} == {TASKS[0], TASKS[1]}


@pytest.mark.parametrize(("version", "fix"), [
    ("v2.0", "convert_dataset_v21_to_v30"),
    ("v1.6", "convert it with lerobot"),
    ("v4.0", "update ovla-data"),
    (None, "convert it with lerobot"),
])
def test_other_versions_are_refused_with_the_fix(v3, tmp_path, version, fix):
    root = copy_dataset(v3, tmp_path)
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = version
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(UnsupportedDatasetError, match=fix) as err:
        capture_robot(root, tmp_path / "out")
    assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("missing", ["meta/info.json", "meta/tasks.parquet", "meta/episodes"])
def test_missing_metadata_is_a_named_error(v3, tmp_path, missing):
    root = copy_dataset(v3, tmp_path)
    target = root / missing
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(UnsupportedDatasetError, match=missing.split("/")[-1]):
        capture_robot(root, tmp_path / "out")


def test_unknown_cameras_list_the_available_ones(v3, tmp_path):
    with pytest.raises(UnknownCameraError, match="'front'; .* has: left, right"):
        capture_robot(v3.root, tmp_path / "a", cameras=["front"])
    with pytest.raises(UnknownCameraError, match="has: left, right"):
        capture_robot(v3.root, tmp_path / "b", annotate_camera="front")
    with pytest.raises(UnknownCameraError, match="not among the chosen cameras"):
        capture_robot(v3.root, tmp_path / "c", cameras=["left"], annotate_camera="right")


def test_full_feature_keys_choose_cameras_and_the_default_says_why(v3, tmp_path):
    summary = capture_robot(v3.root, tmp_path / "out", cameras=["observation.images.left"],
                            every=7, workers=1)
    assert summary.cameras == ["left"] and summary.annotated_camera == "left"
    assert "no camera name contains 'right'" in summary.annotated_camera_reason
    rows = read_rows(summary.out)
    assert {r["frame_index"] for r in rows} == {0, 7}
    assert all(r["cameras"] == ["left"] and r["annotated_camera"] == "left" for r in rows)


def test_a_missing_video_quarantines_its_episode_and_the_run_goes_on(v3, tmp_path):
    root = copy_dataset(v3, tmp_path)
    (root / "videos/observation.images.right/chunk-000/file-001.mp4").unlink()
    summary = capture_robot(root, tmp_path / "out", workers=1)
    assert (summary.episodes, summary.steps) == (2, 26)
    (entry,) = read_manifest(summary.out).quarantine
    assert entry.path.endswith("episode_000002") and "file-001.mp4" in entry.reason
    assert "missing" in entry.reason
    assert validate_shard_set(summary.out).ok
    # only the cameras asked for matter
    assert capture_robot(root, tmp_path / "left", cameras=["left"], workers=1).episodes == 3
    with pytest.raises(RobotDatasetError, match="strict"):
        capture_robot(root, tmp_path / "strict", strict=True)
    assert not (tmp_path / "strict" / MANIFEST_NAME).exists()


@pytest.mark.parametrize("faststart", [True, False], ids=["index-first", "index-lost"])
def test_a_truncated_video_is_quarantined_with_the_reason(v21, tmp_path, faststart):
    root = copy_dataset(v21, tmp_path)
    video = root / "videos/chunk-000/observation.images.right/episode_000001.mp4"
    encode_video(video, v21.frames[("episode_000001", "right")], "h264", faststart=faststart)
    truncate(video, 0.5)
    summary = capture_robot(root, tmp_path / "out", workers=1)
    assert (summary.episodes, summary.steps) == (2, 24)
    (entry,) = summary.quarantine
    assert entry.path.endswith("episode_000001")
    assert ("truncated" in entry.reason) and "episode_000001.mp4" in entry.reason
    assert validate_shard_set(summary.out).ok
    assert {r["episode_id"] for r in read_rows(summary.out)} == {"episode_000000",
                                                                 "episode_000002"}


def test_strict_stops_at_a_video_that_breaks_while_decoding(v21, tmp_path):
    root = copy_dataset(v21, tmp_path)
    video = root / "videos/chunk-000/observation.images.right/episode_000002.mp4"
    encode_video(video, v21.frames[("episode_000002", "right")], "h264", faststart=True)
    truncate(video, 0.5)
    with pytest.raises(RobotDatasetError, match="episode_000002.*strict"):
        capture_robot(root, tmp_path / "out", strict=True, workers=1)
    assert not (tmp_path / "out").exists()


def test_when_every_episode_breaks_while_decoding_nothing_is_written(v21, tmp_path):
    root = copy_dataset(v21, tmp_path)
    for video in (root / "videos").rglob("*.mp4"):
        truncate(video, 0.3)
    (tmp_path / "out").mkdir()
    with pytest.raises(NoEpisodesError, match=r"episode_000000.*episode_000002"):
        capture_robot(root, tmp_path / "out", workers=2)
    assert list((tmp_path / "out").iterdir()) == []


def test_no_readable_episode_is_an_error_and_writes_nothing(v3, tmp_path):
    root = copy_dataset(v3, tmp_path)
    shutil.rmtree(root / "videos")
    with pytest.raises(NoEpisodesError, match="no readable episode"):
        capture_robot(root, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_object_map_overrides_the_instruction(v3, tmp_path):
    mapping = tmp_path / "objects.json"
    mapping.write_text(json.dumps({"episode_000002": "toy hand", "0": "mug"}))
    rows = read_rows(capture_robot(v3.root, tmp_path / "out", object_map=mapping, every=5,
                                   cameras=["right"], workers=1).out)
    objects = {r["episode_id"]: (r["object"], r["object_from"], r["flags"]) for r in rows}
    assert objects == {"episode_000000": ("mug", "map", []),
                       "episode_000001": ("banana", "instruction", []),
                       "episode_000002": ("toy hand", "map", [])}
    mapping.write_text(json.dumps({"episode_000009": "cup"}))
    with pytest.raises(RobotDatasetError, match="episode_000009"):
        capture_robot(v3.root, tmp_path / "bad", object_map=mapping)


def test_a_process_pool_writes_the_same_rows(v3, v3_out, tmp_path):
    summary = capture_robot(v3.root, tmp_path / "pool", workers=2)
    pooled = read_rows(summary.out)
    assert [r["sample_id"] for r in pooled] == [r["sample_id"] for r in v3_out[1]]
    assert [r["images"] for r in pooled] == [r["images"] for r in v3_out[1]]


def test_pyav_decodes_when_opencv_cannot(v3, tmp_path, monkeypatch):
    pytest.importorskip("av")

    def refuse(self, path):
        raise video_module.VideoError(f"OpenCV cannot open {path}")

    monkeypatch.setattr(video_module._OpenCvReader, "__init__", refuse)
    summary = capture_robot(v3.root, tmp_path / "out", workers=1)
    assert summary.decoder == "pyav" and summary.steps == 36
    assert read_manifest(summary.out).info["decoder"] == "pyav"
    check_frames(read_rows(summary.out), v3, VIDEO_PSNR)

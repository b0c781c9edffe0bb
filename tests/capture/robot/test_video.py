"""Sidecar episodes (video files and frame folders) and the frame decoder every format uses.

Frame bounds: H.264 video frames (CRF 16, 4:2:0) stored as JPEG q95 4:4:4 must reach PSNR
> 30 dB and beat the neighbouring source frames by 3 dB; PNG frames are stored byte for byte.
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from ovla_data.capture.robot import NoEpisodesError, capture_robot
from ovla_data.capture.robot.video import (
    VideoError,
    choose_decoder,
    image_size,
    read_frames_at,
)
from ovla_data.validate import validate_shard_set

from robot_datasets import (
    FPS,
    TASKS,
    build_sidecar,
    check_frames,
    check_hf_images,
    encode_jpeg,
    encode_png,
    encode_video,
    make_frames,
    psnr,
    read_rows,
    truncate,
)

VIDEO_PSNR = 30.0


@pytest.fixture(scope="module")
def sidecar(tmp_path_factory):
    return build_sidecar(tmp_path_factory.mktemp("side") / "episodes")


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    frames = make_frames(40, seed=5)
    return encode_video(tmp_path_factory.mktemp("clip") / "clip.mp4", frames, "h264"), frames


def test_a_video_and_a_frame_folder_become_steps(sidecar, tmp_path):
    summary = capture_robot(sidecar.root, tmp_path / "out", workers=1)
    assert (summary.source_format, summary.episodes, summary.steps) == ("video", 1, 12)
    assert summary.cameras == ["right", "wrist"] and summary.annotated_camera == "right"
    assert validate_shard_set(summary.out).ok
    rows = read_rows(summary.out)
    check_frames(rows, sidecar, VIDEO_PSNR)
    for row in rows:  # unpadded names in natural order, PNG bytes as they are
        source = sidecar.frames[("pick-cup", "wrist")][row["frame_index"]]
        assert row["images"][1]["bytes"] == encode_png(source)
    row = rows[10]
    assert (row["episode_id"], row["frame_index"], row["timestamp"]) == ("pick-cup", 10, 1.0)
    assert (row["instruction"], row["object"]) == (TASKS[0], "red cup")
    assert row["state"] == pytest.approx([0.1, 0.101, 0.102])


def test_every_on_a_sidecar_episode(sidecar, tmp_path):
    rows = read_rows(capture_robot(sidecar.root / "pick-cup" / "episode.json", tmp_path / "out",
                                   every=5, workers=1).out)
    assert [r["frame_index"] for r in rows] == [0, 5, 10]
    check_frames(rows, sidecar, VIDEO_PSNR)


def test_hf_datasets_decodes_the_image_lists(sidecar, tmp_path):
    pytest.importorskip("datasets")
    check_hf_images(capture_robot(sidecar.root, tmp_path / "out", workers=1).out, cameras=2)


def test_broken_sidecars_are_quarantined(sidecar, tmp_path):
    root = shutil.copytree(sidecar.root, tmp_path / "eps")
    (root / "no-fps.json").write_text(json.dumps({"instruction": "x", "cameras": {"right": "a"}}))
    gone = shutil.copytree(root / "pick-cup", root / "gone")
    (gone / "right.mp4").unlink()
    fast = shutil.copytree(root / "pick-cup", root / "fast")
    data = json.loads((fast / "episode.json").read_text())
    (fast / "episode.json").write_text(json.dumps({**data, "fps": 30}))
    summary = capture_robot(root, tmp_path / "out", workers=1)
    assert summary.episodes == 1
    reasons = {e.path.split("/")[-2] if e.path.endswith("episode.json") else
               e.path.split("/")[-1]: e.reason for e in summary.quarantine}
    assert "fps" in reasons["no-fps.json"]
    assert "right.mp4 is missing" in reasons["gone"]
    assert "runs at 10 fps but the sidecar says 30" in reasons["fast"]


def test_a_dataset_of_broken_sidecars_is_an_error(tmp_path):
    (tmp_path / "eps").mkdir()
    (tmp_path / "eps" / "a.json").write_text("{not json")
    with pytest.raises(NoEpisodesError, match="a.json"):
        capture_robot(tmp_path / "eps", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_jpeg_frames_and_videos_without_state(tmp_path):
    built = build_sidecar(tmp_path / "eps", n=6, kinds={"left": "frames", "top": "video"},
                          state=False, frame_suffix=".jpg", instruction="wave")
    summary = capture_robot(built.root, tmp_path / "out", workers=1)
    assert summary.annotated_camera == "left" and summary.flagged_episodes == ["pick-cup"]
    rows = read_rows(summary.out)
    assert len(rows) == 6 and rows[0]["state"] == [] and rows[0]["action"] == []
    check_frames(rows, built, 30.0)


# ---- the decoder -------------------------------------------------------------------------


@pytest.mark.parametrize("times", [
    [0.0, 0.1, 0.2],
    [0.0, 3.0, 3.1, 3.9],          # a seek (30 frames ahead) in the middle
    [2.5, 1e-3 + 2.6],             # starts with a seek; a timestamp off by a millisecond
    [0.149, 0.151],                # each within half a frame of frame 1 and frame 2
])
def test_read_frames_at_returns_the_nearest_frame(clip, times):
    path, frames = clip
    got = list(read_frames_at(path, times, FPS))
    assert [t for t, _ in got] == times
    for t, bgr in got:
        i = round(t * FPS)
        scores = {j: psnr(bgr[:, :, ::-1], frames[j]) for j in range(len(frames))}
        assert max(scores, key=scores.get) == i and scores[i] > VIDEO_PSNR


def test_read_frames_at_errors(clip, tmp_path):
    path, _ = clip
    with pytest.raises(VideoError, match="ends"):
        list(read_frames_at(path, [3.9, 4.5], FPS))
    with pytest.raises(VideoError, match="ascend"):
        list(read_frames_at(path, [0.5, 0.2], FPS))
    with pytest.raises(VideoError, match="missing"):
        list(read_frames_at(tmp_path / "nope.mp4", [0.0], FPS))
    broken = shutil.copy(path, tmp_path / "cut.mp4")
    truncate(broken, 0.4)
    with pytest.raises(VideoError):
        list(read_frames_at(broken, [0.0, 3.0], FPS))


def test_pyav_reads_the_same_frames(clip):
    pytest.importorskip("av")
    path, frames = clip
    for t, bgr in read_frames_at(path, [0.0, 2.0, 3.5], FPS, decoder="pyav"):
        assert psnr(bgr[:, :, ::-1], frames[round(t * FPS)]) > VIDEO_PSNR
    assert choose_decoder(path) == "opencv"


def test_image_size_reads_headers():
    rgb = make_frames(1, seed=1, size=(40, 30))[0]
    assert image_size(encode_png(rgb)) == (40, 30)
    assert image_size(encode_jpeg(rgb)) == (40, 30)
    ok, bmp = cv2.imencode(".bmp", rgb)
    assert ok and image_size(bmp.tobytes()) == (40, 30)
    with pytest.raises(VideoError):
        image_size(b"not an image" + np.zeros(30, np.uint8).tobytes())

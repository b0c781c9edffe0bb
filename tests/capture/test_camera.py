"""``capture_camera`` with video files written by ``cv2.VideoWriter`` standing in for the rig's
cameras; every frame carries its own index as a row of black/white squares."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from ovla_data.capture.camera import capture_camera, default_camera_name, parse_device
from ovla_data.capture.images import CaptureError
from ovla_data.shards import ShardReader
from ovla_data.validate import validate_shard_set

FPS = 10
SIZE = (320, 240)


def frame_with_index(index: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    blocks = rng.integers(40, 215, (SIZE[1] // 16, SIZE[0] // 16, 3), dtype=np.uint8)
    frame = np.repeat(np.repeat(blocks, 16, 0), 16, 1)
    for bit in range(8):  # 8 squares of 32 px along the top: white = 1
        frame[:32, bit * 40:bit * 40 + 32] = 255 if index >> bit & 1 else 0
    return frame


def read_index(jpeg: bytes) -> int:
    frame = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    scale = frame.shape[1] / SIZE[0]
    bits = [frame[int(16 * scale), int((bit * 40 + 16) * scale)] > 127 for bit in range(8)]
    return sum(1 << bit for bit, on in enumerate(bits) if on)


def write_video(path: Path, frames: int = 40, fourcc: str = "MJPG", static: bool = False) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), FPS, SIZE)
    assert writer.isOpened()
    for i in range(frames):
        writer.write(frame_with_index(0 if static else i, seed=0 if static else i))
    writer.release()
    return path


@pytest.fixture
def video(tmp_path: Path) -> Path:
    return write_video(tmp_path / "wrist.avi")


def rows(out: Path) -> list[dict]:
    return list(ShardReader(out).iter_rows())


def test_every_means_video_time(video, tmp_path):
    out = tmp_path / "out"
    summary = capture_camera(str(video), out, object_name="pikachu", count=4, every=0.5)
    got = rows(out)
    assert [read_index(r["image"]["bytes"]) for r in got] == [0, 5, 10, 15]
    assert [r["original_path"] for r in got] == [f"{video}#frame={i}" for i in (0, 5, 10, 15)]
    row = got[0]
    assert (row["source"], row["camera"], row["object"]) == ("camera:wrist", "wrist", "pikachu")
    assert (row["width"], row["height"]) == SIZE
    assert summary.rows == 4 and not summary.notes
    assert ShardReader(out).manifest.info["mode"] == "video"
    assert validate_shard_set(out).ok


def test_far_targets_are_seeked_in_an_mp4(tmp_path):
    video = write_video(tmp_path / "cam.mp4", frames=120, fourcc="mp4v")
    capture_camera(video, tmp_path / "out", object_name="cup", count=3, every=5.0,
                   camera_name="top", max_side=160)
    got = rows(tmp_path / "out")
    assert [read_index(r["image"]["bytes"]) for r in got] == [0, 50, 100]
    assert {(r["width"], r["height"]) for r in got} == {(160, 120)}
    assert {r["source"] for r in got} == {"camera:top"}


def test_without_every_frames_are_spread_over_the_video(video, tmp_path):
    capture_camera(video, tmp_path / "out", object_name="cup", count=3)
    assert [read_index(r["image"]["bytes"]) for r in rows(tmp_path / "out")] == [0, 20, 39]


def test_fewer_frames_than_asked_are_kept_and_said(video, tmp_path):
    summary = capture_camera(video, tmp_path / "out", object_name="cup", count=10, every=1.0)
    assert summary.rows == 4                      # 0, 1, 2, 3 s of a 4 s video
    assert summary.notes == ["captured 4 of 10 frames: the video ends at 4.00 s"]


def test_identical_frames_are_stored_once(tmp_path):
    video = write_video(tmp_path / "still.avi", frames=10, static=True)
    summary = capture_camera(video, tmp_path / "out", object_name="cup", count=5, every=0.1)
    assert summary.rows + summary.duplicates == 5
    assert summary.duplicates >= 1


def test_live_mode_takes_fresh_frames_after_warmup(video, tmp_path):
    capture_camera(video, tmp_path / "out", object_name="cup", count=3, every=0.0, live=True,
                   warmup=5)
    got = rows(tmp_path / "out")
    assert [read_index(r["image"]["bytes"]) for r in got] == [5, 6, 7]
    assert got[0]["original_path"].startswith(f"{video}#t=")


def test_devices_that_cannot_be_opened(tmp_path):
    with pytest.raises(CaptureError, match="no such device index or video file"):
        capture_camera(str(tmp_path / "missing.avi"), tmp_path / "out", object_name="cup",
                       count=1)
    (tmp_path / "junk.avi").write_text("not a video")
    with pytest.raises(CaptureError, match="cannot open camera"):
        capture_camera(str(tmp_path / "junk.avi"), tmp_path / "out", object_name="cup", count=1)
    assert not (tmp_path / "out").exists()


def test_names_and_arguments(video, tmp_path):
    assert parse_device("0") == 0 and parse_device(" 2 ") == 2
    assert default_camera_name(0) == "cam0"
    assert default_camera_name("rtsp://10.0.0.5:554/live") == "10.0.0.5"
    assert default_camera_name("/videos/left cam.mp4") == "left-cam"
    with pytest.raises(CaptureError, match="camera name"):
        capture_camera(video, tmp_path / "o", object_name="cup", count=1, camera_name="a:b")
    with pytest.raises(CaptureError, match="count"):
        capture_camera(video, tmp_path / "o", object_name="cup", count=0)

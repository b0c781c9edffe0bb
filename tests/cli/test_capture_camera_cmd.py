"""``ovla-data capture camera`` with a video file written by ``cv2.VideoWriter`` as the device."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ovla_data.shards import ShardReader

from helpers import invoke, run_cli


def write_video(path: Path, frames: int = 20) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 240))
    for i in range(frames):
        rng = np.random.default_rng(i)
        blocks = rng.integers(40, 215, (15, 20, 3), dtype=np.uint8)
        writer.write(np.repeat(np.repeat(blocks, 16, 0), 16, 1))
    writer.release()
    return path


def test_video_file_as_the_device(tmp_path):
    video = write_video(tmp_path / "front.avi")
    out = tmp_path / "out"
    result = invoke("capture", "camera", "--device", str(video), "--object", "brown toy cat",
                    "--count", "5", "--every", "0.2", "--out", str(out))
    assert result.exit_code == 0, result.output
    assert "5 rows written to" in result.output
    rows = list(ShardReader(out).iter_rows(columns=["source", "camera", "object"]))
    assert rows == [{"source": "camera:front", "camera": "front", "object": "brown toy cat"}] * 5


def test_short_video_says_so_and_subprocess(tmp_path):
    video = write_video(tmp_path / "front.avi", frames=5)
    out = tmp_path / "out"
    result = run_cli("capture", "camera", "-d", str(video), "--object", "cup", "-n", "4",
                     "--every", "0.2", "--camera-name", "wrist", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "note: captured 3 of 4 frames: the video ends at 0.50 s" in result.stdout
    assert len(ShardReader(out)) == 3


def test_device_that_cannot_be_opened_is_one_line(tmp_path):
    result = run_cli("capture", "camera", "--device", str(tmp_path / "nope.avi"), "--object",
                     "cup", "--count", "2", "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1] == (
        f"ovla-data: error: cannot open camera '{tmp_path / 'nope.avi'}': no such device index "
        "or video file")
    assert not (tmp_path / "out").exists()

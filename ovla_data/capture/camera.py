"""Snapshots of a new object from a camera on the rig (``ovla-data capture camera``).

The device is what ``cv2.VideoCapture`` opens: a device index (``0``), a video file, or a
stream URL. A video file is sampled in video time: snapshot ``k`` is the frame at
``k * every`` seconds (frame index from the file's fps; far targets are reached by seeking,
near ones by grabbing), or, without ``every``, ``count`` frames spread evenly over the video.
A live device or stream is sampled in wall time: after ``warmup`` frames (auto-exposure
settles), one snapshot every ``every`` seconds (default 1 s) while frames are read
continuously, so each snapshot is fresh rather than a stale buffered frame.

Rows are ``CapturedImage`` like phone rows with ``source="camera:<name>"`` and ``camera`` set;
frames are stored as JPEG 95 after the same normalisation and quality checks
(``ovla_data.capture.images``). ``sample_id`` is
``make_sample_id("camera", name, object, frame pixels, "<w>x<h>")``: an identical frame (a
video that repeats itself) is a duplicate, stored once. Fewer frames than ``count`` (the video
ends, the device stops) are stored with a note saying so; none at all is a ``CaptureError``.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlparse

from ovla_data.capture.images import (
    JPEG_QUALITY,
    CaptureError,
    CaptureSink,
    CaptureSummary,
    QualityThresholds,
    measure_quality,
    normalise_pixels,
    opencv_in_this_process,
    quality_flags,
)
from ovla_data.records import CapturedImage, Image, make_sample_id
from ovla_data.templates import check_object_name

__all__ = ["capture_camera", "default_camera_name", "parse_device"]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_SEEK_GAP = 30
"""Targets more frames ahead than this are reached by seeking, nearer ones by grabbing."""


def parse_device(device: str | int) -> int | str:
    """A device index (``"0"`` -> 0) or the path/URL as given.

    Examples:
        >>> parse_device("0"), parse_device("clips/wrist.avi")
        (0, 'clips/wrist.avi')
    """
    if isinstance(device, int):
        return device
    text = str(device).strip()
    return int(text) if text.isdigit() else text


def _is_url(device: str) -> bool:
    return bool(re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", device))


def default_camera_name(device: str | int) -> str:
    """``cam0`` for index 0, the file's stem for a video, the host for a URL.

    Examples:
        >>> default_camera_name(0), default_camera_name("rig/wrist.avi")
        ('cam0', 'wrist')
    """
    device = parse_device(device)
    if isinstance(device, int):
        return f"cam{device}"
    raw = (urlparse(device).hostname or "stream") if _is_url(device) else Path(device).stem
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", raw).strip("-._")
    return name or "camera"


def _check_camera_name(name: str) -> str:
    if not _NAME.match(name):
        raise CaptureError(f"camera name {name!r} must be letters, digits, '.', '_' or '-' "
                           "(it is stored as source 'camera:<name>')")
    return name


def _open(device: int | str):
    import cv2

    if isinstance(device, str) and not _is_url(device) and not Path(device).exists():
        raise CaptureError(f"cannot open camera {device!r}: no such device index or video file")
    cap = cv2.VideoCapture(device)
    if not cap.isOpened():
        cap.release()
        raise CaptureError(f"cannot open camera {device!r}: OpenCV could not open it as a "
                           "device index, video file or stream")
    return cap


def _video_targets(fps: float, frames: int, count: int, every: float | None) -> list[int]:
    if every is None:
        if frames <= 0:
            return []
        if count == 1:
            return [0]
        step = (frames - 1) / (count - 1)
        return sorted({round(k * step) for k in range(count)})
    if every * fps < 1:  # shorter than a frame: consecutive frames
        return list(range(count))
    return sorted({round(k * every * fps) for k in range(count)})


def _video_frames(cap, count: int, every: float | None, notes: list[str]):
    """Yield (frame index, seconds, frame) at the targets, seeking when far."""
    import cv2

    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    if fps <= 0:
        raise CaptureError("the video reports no frame rate: pass a live device, or re-encode it")
    targets = _video_targets(fps, frames, count, every)
    if every is None and len(targets) < count:
        notes.append(f"the video has {frames} frames, fewer than the {count} asked for")
    position = 0
    got = 0
    for target in targets:
        if frames > 0 and target >= frames:
            break
        if target - position > _SEEK_GAP or target < position:
            cap.set(cv2.CAP_PROP_POS_FRAMES, target)
            position = target
        while position < target:
            if not cap.grab():
                break
            position += 1
        ok, frame = cap.read() if position == target else (False, None)
        if not ok:
            break
        position += 1
        got += 1
        yield target, target / fps, frame
    if got < count:
        length = frames / fps if frames > 0 else position / fps
        notes.append(f"captured {got} of {count} frames: the video ends at {length:.2f} s")


def _live_frames(cap, count: int, every: float, warmup: int, notes: list[str],
                 clock: Callable[[], float] = time.monotonic):
    """Yield (frame number, seconds since the first snapshot, frame) every ``every`` seconds."""
    for _ in range(warmup):
        if not cap.grab():
            break
    got, number, start = 0, 0, None
    next_at = 0.0
    while got < count:
        ok, frame = cap.read()
        if not ok:
            notes.append(f"captured {got} of {count} frames: the device stopped delivering "
                         "frames")
            return
        number += 1
        now = clock()
        if start is None:
            start = now
        if now - start + 1e-9 >= next_at:
            got += 1
            next_at += every
            yield number, now - start, frame


def capture_camera(
    device: str | int,
    out_dir: str | Path,
    *,
    object_name: str,
    count: int,
    every: float | None = None,
    camera_name: str | None = None,
    max_side: int | None = None,
    drop_flagged: bool = False,
    overwrite: bool = False,
    live: bool | None = None,
    warmup: int = 5,
    progress: Callable[[int], None] | None = None,
    command: str | None = None,
    thresholds: QualityThresholds | None = None,
    quality: int = JPEG_QUALITY,
) -> CaptureSummary:
    """Capture ``count`` snapshots of ``object_name`` from ``device`` into a shard set.

    ``live`` (default: a device index or a stream without a frame count) samples wall time,
    otherwise video time. ``warmup`` frames are discarded first on a live device.

    Examples:
        >>> capture_camera("0", "data/cam", object_name="pikachu", count=20,
        ...                every=0.5)  # doctest: +SKIP
    """
    import cv2

    object_name = check_object_name(object_name)
    if count < 1:
        raise CaptureError(f"count must be at least 1, got {count}")
    if every is not None and every < 0:
        raise CaptureError(f"every must be 0 or more seconds, got {every}")
    device = parse_device(device)
    name = _check_camera_name(camera_name or default_camera_name(device))
    thresholds = thresholds or QualityThresholds()
    info = {"capture": "camera", "device": str(device), "camera": name, "count": count,
            "every": every, "max_side": max_side, "jpeg_quality": quality,
            "drop_flagged": drop_flagged}
    with CaptureSink(out_dir, thresholds=thresholds, drop_flagged=drop_flagged,
                     overwrite=overwrite, command=command, info=info) as sink, \
            opencv_in_this_process():
        cap = _open(device)
        try:
            if live is None:
                live = isinstance(device, int) or int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) <= 0
            sink.info["mode"] = "live" if live else "video"
            frames = (_live_frames(cap, count, 1.0 if every is None else every, warmup,
                                   sink.notes)
                      if live else _video_frames(cap, count, every, sink.notes))
            for number, seconds, frame in frames:
                image = normalise_pixels(frame, max_side=max_side, quality=quality)
                metrics = measure_quality(image.pixels, original_size=image.original_size,
                                          analysis_side=thresholds.analysis_side)
                w, h = image.original_size
                where = f"frame={number}" if not live else f"t={seconds:.3f}"
                row = CapturedImage(
                    sample_id=make_sample_id("camera", name, object_name, frame.tobytes(),
                                             f"{w}x{h}", f"{image.width}x{image.height}"),
                    object=object_name,
                    source=f"camera:{name}",
                    camera=name,
                    image=Image(bytes=image.data, path=f"{name}/{number:06d}.jpg"),
                    width=image.width,
                    height=image.height,
                    original_path=f"{device}#{where}",
                    quality_flags=quality_flags(metrics, thresholds),
                )
                sink.offer(row, metrics.phash)
                if progress is not None:
                    progress(1)
        finally:
            cap.release()
        return sink.finish()

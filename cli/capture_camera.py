"""``ovla-data capture camera``: snapshots of a new object from a rig camera or a video."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from ovla_data.capture.images import QualityThresholds
from ovla_data.cli.capture_phone import print_summary

_DEFAULTS = QualityThresholds()


def camera(
    device: str = typer.Option(..., "--device", "-d",
                               help="OpenCV device index (0), video file or stream URL."),
    object_name: str = typer.Option(..., "--object", help="The object in front of the camera."),
    count: int = typer.Option(..., "--count", "-n", min=1, help="Snapshots to take."),
    out: Path = typer.Option(..., "--out", "-o", help="The shard set to write."),
    every: float | None = typer.Option(
        None, "--every", min=0.0,
        help="Seconds between snapshots: video time for a file (default: spread over the "
             "video), wall time for a live device (default 1)."),
    camera_name: str | None = typer.Option(
        None, "--camera-name", help="Stored as source 'camera:<name>' (default: cam<index>, "
                                    "the video's file name or the stream's host)."),
    max_side: int | None = typer.Option(None, "--max-side", min=1,
                                        help="Shrink so the longer side is at most N pixels."),
    warmup: int = typer.Option(5, "--warmup", min=0,
                               help="Frames to discard first on a live device."),
    drop_flagged: bool = typer.Option(False, "--drop-flagged",
                                      help="Do not store snapshots a quality check flagged."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing shard set."),
    blur: float = typer.Option(_DEFAULTS.blur, "--blur-threshold",
                               help="Flag 'blurry' below this sharpness (Laplacian variance)."),
    min_side: int = typer.Option(_DEFAULTS.min_side, "--min-side",
                                 help="Flag 'too_small' when the shorter side is under N px."),
    near_duplicate: int = typer.Option(_DEFAULTS.near_duplicate, "--near-duplicate",
                                       help="Flag 'near_duplicate' at this pHash distance (of "
                                            "64 bits) or less; -1 turns it off."),
) -> None:
    """Take snapshots of a new object from a camera on the rig, as phone-like image rows.

    Example: ovla-data capture camera --device 0 --object pikachu --count 20 --every 0.5
    --out data/cam-pikachu

    Example: ovla-data capture camera --device wrist.mp4 --object pikachu --count 20
    --out data/wrist-pikachu
    """
    from ovla_data.capture.camera import capture_camera
    from ovla_data.cli._progress import progress_bar
    from ovla_data.shards import check_output

    check_output(out, overwrite=overwrite)
    thresholds = QualityThresholds(blur=blur, min_side=min_side, near_duplicate=near_duplicate)
    started = time.perf_counter()
    with progress_bar("capturing snapshots", count) as advance:
        summary = capture_camera(device, out, object_name=object_name, count=count, every=every,
                                 camera_name=camera_name, max_side=max_side, warmup=warmup,
                                 drop_flagged=drop_flagged, overwrite=overwrite,
                                 progress=advance, thresholds=thresholds)
    print_summary(summary, time.perf_counter() - started)

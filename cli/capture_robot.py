"""``ovla-data capture robot``: robot episodes into a robot-step shard set."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import typer

from ovla_data.capture.robot import capture_robot
from ovla_data.cli import _engine
from ovla_data.cli._progress import progress_bar

FORMAT_CHOICES = ("auto", "lerobot", "hdf5", "video")


def _cameras(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    names = [name.strip() for value in values for name in value.split(",") if name.strip()]
    return names or None


def robot(
    dataset: Path = typer.Argument(..., help="A LeRobot dataset folder (v3.0 or v2.1), a folder "
                                             "of ACT/DexVLA episode_*.hdf5 files, or sidecar "
                                             "JSON episodes (videos or frame folders)."),
    out: Path = typer.Option(..., "--out", "-o", help="The shard set to write."),
    cameras: list[str] | None = typer.Option(None, "--cameras", "-c",
                                      help="Cameras to store (repeat or comma-separate; "
                                           "default: all)."),
    annotate_camera: str | None = typer.Option(None, "--annotate-camera",
                                        help="The camera later boxed (default: the first whose "
                                             "name contains 'right', else the first)."),
    every: int = typer.Option(1, "--every", min=1, help="Keep every N-th step."),
    object_map: Path | None = typer.Option(None, "--object-map",
                                    help="JSON file of episode id -> target object, overriding "
                                         "the objects parsed from instructions."),
    workers: int | None = typer.Option(None, "--workers", "-j", min=1,
                                help="Worker processes (default: one per core)."),
    engine: str = _engine.ENGINE,
    ray_address: str | None = _engine.RAY_ADDRESS,
    concurrency: int | None = _engine.CONCURRENCY,
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing shard set."),
    strict: bool = typer.Option(False, "--strict",
                                help="Stop at a broken episode instead of quarantining it."),
    format: str = typer.Option("auto", "--format", help="Dataset format: "
                               + ", ".join(FORMAT_CHOICES) + "."),
) -> None:
    """Capture robot episodes as robot-step rows: instruction, state, action, camera frames.

    Example: ovla-data capture robot data/lerobot/pick_place --out data/robot-steps --every 5
    """
    if format not in FORMAT_CHOICES:
        raise typer.BadParameter(f"choose one of {', '.join(FORMAT_CHOICES)}",
                                 param_hint="--format")
    with _Bar() as bar:
        summary = capture_robot(
            dataset, out, cameras=_cameras(cameras), annotate_camera=annotate_camera,
            every=every, object_map=object_map, workers=workers, overwrite=overwrite,
            engine=_engine.engine_from(engine, workers, ray_address, concurrency),
            strict=strict, format=None if format == "auto" else format,
            command=shlex.join(["ovla-data", *sys.argv[1:]]), progress=bar.advance,
            on_start=bar.start,
        )
    typer.echo(f"wrote {summary.steps} robot steps of {summary.episodes} episode(s) "
               f"({summary.source_format}, cameras {', '.join(summary.cameras)}; annotated "
               f"{summary.annotated_camera}) to {summary.out}")
    if summary.flagged_episodes:
        shown = ", ".join(summary.flagged_episodes[:5])
        more = "" if len(summary.flagged_episodes) <= 5 else ", ..."
        typer.echo(f"{len(summary.flagged_episodes)} episode(s) flagged unparsed_instruction "
                   f"(no target object; give one with --object-map): {shown}{more}", err=True)
    for entry in summary.quarantine:
        typer.echo(f"quarantined {entry.path}: {entry.reason}", err=True)


class _Bar:
    """Starts the progress bar once the dataset is open (its episode count is known)."""

    def __init__(self) -> None:
        self._context = None
        self._advance = None

    def __enter__(self) -> _Bar:
        return self

    def start(self, source, cameras, annotated, reason) -> None:
        if reason != "chosen":
            typer.echo(f"annotating camera {annotated!r} ({reason}); choose another with "
                       "--annotate-camera", err=True)
        self._context = progress_bar(f"capture {source.source_format}", len(source.episodes))
        self._advance = self._context.__enter__()

    def advance(self, n: int) -> None:
        if self._advance is not None:
            self._advance(n)

    def __exit__(self, *exc) -> None:
        if self._context is not None:
            self._context.__exit__(*exc)

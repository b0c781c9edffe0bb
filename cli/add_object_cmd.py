"""``ovla-data add-object``: a new object from phone photos, mixed with replay of the base."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import typer
from rich.console import Console

from ovla_data.cli._progress import progress_bar


def add_object(
    photos: Path = typer.Argument(..., help="A folder of photos of the new object."),
    object_name: str = typer.Option(..., "--object", help="The object's name, as prompts "
                                                         "will say it."),
    base: Path = typer.Option(..., "--base", help="The base data: a mixed shard set "
                                                  "(ovla-data mix) or a mixture TOML."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for every output."),
    replay: float = typer.Option(0.5, "--replay", help="Share of the new mixture drawn from "
                                                       "the base data, in [0, 1)."),
    length: int | None = typer.Option(None, "--length", help="Samples in the new mixture "
                                                             "(default: one pass over the new "
                                                             "pairs, plus the replay)."),
    detector: str = typer.Option("auto", "--detector", "-d",
                                 help="Detector for the first pass (see ovla-data annotate)."),
    model: str | None = typer.Option(None, "--model", "-m", help="Local model directory."),
    auto_accept: float = typer.Option(0.5, "--auto-accept",
                                      help="Lowest top score accepted without review."),
    max_side: int | None = typer.Option(1024, "--max-side", help="Longest image side kept."),
    yes: bool = typer.Option(False, "--yes", "-y", help="No review: keep what the rules "
                                                        "accepted, leave the rest out."),
    scripted: str | None = typer.Option(None, "--scripted",
                                        help="Review decisions from a file, or - for stdin."),
    viewer: str = typer.Option("none", "--viewer", help="Review viewer: spawn, serve, none."),
    reviewer: str | None = typer.Option(None, "--reviewer", help="Who reviews (default: the "
                                                                 "user name)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the mixture."),
    workers: int | None = typer.Option(None, "--workers", "-j",
                                       help="Processes (default: one per core)."),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="Replace an earlier add-object run in OUT."),
) -> None:
    """Photos -> annotate (exemplar propagation) -> review -> a small mixture with replay.

    Example: ovla-data add-object photos/cup --object "red cup" --base demo/mixed --out new/cup

    Example: ovla-data add-object photos/mug --object mug --base mixture.toml --out new/mug --yes

    Then fine-tune on OUT/mixed (ovla-data export OUT/mixed --format llamafactory ...).
    """
    from ovla_data.recipes.add_object import add_object as run_add_object

    console = Console(stderr=True)

    def finished(stage) -> None:
        rows = f"{stage.rows} rows, " if stage.rows else ""
        console.print(f"[bold]{stage.name}[/bold]: {rows}{stage.seconds:.1f} s - {stage.detail}",
                      highlight=False)

    report = run_add_object(
        photos, out, object_name=object_name, base=base, replay=replay, detector=detector,
        model=model, auto_accept=auto_accept, max_side=max_side, yes=yes, scripted=scripted,
        viewer=viewer, reviewer=reviewer, length=length, seed=seed, workers=workers,
        overwrite=overwrite, command=shlex.join(["ovla-data", *sys.argv[1:]]),
        progress=progress_bar, on_stage=finished)
    typer.echo(f"{report.object}: {report.new_pairs} new image-text pairs"
               + (f", {report.left_for_review} left out for review" if report.left_for_review
                  else ""))
    typer.echo("mixture: " + ", ".join(f"{k} {v}" for k, v in report.counts.items())
               + f" -> {report.mixed}")
    typer.echo(f"time: {report.human_seconds:.1f} s of yours in review, "
               f"{report.compute_seconds:.1f} s of compute")

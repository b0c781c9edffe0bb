"""``ovla-data demo``: the whole recipe on the embedded default, unattended."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from ovla_data.cli._parsing import parse_size
from ovla_data.cli._progress import progress_bar


def demo(
    out: Path = typer.Option(Path("demo"), "--out", "-o", help="Folder for every output."),
    images_per_object: int = typer.Option(20, "--images-per-object", "-n",
                                          help="Image-text captures per shipped mesh."),
    episodes: int = typer.Option(16, "--episodes", help="Scripted move-to episodes."),
    steps: int | None = typer.Option(None, "--steps", help="Steps per episode (rig default)."),
    size: str | None = typer.Option(None, "--size", help="Every camera's WIDTHxHEIGHT "
                                                         "(default 640x480)."),
    ratio: str = typer.Option("10:1", "--ratio", help="robot : image-text samples."),
    spot_check: float = typer.Option(0.1, "--spot-check",
                                     help="Share of auto-accepted rows reviewed as well."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random draw."),
    workers: int | None = typer.Option(None, "--workers", "-j",
                                       help="Processes (default: one per core)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier demo in OUT."),
) -> None:
    """Capture, annotate, review, evaluate, mix 10:1 and export, on the simulated rig.

    Example: ovla-data demo --out demo

    Example: ovla-data demo --out demo-small --images-per-object 4 --episodes 2 --size 160x120

    Review decisions come from the sim's ground truth, so it runs unattended.

    Open the saved review with: rerun demo/review-images.rrd
    """
    from ovla_data.recipes.demo import DemoConfig, run_demo

    config = DemoConfig(images_per_object=images_per_object, episodes=episodes, steps=steps,
                        size=parse_size(size) if size else None, seed=seed,
                        spot_check=spot_check, ratio=ratio, workers=workers)
    console = Console()

    def finished(stage) -> None:
        rows = f"{stage.rows} rows, " if stage.rows else ""
        console.print(f"[bold]{stage.name}[/bold]: {rows}{stage.seconds:.1f} s - {stage.detail}",
                      highlight=False)

    report = run_demo(out, config, overwrite=overwrite, progress=progress_bar,
                      on_stage=finished)
    table = Table(title=f"ovla-data demo in {report.seconds:.1f} s")
    for column in ("stage", "rows", "seconds", "output"):
        table.add_column(column, justify="right" if column in ("rows", "seconds") else "left")
    for stage in report.stages:
        table.add_row(stage.name, str(stage.rows or ""), f"{stage.seconds:.1f}", stage.out)
    console.print(table)
    typer.echo("recall@0.5 of the border detector: " + ", ".join(
        f"{k} {v:.3f}" for k, v in report.recall.items()))
    if report.pair:
        typer.echo(f"image-text pair:\n  Q: {report.pair['question']}\n"
                   f"  A: {report.pair['answer']}")
    if report.step:
        typer.echo(f"robot step ({report.step['episode']}):\n"
                   f"  instruction: {report.step['instruction']}\n"
                   f"  reasoning: {report.step['reasoning']}")
    typer.echo(f"summary: {Path(report.out) / 'demo.json'}")

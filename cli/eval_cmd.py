"""``ovla-data eval``: how good an annotated shard set's boxes are, against ground truth."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table


def evaluate(
    annotated: Path = typer.Argument(..., help="An annotated shard set."),
    truth: Path | None = typer.Option(None, "--truth", help="A reviewed shard set to use as "
                                                            "ground truth (default: sim truth)."),
    out: Path | None = typer.Option(None, "--out", "-o",
                                    help="Folder for eval.json and eval.png."),
) -> None:
    """IoU, recall at 0.5/0.75 per object and source, and what the review queue catches.

    Example: ovla-data eval data/sim-annotated --out data/eval
    """
    from ovla_data.eval import evaluate as run_eval
    from ovla_data.eval import write_report

    report = run_eval(annotated, truth=truth)
    console = Console()
    table = Table(title=f"{report.evaluated} rows against {report.truth}")
    for column in ("group", "rows", "recall@0.5", "recall@0.75", "mean IoU"):
        table.add_column(column, justify="right" if column != "group" else "left")
    table.add_row("all", str(report.evaluated), f"{report.recall_50:.3f}",
                  f"{report.recall_75:.3f}", f"{report.mean_iou:.3f}", style="bold")
    for prefix, groups in (("object", report.per_object), ("source", report.per_source)):
        for name, score in groups.items():
            table.add_row(f"{prefix} {name}", str(score.rows), f"{score.recall_50:.3f}",
                          f"{score.recall_75:.3f}", f"{score.mean_iou:.3f}")
    console.print(table)
    typer.echo(f"recall@0.5: {report.recall_50:.3f}")
    typer.echo(f"wrong boxes (IoU < 0.5): {report.wrong}, sent to review: "
               f"{report.caught_by_review:.0%}; right boxes sent to review: "
               f"{report.false_alarms:.0%}")
    if out is not None:
        json_path, png_path = write_report(report, out)
        typer.echo(f"wrote {json_path} and {png_path}")

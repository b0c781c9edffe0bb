"""``ovla-data stats``: counts, box sizes, scores and flags of a shard set."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

BAR_WIDTH = 30


def _counts_table(title: str, counts: dict[str, int], total: int) -> Table:
    table = Table(title=title, title_justify="left")
    table.add_column("name")
    table.add_column("count", justify="right")
    table.add_column("share", justify="right")
    for name, count in counts.items():
        table.add_row(name, f"{count:,}", f"{count / total:.1%}" if total else "-")
    return table


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"


def _histogram_table(title: str, dist) -> Table:
    from ovla_data.report.plot import edge_label

    table = Table(title=title, title_justify="left")
    table.add_column("bin")
    table.add_column("count", justify="right")
    table.add_column("")
    counts, edges = dist.histogram.counts, dist.histogram.edges
    top = max(counts, default=0) or 1
    for i, count in enumerate(counts):
        table.add_row(f"{edge_label(edges[i])} - {edge_label(edges[i + 1])}", f"{count:,}",
                      "█" * round(BAR_WIDTH * count / top))
    return table


def stats(
    shardset: Path = typer.Argument(..., help="An image or robot-step shard set."),
    out: Path | None = typer.Option(None, "--out", "-o",
                                    help="Folder for stats.json and PNG plots."),
) -> None:
    """Counts per object, source, camera and status; box sizes, aspects, scores and flags.

    Example: ovla-data stats data/annotated --out data/stats
    """
    from ovla_data.cli._progress import progress_bar
    from ovla_data.report import check_stats_out, compute_stats, write_stats
    from ovla_data.shards import ShardReader

    if out is not None:
        check_stats_out(out)
    reader = ShardReader(shardset)
    with progress_bar("counting", len(reader)) as advance:
        report = compute_stats(reader, progress=advance)
    console = Console()
    robot = report.kind == "robot_step"
    what = "steps" if robot else "rows"
    summary = Table(show_header=False, box=None)
    for key, value in [
        ("shard set", report.shard_set),
        ("kind", f"{report.kind} ({report.row_model})"),
        (what, f"{report.rows:,}"),
        *([("episodes", f"{report.episodes:,}"), ("keyframes", f"{report.keyframes:,}")]
          if robot else []),
        ("boxes", f"{report.boxes.with_box:,} ({report.boxes.source}), "
                  f"{report.boxes.without_box:,} without"),
    ]:
        summary.add_row(f"[bold]{key}[/bold]", value)
    console.print(summary)
    for title, counts in [
        (f"{what} per object", report.objects),
        *([("episodes per object", report.episodes_per_object)] if robot else []),
        (f"{what} per source" if not robot else "steps per dataset", report.sources),
        (f"{what} per camera" if not robot else "steps per annotated camera", report.cameras),
        (f"{what} per status", report.statuses),
        ("box provenance", report.box_sources),
        *([("box origin", report.box_origins)] if report.box_origins else []),
    ]:
        console.print(_counts_table(title, counts, report.rows))
    sizes = Table(title="boxes", title_justify="left")
    for column in ("measure", "count", "min", "median", "mean", "max"):
        sizes.add_column(column, justify="left" if column == "measure" else "right")
    boxes = report.boxes
    for name, dist in [("area / image area", boxes.area_fraction), ("width px", boxes.width_px),
                       ("height px", boxes.height_px), ("aspect w/h", boxes.aspect),
                       ("chosen score", report.scores.distribution)]:
        s = dist.summary
        sizes.add_row(name, f"{s.count:,}", _fmt(s.min), _fmt(s.median), _fmt(s.mean),
                      _fmt(s.max))
    console.print(sizes)
    if boxes.with_box:
        console.print(_histogram_table("box area / image area", boxes.area_fraction))
        console.print(_histogram_table("box aspect (w/h)", boxes.aspect))
    if report.scores.distribution.summary.count:
        console.print(_histogram_table(
            f"chosen box score ({report.scores.missing} boxes without a score)",
            report.scores.distribution))
    for title, counts in [("review reasons", report.reasons),
                          ("quality flags", report.quality_flags), ("step flags", report.flags)]:
        if counts:
            console.print(_counts_table(title, counts, report.rows))
    if out is not None:
        paths = write_stats(report, out)
        typer.echo(f"wrote {', '.join(p.name for p in paths)} to {out}")

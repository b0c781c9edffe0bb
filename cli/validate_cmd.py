"""``ovla-data validate``: checksums, schema, row counts and box sanity of a shard set."""

from __future__ import annotations

from pathlib import Path

import typer

from ovla_data.validate import validate_shard_set


def validate(
    shardset: Path = typer.Argument(..., help="A shard-set directory."),
    quick: bool = typer.Option(False, "--quick", help="Check files only, not every row."),
) -> None:
    """Check a shard set; exit 1 and list what is wrong, and where, on any problem.

    Example: ovla-data validate data/sim-captures
    """
    report = validate_shard_set(shardset, check_rows=not quick)
    for problem in report.problems:
        typer.echo(f"{problem}", err=True)
    if report.suppressed:
        typer.echo(f"... and {report.suppressed} more row problems", err=True)
    if not report.ok:
        count = len(report.problems) + report.suppressed
        typer.echo(f"INVALID: {count} problem(s) in {shardset}", err=True)
        raise typer.Exit(1)
    typer.echo(f"OK: {report.num_rows} rows in {report.files_checked} files, "
               f"{report.rows_checked} rows and {report.boxes_checked} boxes checked")

"""``ovla-data inspect``: what a shard set holds, at a glance."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from ovla_data.shards import ShardReader


def _summarise(value, depth: int = 0) -> str:
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>"
    if isinstance(value, dict):
        if set(value) == {"bytes", "path"} and isinstance(value["bytes"], (bytes, bytearray)):
            return f"<image {len(value['bytes'])} bytes>"
        return "{" + ", ".join(f"{k}: {_summarise(v, depth + 1)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        if len(value) > 6:
            return f"[{', '.join(_summarise(v, depth + 1) for v in value[:6])}, … {len(value)}]"
        return "[" + ", ".join(_summarise(v, depth + 1) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.6g}"
    return repr(value) if isinstance(value, str) else str(value)


def inspect(
    shardset: Path = typer.Argument(..., help="A shard-set directory."),
    rows: int = typer.Option(3, "--rows", "-n", min=0, help="How many first rows to show."),
    as_json: bool = typer.Option(False, "--json", help="Print the manifest as JSON and exit."),
) -> None:
    """Show a shard set's manifest summary, counts and first rows.

    Example: ovla-data inspect data/sim-captures --rows 5
    """
    reader = ShardReader(shardset)
    manifest = reader.manifest
    if as_json:
        typer.echo(manifest.model_dump_json(indent=2))
        return
    console = Console()
    summary = Table(show_header=False, box=None)
    total_bytes = sum(f.bytes for f in manifest.files)
    for key, value in [
        ("shard set", str(shardset)),
        ("kind", f"{manifest.kind} ({manifest.row_model})"),
        ("rows", f"{manifest.num_rows:,}"),
        ("files", f"{len(manifest.files)} ({total_bytes / 2**20:.1f} MiB)"),
        ("made by", f"{manifest.created_by.tool} {manifest.created_by.version} at "
                    f"{manifest.created_by.created_at}"),
        ("command", manifest.created_by.command),
        ("parents", ", ".join(p.path for p in manifest.parents) or "-"),
        ("quarantined", str(len(manifest.quarantine))),
        *[(f"info.{k}", _summarise(v)) for k, v in manifest.info.items()],
    ]:
        summary.add_row(f"[bold]{key}[/bold]", value)
    console.print(summary)
    for i, row in enumerate(reader.iter_rows()):
        if i >= rows:
            break
        console.print(f"\n[bold]row {i}[/bold]")
        for key, value in row.items():
            console.print(f"  {key}: {_summarise(value)}", markup=False, highlight=False)

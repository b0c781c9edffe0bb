"""``ovla-data export``: a mixed shard set in a trainer's format."""

from __future__ import annotations

from pathlib import Path

import typer

from ovla_data.cli._progress import progress_bar


def export(
    mixed: Path = typer.Argument(..., help="A mixed shard set (ovla-data mix output)."),
    fmt: str = typer.Option(..., "--format", "-f",
                            help="llamafactory, qwen-vl, dexvla-hdf5, lerobot or coco."),
    out: Path = typer.Option(..., "--out", "-o", help="The folder to write (new or empty)."),
    name: str = typer.Option("ovla_mix", "--name",
                             help="llamafactory: the dataset's name in dataset_info.json."),
    jsonl: bool = typer.Option(False, "--jsonl", help="qwen-vl: JSON lines, not one list."),
    memory_mb: int = typer.Option(1024, "--memory-mb",
                                  help="dexvla-hdf5, lerobot: encoded frames held at once."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier export."),
) -> None:
    """Write a mixed shard set for a trainer: LLaMA-Factory, Qwen-VL, DexVLA, LeRobot, COCO.

    Example: ovla-data export data/mixed --format llamafactory --out exports/llamafactory

    Example: ovla-data export data/mixed --format dexvla-hdf5 --out exports/dexvla
    """
    from ovla_data.export import FORMATS, ExportError
    from ovla_data.export import export as run_export
    from ovla_data.export.common import open_mixed

    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; available: {', '.join(FORMATS)}")
    options: dict = {"overwrite": overwrite}
    if fmt == "llamafactory":
        options["name"] = name
    if fmt == "qwen-vl":
        options["jsonl"] = jsonl
    if fmt in ("dexvla-hdf5", "lerobot"):
        options["budget_bytes"] = memory_mb * 2**20
    total = None if fmt in ("dexvla-hdf5", "lerobot") else len(open_mixed(mixed))
    with progress_bar(f"exporting ({fmt})", total) as advance:
        summary = run_export(mixed, fmt, out, progress=advance, **options)
    what = f"{summary.samples:,} samples"
    if summary.episodes:
        what += f" in {summary.episodes:,} episodes"
    typer.echo(f"wrote {what} and {summary.images:,} images to {out} ({fmt})")
    for reason, count in summary.skipped.items():
        typer.echo(f"  skipped {count:,}: {reason}")
    for note in summary.notes:
        typer.echo(f"  note: {note}")

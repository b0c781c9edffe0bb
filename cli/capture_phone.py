"""``ovla-data capture phone``: a folder of phone photos into an image shard set."""

from __future__ import annotations

import re
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from ovla_data.capture.images import DEFAULT_MAX_PIXELS, CaptureSummary, QualityThresholds

_DEFAULTS = QualityThresholds()


def parse_pixels(value: str) -> int:
    """``100M``, ``100MP``, ``2.5e7`` or ``25000000`` as a pixel count."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*(m|mp)?\s*", value.lower())
    if not match:
        raise typer.BadParameter(f"expected a pixel count like 100M or 25000000, got {value!r}")
    number = float(match.group(1)) * (1e6 if match.group(2) else 1)
    if number < 1:
        raise typer.BadParameter(f"must be at least 1 pixel, got {value!r}")
    return int(number)


def print_summary(summary: CaptureSummary, elapsed: float) -> None:
    """The per-object table and what was quarantined, ignored or noted, on stdout."""
    console = Console(highlight=False)
    if not console.is_terminal:  # a log file or a pipe: one line per row, easy to grep
        console = Console(highlight=False, width=160)
    table = Table(title=f"{summary.rows} rows written to {summary.out_dir} in {elapsed:.1f} s")
    for column in ("object", "inputs", "kept", "dropped", "duplicates", "quarantined"):
        table.add_column(column, justify="left" if column == "object" else "right",
                         no_wrap=column == "object")
    table.add_column("flagged, by reason", ratio=1)
    for name, counts in sorted(summary.objects.items()):
        flagged = ", ".join(f"{k} {v}" for k, v in sorted(counts.flagged.items())) or "-"
        table.add_row(name, str(counts.inputs), str(counts.kept), str(counts.dropped),
                      str(counts.duplicates), str(counts.quarantined), flagged)
    unassigned = len(summary.quarantine) - sum(c.quarantined for c in summary.objects.values())
    if unassigned:
        table.add_row("(no object)", str(unassigned), "0", "0", "0", str(unassigned), "-")
    console.print(table)
    if summary.duplicates:
        console.print(f"exact duplicates stored once: {summary.duplicates} skipped")
    if summary.quarantine:
        reasons = ", ".join(f"{n} {code}" for code, n in summary.quarantine_reasons().most_common())
        console.print(f"quarantined {len(summary.quarantine)} inputs ({reasons}), listed in the "
                      f"manifest (ovla-data inspect {summary.out_dir} --json):")
        for entry in summary.quarantine[:10]:
            console.print(f"  {entry.path}: {entry.reason}", markup=False)
        if len(summary.quarantine) > 10:
            console.print(f"  ... and {len(summary.quarantine) - 10} more")
    if summary.ignored:
        console.print(f"ignored {summary.ignored} files that are not photos (by extension)")
    for note in summary.notes:
        console.print(f"note: {note}", markup=False)


def phone(
    photos: Path = typer.Argument(..., help="Folder of photos, searched recursively; without "
                                            "--object each sub-folder names an object."),
    out: Path = typer.Option(..., "--out", "-o", help="The shard set to write."),
    object_name: str | None = typer.Option(None, "--object",
                                           help="Every photo shows this object."),
    max_side: int | None = typer.Option(None, "--max-side", min=1,
                                        help="Shrink so the longer side is at most N pixels."),
    max_pixels: str = typer.Option(f"{DEFAULT_MAX_PIXELS // 10**6}M", "--max-pixels",
                                   help="Quarantine images whose header claims more pixels "
                                        "(decompression bombs), e.g. 100M."),
    drop_flagged: bool = typer.Option(False, "--drop-flagged",
                                      help="Do not store photos a quality check flagged."),
    strict: bool = typer.Option(False, "--strict", help="Stop with an error at the first bad "
                                                        "file instead of quarantining it."),
    workers: int | None = typer.Option(None, "--workers", "-j", min=1,
                                       help="Processes (default: one per core)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing shard set."),
    blur: float = typer.Option(_DEFAULTS.blur, "--blur-threshold",
                               help="Flag 'blurry' below this sharpness (Laplacian variance)."),
    min_side: int = typer.Option(_DEFAULTS.min_side, "--min-side",
                                 help="Flag 'too_small' when the shorter side is under N px."),
    near_duplicate: int = typer.Option(_DEFAULTS.near_duplicate, "--near-duplicate",
                                       help="Flag 'near_duplicate' at this pHash distance (of "
                                            "64 bits) or less; -1 turns it off."),
) -> None:
    """Ingest phone photos: oriented, 8-bit RGB, quality-flagged, bad files quarantined.

    Example: ovla-data capture phone photos/ --out data/phone --max-side 1024

    Example: ovla-data capture phone IMG_folder/ --object "brown toy cat" --out data/cat
    """
    from ovla_data.capture.phone import capture_phone, find_photos
    from ovla_data.cli._progress import progress_bar
    from ovla_data.shards import check_output

    check_output(out, overwrite=overwrite)
    limit = parse_pixels(max_pixels)
    thresholds = QualityThresholds(blur=blur, min_side=min_side, near_duplicate=near_duplicate)
    total = len(find_photos(photos, object_name).files)
    started = time.perf_counter()
    with progress_bar("capturing photos", total) as advance:
        summary = capture_phone(photos, out, object_name=object_name, max_side=max_side,
                                drop_flagged=drop_flagged, strict=strict, workers=workers,
                                overwrite=overwrite, progress=advance, max_pixels=limit,
                                thresholds=thresholds)
    print_summary(summary, time.perf_counter() - started)

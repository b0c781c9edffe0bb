"""``ovla-data preview``: a contact sheet PNG of a shard set's samples with their boxes."""

from __future__ import annotations

from pathlib import Path

import typer


def preview(
    shardset: Path = typer.Argument(..., help="An image or robot-step shard set (captured, "
                                              "annotated or reviewed)."),
    out: Path = typer.Option(..., "--out", "-o", help="The PNG to write."),
    objects: list[str] = typer.Option([], "--object", help="Only this object (repeatable)."),
    statuses: list[str] = typer.Option([], "--status",
                                       help="Only rows of this review status, e.g. "
                                            "needs_review (repeatable)."),
    episodes: list[str] = typer.Option([], "--episode",
                                       help="Robot steps: only this episode (repeatable)."),
    per_object: int = typer.Option(8, "--per-object", "-n", min=1, max=100,
                                   help="Thumbnails per row (robot sets: steps per episode, "
                                        "keyframes first)."),
    thumb: int = typer.Option(256, "--thumb", min=32, max=2048,
                              help="Thumbnail size in pixels."),
    max_rows: int = typer.Option(50, "--max-rows", min=1,
                                 help="At most this many rows (objects, or episodes)."),
) -> None:
    """One row per object (robot sets: per episode) of thumbnails with their boxes drawn.

    Candidates are thin yellow boxes, the chosen box is thick in its status's colour with the
    object and score, sim ground truth is dashed magenta; robot keyframes are solid, propagated
    steps dashed.

    Example: ovla-data preview data/annotated --out sheet.png --status needs_review

    Example: ovla-data preview data/robot-annotated --out episodes.png --per-object 6
    """
    from ovla_data.report import render_preview

    result = render_preview(shardset, out, objects=objects, statuses=statuses,
                            episodes=episodes, per_object=per_object, thumb=thumb,
                            max_rows=max_rows)
    what = "episodes" if result.kind == "robot_step" else "objects"
    typer.echo(f"wrote {result.path}: {result.width}x{result.height} px, "
               f"{len(result.cells)} thumbnails in {len(result.groups)} rows "
               f"({what}: {', '.join(result.groups)})")
    if result.hidden:
        typer.echo(f"{result.hidden} more {what} not shown: raise --max-rows or pass --object")

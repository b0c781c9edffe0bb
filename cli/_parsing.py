"""Parsers of option values shared by several commands (pixels, sizes)."""

from __future__ import annotations

import typer


def parse_box(value: str) -> tuple[float, float, float, float]:
    parts = value.replace(" ", "").split(",")
    try:
        x1, y1, x2, y2 = (float(p) for p in parts)
    except ValueError:
        raise typer.BadParameter(f"expected x1,y1,x2,y2 in pixels, got {value!r}") from None
    return x1, y1, x2, y2


def parse_size(value: str) -> tuple[int, int]:
    try:
        width, height = (int(p) for p in value.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT in pixels, got {value!r}") from None
    if width <= 0 or height <= 0:
        raise typer.BadParameter(f"width and height must be positive, got {value!r}")
    return width, height

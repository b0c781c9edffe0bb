"""Small plots drawn with OpenCV (matplotlib is not a dependency): bars, histograms, grids.

Each panel function returns a BGR ``uint8`` image, so panels can be tiled with ``grid`` and
written with ``write_png`` (atomically: a temporary name, then a rename).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ovla_data.report.errors import ReportError
from ovla_data.shards import write_atomic

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
GREY = (150, 150, 150)
BAR_COLOR = (200, 140, 40)
"""Default bar colour (BGR)."""

PANEL_SIZE = (480, 300)
"""(width, height) of one panel in pixels."""


def ascii_text(text: str, limit: int | None = None) -> str:
    """Text OpenCV's Hershey fonts can draw (non-ASCII becomes ``?``), cut to ``limit``."""
    text = " ".join(str(text).split()).encode("ascii", "replace").decode("ascii")
    if limit is not None and len(text) > limit:
        text = text[: max(1, limit - 1)] + "~"
    return text


def put_text(image: np.ndarray, text: str, org: tuple[int, int], *, scale: float = 0.4,
             color: tuple[int, int, int] = BLACK, thickness: int = 1) -> None:
    import cv2

    cv2.putText(image, ascii_text(text), (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX,
                scale, color, thickness, cv2.LINE_AA)


def text_width(text: str, scale: float = 0.4, thickness: int = 1) -> int:
    import cv2

    (width, _), _ = cv2.getTextSize(ascii_text(text), cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    return int(width)


def _number(value: float) -> str:
    if float(value).is_integer():
        return str(int(value))
    return f"{value:.3g}"


def bar_panel(title: str, items: Sequence[tuple[str, float]], *,
              size: tuple[int, int] = PANEL_SIZE, color: tuple[int, int, int] = BAR_COLOR,
              limit: int = 14, full: float | None = None) -> np.ndarray:
    """Horizontal bars, one per (label, value), in the order given; at most ``limit`` bars
    (the rest are summed into ``other``). A bar of value ``full`` (default: the largest) spans
    the panel."""
    import cv2

    width, height = size
    canvas = np.full((height, width, 3), 255, np.uint8)
    put_text(canvas, title, (10, 22), scale=0.5)
    items = [(str(k), float(v)) for k, v in items]
    if len(items) > limit:
        items = items[: limit - 1] + [("other", sum(v for _, v in items[limit - 1:]))]
    if not items:
        put_text(canvas, "no data", (10, height // 2), color=GREY)
        return canvas
    top = full if full is not None else max(max(v for _, v in items), 1e-12)
    label_w = min(width // 3, max(text_width(k) for k, _ in items) + 16)
    value_w = max(text_width(_number(v)) for _, v in items) + 12
    row_h = min(30.0, (height - 40) / len(items))
    for i, (name, value) in enumerate(items):
        y0 = int(36 + i * row_h)
        y1 = int(36 + (i + 0.75) * row_h)
        length = int((width - label_w - value_w - 10) * value / top)
        put_text(canvas, ascii_text(name, 18), (8, (y0 + y1) // 2 + 4))
        if length > 0:
            cv2.rectangle(canvas, (label_w, y0), (label_w + length, y1), color, -1)
        put_text(canvas, _number(value), (label_w + length + 4, (y0 + y1) // 2 + 4))
    return canvas


def edge_label(edge: float) -> str:
    return "inf" if math.isinf(edge) else f"{edge:g}"


def histogram_panel(title: str, counts: Sequence[int], edges: Sequence[float], *,
                    size: tuple[int, int] = PANEL_SIZE,
                    color: tuple[int, int, int] = BAR_COLOR) -> np.ndarray:
    """Vertical bars of a histogram; ``edges`` has one more entry than ``counts`` (the last
    may be ``inf`` for an open-ended bin)."""
    import cv2

    if len(edges) != len(counts) + 1:
        raise ReportError(f"a histogram of {len(counts)} bins needs {len(counts) + 1} edges, "
                          f"got {len(edges)}")
    width, height = size
    canvas = np.full((height, width, 3), 255, np.uint8)
    put_text(canvas, title, (10, 22), scale=0.5)
    values = np.asarray(counts, dtype=np.float64)
    if values.size == 0 or values.sum() == 0:
        put_text(canvas, "no data", (10, height // 2), color=GREY)
        return canvas
    left, right, base, ceiling = 30, width - 20, height - 36, 50
    bar_w = (right - left) / len(values)
    top = values.max()
    cv2.line(canvas, (left, base), (right, base), GREY, 1)
    for i, count in enumerate(values):
        x0 = int(left + i * bar_w)
        x1 = int(left + (i + 1) * bar_w) - 2
        y0 = int(base - (base - ceiling) * count / top)
        if count > 0:
            cv2.rectangle(canvas, (x0 + 1, y0), (x1, base), color, -1)
            put_text(canvas, _number(count), (x0 + 2, y0 - 4), scale=0.35)
        put_text(canvas, edge_label(edges[i]), (x0, base + 14 + 12 * (i % 2)), scale=0.33)
    put_text(canvas, edge_label(edges[-1]), (right - 14, base + 14 + 12 * (len(values) % 2)),
             scale=0.33)
    return canvas


def grid(panels: Sequence[np.ndarray], columns: int = 2, pad: int = 8) -> np.ndarray:
    """Tile panels (any sizes) into rows of ``columns``, on white with ``pad`` pixels apart."""
    if not panels:
        raise ReportError("nothing to plot")
    columns = max(1, min(columns, len(panels)))
    rows = [panels[i:i + columns] for i in range(0, len(panels), columns)]
    cell_w = max(p.shape[1] for p in panels)
    heights = [max(p.shape[0] for p in row) for row in rows]
    canvas = np.full((sum(heights) + pad * (len(rows) + 1), columns * cell_w + pad * (columns + 1),
                      3), 255, np.uint8)
    y = pad
    for row, row_h in zip(rows, heights, strict=True):
        for c, panel in enumerate(row):
            x = pad + c * (cell_w + pad)
            canvas[y:y + panel.shape[0], x:x + panel.shape[1]] = panel
        y += row_h + pad
    return canvas


def encode_png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ReportError("the image could not be encoded as PNG")
    return buf.tobytes()


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write a BGR image as PNG, atomically (creating the parent folder)."""
    path = Path(path)
    if path.exists() and path.is_dir():
        raise ReportError(f"{path} is a directory: give a .png file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, encode_png(image))
    return path

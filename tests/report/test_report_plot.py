"""The OpenCV plot helpers: panels of the right size, bars drawn, atomic PNG writes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ovla_data.report import ReportError
from ovla_data.report.plot import (
    BAR_COLOR,
    ascii_text,
    bar_panel,
    grid,
    histogram_panel,
    write_png,
)


def _bar_pixels(image: np.ndarray) -> int:
    return int(np.all(image == np.asarray(BAR_COLOR, np.uint8), axis=-1).sum())


def test_bar_panel_lengths_follow_values():
    image = bar_panel("t", [("a", 10), ("b", 5)], size=(400, 200))
    assert image.shape == (200, 400, 3)
    rows = np.all(image == np.asarray(BAR_COLOR, np.uint8), axis=-1)
    lengths = sorted({int(r.sum()) for r in rows if r.any()})
    assert len(lengths) == 2 and lengths[1] == pytest.approx(2 * lengths[0], abs=2)


def test_bar_panel_folds_the_tail_into_other():
    many = [(f"k{i}", 1) for i in range(30)]
    few = bar_panel("t", many, limit=5)
    assert _bar_pixels(few) > 0


def test_histogram_panel_and_grid(tmp_path):
    panel = histogram_panel("h", [1, 0, 3], [0, 1, 2, float("inf")], size=(300, 200))
    assert panel.shape == (200, 300, 3) and _bar_pixels(panel) > 100
    empty = histogram_panel("h", [0, 0], [0, 1, 2], size=(300, 200))
    assert _bar_pixels(empty) == 0
    tiled = grid([panel, empty, panel], columns=2, pad=4)
    assert tiled.shape == (2 * 200 + 12, 2 * 300 + 12, 3)
    path = write_png(tmp_path / "sub" / "p.png", tiled)
    assert np.array_equal(cv2.imread(str(path)), tiled)
    assert not list(path.parent.glob(".*.tmp"))


def test_bad_inputs():
    with pytest.raises(ReportError, match="needs 3 edges"):
        histogram_panel("h", [1, 2], [0, 1])
    with pytest.raises(ReportError, match="nothing to plot"):
        grid([])


@pytest.mark.parametrize(("text", "limit", "expected"), [
    ("apple", None, "apple"),
    ("pomme de\nterre", None, "pomme de terre"),
    ("café", None, "caf?"),
    ("a-very-long-object-name", 8, "a-very-~"),
])
def test_ascii_text(text, limit, expected):
    assert ascii_text(text, limit) == expected


def test_library_import_stays_light():
    import subprocess
    import sys

    code = ("import sys; from ovla_data.report import render_preview, compute_stats\n"
            "print(sorted({'cv2', 'typer', 'rich', 'torch'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"

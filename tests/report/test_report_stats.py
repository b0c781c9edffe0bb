"""``ovla-data stats``: counts, box sizes, scores and flags, in the terminal and on disk."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from ovla_data.report import Histogram, compute_stats, write_stats
from ovla_data.report.plot import BAR_COLOR, PANEL_SIZE
from ovla_data.report.stats import PLOT_FILES

from helpers import invoke, run_cli


def _bins(stats_json: dict) -> dict[float, int]:
    """Non-empty bins of a histogram in stats.json, by lower edge."""
    hist = stats_json["histogram"]
    return {edge: count for edge, count in zip(hist["edges"], hist["counts"], strict=False)
            if count}


def test_image_stats_json_and_plots(image_set, tmp_path):
    out = tmp_path / "stats"
    result = invoke("stats", str(image_set), "--out", str(out))
    assert result.exit_code == 0, result.output
    for text in ("rows per object", "apple", "banana", "needs_review", "low_score", "blur"):
        assert text in result.output
    assert sorted(p.name for p in out.iterdir()) == sorted(["stats.json", *PLOT_FILES])
    data = json.loads((out / "stats.json").read_text())
    assert data["rows"] == 6 and data["kind"] == "image"
    assert data["objects"] == {"apple": 3, "pear": 2, "banana": 1}
    assert list(data["objects"]) == ["apple", "pear", "banana"]  # by count, then name
    assert data["statuses"] == {"needs_review": 3, "auto": 2, "corrected": 1}
    assert data["sources"] == {"phone": 6} and data["cameras"] == {"-": 6}
    assert data["box_sources"] == {"model": 4, "human": 1}
    assert data["reasons"] == {"low_score": 2, "ambiguous": 1, "no_detection": 1}
    assert data["quality_flags"] == {"blur": 1} and data["flags"] == {}
    boxes = data["boxes"]
    assert (boxes["source"], boxes["with_box"], boxes["without_box"]) == ("box", 5, 1)
    # four TOP boxes (a quarter of the image, 32x24) and one hand-drawn EDIT (0.625, 48x40)
    assert _bins(boxes["area_fraction"]) == {0.2: 4, 0.5: 1}
    assert _bins(boxes["width_px"]) == {32.0: 5}
    assert _bins(boxes["height_px"]) == {16.0: 4, 32.0: 1}
    assert _bins(boxes["aspect"]) == {1.25: 4, 0.8: 1}
    assert boxes["width_px"]["histogram"]["edges"][-1] is None  # open-ended, as JSON null
    assert boxes["area_fraction"]["summary"] == pytest.approx(
        {"count": 5, "min": 0.25, "median": 0.25, "mean": 0.325, "max": 0.625})
    # the chosen box's score: .9 .2 .4 .8 (the hand-drawn box has none)
    scores = data["scores"]
    assert scores["missing"] == 1
    assert _bins(scores["distribution"]) == {0.2: 1, 0.4: 1, 0.8: 1, 0.9: 1}
    assert scores["distribution"]["summary"]["mean"] == pytest.approx(0.575)
    counts = cv2.imread(str(out / "counts.png"))
    width, height = PANEL_SIZE
    assert counts.shape == (2 * height + 24, 2 * width + 24, 3)
    assert np.all(counts == np.asarray(BAR_COLOR, np.uint8), axis=-1).sum() > 1000
    for name in PLOT_FILES:
        image = cv2.imread(str(out / name))
        assert image is not None and image.std() > 10, name


def test_robot_stats(robot_set):
    stats = compute_stats(robot_set)
    assert (stats.kind, stats.rows, stats.episodes, stats.keyframes) == ("robot_step", 16, 2, 5)
    assert stats.objects == {"apple": 10, "cup": 6}
    assert stats.episodes_per_object == {"apple": 1, "cup": 1}
    assert stats.sources == {"test": 16} and stats.cameras == {"right": 16}
    assert stats.statuses == {"auto": 15, "needs_review": 1}
    assert stats.box_origins == {"propagated": 11, "detected": 5}
    assert stats.flags == {"frozen": 1} and stats.reasons == {"low_score": 1}
    # the 20x14 box on 32x24 frames
    assert stats.boxes.with_box == 16
    assert stats.boxes.area_fraction.summary.max == pytest.approx(20 * 14 / (32 * 24))
    assert stats.boxes.width_px.summary.median == 20.0
    assert stats.scores.distribution.summary.count == 16
    assert stats.scores.distribution.histogram.counts[-1] == 15  # 0.9 in the last bin


def test_captured_sets(sim_set, shard_set_factory):
    sim = compute_stats(sim_set)
    assert sim.statuses == {"captured": 4} and sim.sources == {"sim": 4}
    assert (sim.boxes.source, sim.boxes.with_box) == ("truth.modal", 4)
    assert sim.box_sources == {"sim": 4}
    assert sim.scores.distribution.summary.count == 0
    steps = compute_stats(shard_set_factory(10, kind="robot"))
    assert (steps.rows, steps.episodes, steps.keyframes) == (10, 2, 0)
    assert (steps.boxes.source, steps.boxes.with_box, steps.boxes.without_box) == ("none", 0, 10)
    phone = compute_stats(shard_set_factory(3, kind="captured"))
    assert phone.objects == {"apple": 3} and phone.boxes.source == "none"


def test_plots_of_a_set_without_boxes_still_draw(shard_set_factory, tmp_path):
    paths = write_stats(compute_stats(shard_set_factory(2, kind="captured")), tmp_path / "s")
    assert [p.name for p in paths] == ["stats.json", *PLOT_FILES]
    assert all(cv2.imread(str(p)) is not None for p in paths[1:])


def test_progress_is_called_per_batch(image_set):
    seen = []
    compute_stats(image_set, progress=seen.append)
    assert sum(seen) == 6


def test_stats_as_a_subprocess(robot_set, tmp_path):
    proc = run_cli("stats", str(robot_set), "--out", str(tmp_path / "robot-stats"))
    assert proc.returncode == 0, proc.stderr
    assert "episodes per object" in proc.stdout and "frozen" in proc.stdout
    data = json.loads((tmp_path / "robot-stats" / "stats.json").read_text())
    assert data["episodes"] == 2 and data["box_origins"] == {"propagated": 11, "detected": 5}


def test_errors_are_one_line(image_set, tmp_path):
    missing = invoke("stats", str(tmp_path / "nope"))
    assert missing.exit_code == 2
    assert missing.output.strip().splitlines() == [
        f"ovla-data: error: {tmp_path / 'nope'}: no such shard set"]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = invoke("stats", str(image_set), "--out", str(blocker))
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        f"ovla-data: error: {blocker} is a file: --out takes a folder for stats.json and plots"]


@pytest.mark.parametrize(("values", "edges", "counts"), [
    ([], [0, 1, 2], [0, 0]),
    ([0.0, 0.5, 1.0, 1.5, 2.0], [0, 1, 2], [2, 3]),  # an inner edge counts above, 2 in the last
    ([-1.0, 5.0], [0, 1, 2], [1, 1]),  # out of range: clipped into the end bins
    ([3.0, 1e9], [0, 1, 2, float("inf")], [0, 0, 2]),
])
def test_histogram_bins(values, edges, counts):
    assert Histogram.of(values, edges).counts == counts

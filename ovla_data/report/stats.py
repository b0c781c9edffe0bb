"""What a shard set holds, in numbers: counts, box sizes and aspects, scores, flags.

Counts are per object, source (robot: dataset), camera (robot: the annotated camera) and
review status; box sizes (fraction of the image's area, width and height in pixels) and aspects
(width / height) are of the chosen box (annotated sets) or of the sim truth's visible box
(captures); the score is the chosen box's (``provenance.score``, else the candidate it equals).
Flags are annotate's ``reasons``, capture's ``quality_flags`` and robot steps' ``flags``.

Only a column projection is read (no image bytes). ``write_stats`` writes ``stats.json`` and
PNG plots drawn with OpenCV (``ovla_data.report.plot``).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ovla_data.report import plot
from ovla_data.report._rows import (
    check_reportable,
    chosen_score,
    image_size,
    is_robot,
    label,
    status_of,
    truth_box,
)
from ovla_data.report.errors import ReportError
from ovla_data.shards import ShardReader, write_atomic

INF = math.inf
AREA_EDGES = (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0)
"""Bins of a box's area as a fraction of its image's area."""
PIXEL_EDGES = (0.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0, 2048.0, INF)
"""Bins of a box's width or height in pixels (the last is open-ended)."""
ASPECT_EDGES = (0.0, 0.25, 0.5, 0.67, 0.8, 1.25, 1.5, 2.0, 4.0, INF)
"""Bins of a box's aspect, width / height (the last is open-ended)."""
SCORE_EDGES = tuple(float(v) for v in np.round(np.linspace(0.0, 1.0, 11), 2))
"""Bins of the chosen box's score."""

PLOT_FILES = ("counts.png", "boxes.png", "scores.png", "flags.png")
"""The PNG plots ``write_stats`` writes beside ``stats.json``."""


@dataclass
class Histogram:
    """Counts per bin; ``edges`` has one more entry than ``counts`` (``inf``: open-ended; a
    value on an inner edge counts in the bin above it, the last finite edge in the last bin)."""

    edges: list[float]
    counts: list[int]

    @classmethod
    def of(cls, values: Iterable[float], edges: Iterable[float]) -> Histogram:
        edges = [float(e) for e in edges]
        data = np.asarray(list(values), dtype=np.float64)
        bins = len(edges) - 1
        index = np.clip(np.searchsorted(edges, data, side="right") - 1, 0, bins - 1)
        counts = np.bincount(index, minlength=bins) if data.size else np.zeros(bins, int)
        return cls(edges=edges, counts=[int(c) for c in counts])


@dataclass
class Summary:
    """count, min, median, mean, max of some values (None when there are none)."""

    count: int = 0
    min: float | None = None
    median: float | None = None
    mean: float | None = None
    max: float | None = None

    @classmethod
    def of(cls, values: Iterable[float]) -> Summary:
        data = np.asarray(list(values), dtype=np.float64)
        if data.size == 0:
            return cls()
        return cls(int(data.size), float(data.min()), float(np.median(data)),
                   float(data.mean()), float(data.max()))


@dataclass
class Distribution:
    summary: Summary
    histogram: Histogram

    @classmethod
    def of(cls, values: list[float], edges: Iterable[float]) -> Distribution:
        return cls(Summary.of(values), Histogram.of(values, edges))


@dataclass
class BoxStats:
    """Sizes of the rows' boxes; ``source`` says which box: ``box`` (chosen), ``truth.modal``
    (sim captures) or ``none`` (captures without truth)."""

    source: str
    with_box: int
    without_box: int
    area_fraction: Distribution
    width_px: Distribution
    height_px: Distribution
    aspect: Distribution


@dataclass
class ScoreStats:
    """The chosen box's score; ``missing``: rows with a box but no score (drawn by a person)."""

    missing: int
    distribution: Distribution


@dataclass
class ShardSetStats:
    """Everything ``ovla-data stats`` reports; counts are dicts sorted by count, then name."""

    shard_set: str
    kind: str
    row_model: str
    rows: int
    objects: dict[str, int]
    sources: dict[str, int]
    cameras: dict[str, int]
    statuses: dict[str, int]
    box_sources: dict[str, int]
    boxes: BoxStats
    scores: ScoreStats
    reasons: dict[str, int]
    quality_flags: dict[str, int]
    flags: dict[str, int]
    episodes: int | None = None
    episodes_per_object: dict[str, int] = field(default_factory=dict)
    box_origins: dict[str, int] = field(default_factory=dict)
    keyframes: int | None = None

    def to_dict(self) -> dict:
        """As plain JSON values (an open-ended bin edge, ``inf``, becomes ``null``)."""
        def clean(value):
            if isinstance(value, float) and math.isinf(value):
                return None
            if isinstance(value, dict):
                return {k: clean(v) for k, v in value.items()}
            if isinstance(value, list):
                return [clean(v) for v in value]
            return value

        return clean(asdict(self))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def _sorted(counter: Counter) -> dict[str, int]:
    return dict(sorted(counter.items(), key=lambda kv: (-kv[1], kv[0])))


def _columns(reader: ShardReader, robot: bool) -> list[str]:
    names = set(reader.schema.names)
    if robot:
        wanted = ["object", "dataset", "episode_id", "cameras", "annotated_camera", "widths",
                  "heights", "flags"]
    else:
        wanted = ["object", "source", "camera", "width", "height", "quality_flags"]
    wanted += ["box", "provenance", "candidates", "status", "reasons", "box_origin", "keyframe"]
    columns = [c for c in wanted if c in names]
    if "box" not in names:  # captures: the sim truth's visible box, without the masks' bytes
        columns.append("truth.list.element.modal" if robot else "truth.modal")
    return columns


def compute_stats(shardset: str | Path | ShardReader, *,
                  progress: Callable[[int], None] | None = None) -> ShardSetStats:
    """Count and measure an image or robot-step shard set (a path or an open reader; reads no
    image bytes).

    ``progress(n)`` is called after every batch of ``n`` rows.

    Examples:
        >>> stats = compute_stats("data/sim-annotated")
        >>> stats.objects, stats.boxes.area_fraction.summary.median
    """
    reader = shardset if isinstance(shardset, ShardReader) else ShardReader(shardset)
    check_reportable(reader)
    robot = is_robot(reader)
    annotated = "box" in reader.schema.names
    columns = _columns(reader, robot)
    counts: dict[str, Counter] = {k: Counter() for k in (
        "objects", "sources", "cameras", "statuses", "box_sources", "reasons", "quality_flags",
        "flags", "box_origins")}
    episodes: dict[str, str] = {}
    areas: list[float] = []
    widths: list[float] = []
    heights: list[float] = []
    aspects: list[float] = []
    scores: list[float] = []
    rows = without_box = missing_score = keyframes = 0
    for batch in reader.iter_batches(columns=columns):
        for row in batch.to_pylist():
            rows += 1
            counts["objects"][label(row.get("object"))] += 1
            counts["sources"][label(row.get("dataset" if robot else "source"))] += 1
            counts["cameras"][label(row.get("annotated_camera" if robot else "camera"))] += 1
            counts["statuses"][status_of(row)] += 1
            for key in ("reasons", "quality_flags", "flags"):
                counts[key].update(row.get(key) or ())
            if robot:
                episodes.setdefault(row["episode_id"], label(row.get("object")))
                if "box_origin" in row:
                    counts["box_origins"][label(row["box_origin"])] += 1
                keyframes += bool(row.get("keyframe"))
            box = row.get("box") if annotated else truth_box(row, robot)
            if annotated and row.get("provenance"):
                counts["box_sources"][row["provenance"]["source"]] += 1
            elif box is not None:
                counts["box_sources"]["sim" if not annotated else "-"] += 1
            if box is None:
                without_box += 1
                continue
            w_img, h_img = image_size(row, robot)
            w = max(0.0, box["x2"] - box["x1"])
            h = max(0.0, box["y2"] - box["y1"])
            areas.append(w * h / float(w_img * h_img))
            widths.append(w)
            heights.append(h)
            if h > 0:
                aspects.append(w / h)
            if annotated:
                score = chosen_score(row)
                if score is None:
                    missing_score += 1
                else:
                    scores.append(score)
        if progress is not None:
            progress(batch.num_rows)
    per_episode = Counter(episodes.values())
    return ShardSetStats(
        shard_set=str(reader.directory),
        kind=reader.kind,
        row_model=reader.manifest.row_model,
        rows=rows,
        objects=_sorted(counts["objects"]),
        sources=_sorted(counts["sources"]),
        cameras=_sorted(counts["cameras"]),
        statuses=_sorted(counts["statuses"]),
        box_sources=_sorted(counts["box_sources"]),
        boxes=BoxStats(
            source="box" if annotated else ("truth.modal" if areas else "none"),
            with_box=len(areas),
            without_box=without_box,
            area_fraction=Distribution.of(areas, AREA_EDGES),
            width_px=Distribution.of(widths, PIXEL_EDGES),
            height_px=Distribution.of(heights, PIXEL_EDGES),
            aspect=Distribution.of(aspects, ASPECT_EDGES),
        ),
        scores=ScoreStats(missing=missing_score,
                          distribution=Distribution.of(scores, SCORE_EDGES)),
        reasons=_sorted(counts["reasons"]),
        quality_flags=_sorted(counts["quality_flags"]),
        flags=_sorted(counts["flags"]),
        episodes=len(episodes) if robot else None,
        episodes_per_object=_sorted(per_episode) if robot else {},
        box_origins=_sorted(counts["box_origins"]),
        keyframes=keyframes if robot else None,
    )


def _bars(title: str, counts: dict[str, int]):
    return plot.bar_panel(title, list(counts.items()))


def _hist(title: str, dist: Distribution):
    return plot.histogram_panel(title, dist.histogram.counts, dist.histogram.edges)


def stats_plots(stats: ShardSetStats) -> dict[str, np.ndarray]:
    """The plots of ``write_stats`` as BGR images, by file name (``PLOT_FILES``)."""
    what = "steps" if stats.kind == "robot_step" else "rows"
    boxes = stats.boxes
    flagged = {f"reason:{k}": v for k, v in stats.reasons.items()}
    flagged.update({f"quality:{k}": v for k, v in stats.quality_flags.items()})
    flagged.update({f"flag:{k}": v for k, v in stats.flags.items()})
    camera_title = "annotated camera" if stats.kind == "robot_step" else "camera"
    return {
        "counts.png": plot.grid([
            _bars(f"{what} per object", stats.objects),
            _bars(f"{what} per status", stats.statuses),
            _bars(f"{what} per source", stats.sources),
            _bars(f"{what} per {camera_title}", stats.cameras),
        ]),
        "boxes.png": plot.grid([
            _hist(f"box area / image area ({boxes.source})", boxes.area_fraction),
            _hist("box width / height (w/h)", boxes.aspect),
            _hist("box width (px)", boxes.width_px),
            _hist("box height (px)", boxes.height_px),
        ]),
        "scores.png": plot.grid([
            _hist(f"chosen box score ({stats.scores.missing} without a score)",
                  stats.scores.distribution),
            _bars("box provenance", stats.box_sources),
        ]),
        "flags.png": plot.grid([_bars(f"flagged {what} per reason", flagged)], columns=1),
    }


def check_stats_out(directory: str | Path) -> Path:
    """Refuse an output folder that is a file, before any work starts."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ReportError(f"{directory} is a file: --out takes a folder for stats.json and plots")
    return directory


def write_stats(stats: ShardSetStats, directory: str | Path) -> list[Path]:
    """``stats.json`` and the PNG plots (``PLOT_FILES``) in ``directory``; returns the paths."""
    directory = check_stats_out(directory)
    directory.mkdir(parents=True, exist_ok=True)
    json_path = directory / "stats.json"
    write_atomic(json_path, stats.to_json() + "\n")
    return [json_path] + [plot.write_png(directory / name, image)
                          for name, image in stats_plots(stats).items()]

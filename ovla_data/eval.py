"""How good are the boxes? Annotated rows against ground truth: IoU, recall, what review catches.

The truth is the sim rows' exact visible (modal) box, or the final boxes of a reviewed shard set
(matched by ``sample_id``). Recall at IoU 0.5 and 0.75 is reported overall, per object and per
source; "caught by review" is the share of the wrong boxes (IoU < 0.5, or no box) whose rows
went to the review queue, and "false alarms" the share of right boxes sent there anyway. This
is how a user picks a detector and an ``auto_accept`` threshold.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ovla_data.errors import OvlaError
from ovla_data.shards import ShardReader, write_atomic

IOU_BINS = np.linspace(0.0, 1.0, 11)


class EvalError(OvlaError):
    """Nothing to evaluate against (no ground truth), or a bad input."""


@dataclass
class GroupScore:
    rows: int = 0
    recall_50: float = 0.0
    recall_75: float = 0.0
    mean_iou: float = 0.0


@dataclass
class EvalReport:
    shard_set: str
    truth: str
    rows: int
    evaluated: int
    recall_50: float
    recall_75: float
    mean_iou: float
    iou_histogram: list[int]
    per_object: dict[str, GroupScore] = field(default_factory=dict)
    per_source: dict[str, GroupScore] = field(default_factory=dict)
    wrong: int = 0
    caught_by_review: float = 0.0
    false_alarms: float = 0.0
    needs_review: int = 0

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def _iou(a, b) -> float:
    if a is None or b is None:
        return 0.0
    from ovla_data.boxes import box_iou

    return float(box_iou([a["x1"], a["y1"], a["x2"], a["y2"]],
                         [b["x1"], b["y1"], b["x2"], b["y2"]])[0, 0])


def _score(ious: Iterable[float]) -> GroupScore:
    values = np.asarray(list(ious), dtype=np.float64)
    if values.size == 0:
        return GroupScore()
    return GroupScore(int(values.size), float((values >= 0.5).mean()),
                      float((values >= 0.75).mean()), float(values.mean()))


def _truth_boxes(truth: str | Path | None) -> dict[str, dict | None] | None:
    if truth is None:
        return None
    reader = ShardReader(truth)
    boxes = {}
    for row in reader.iter_rows(columns=["sample_id", "box", "status"]):
        if row["status"] in ("accepted", "corrected", "not_visible"):
            boxes[row["sample_id"]] = row["box"]
    if not boxes:
        raise EvalError(f"{truth} has no reviewed rows (accepted, corrected or not_visible)")
    return boxes


def evaluate(annotated: str | Path, *, truth: str | Path | None = None) -> EvalReport:
    """Score an annotated image or robot shard set against sim ground truth (robot steps: the
    annotated camera's truth; the source is the dataset) or a reviewed shard set."""
    reader = ShardReader(annotated)
    if "candidates" not in reader.schema.names:
        raise EvalError(f"{annotated} is not annotated (run ovla-data annotate first)")
    reviewed = _truth_boxes(truth)
    robot = reader.kind == "robot_step"
    columns = ["sample_id", "object", "box", "status", "truth"] + (
        ["dataset", "cameras", "annotated_camera"] if robot else ["source"])
    ious, flagged = [], []
    by_object: dict[str, list[float]] = defaultdict(list)
    by_source: dict[str, list[float]] = defaultdict(list)
    rows = 0
    for row in reader.iter_rows(columns=columns):
        rows += 1
        if robot:
            row["source"] = row["dataset"]
            camera = row["annotated_camera"]
            truths = row["truth"] or []
            row["truth"] = (truths[row["cameras"].index(camera)]
                            if truths and camera in row["cameras"] else None)
        if reviewed is not None:
            if row["sample_id"] not in reviewed:
                continue
            gt = reviewed[row["sample_id"]]
        elif row["truth"] is not None:
            gt = row["truth"]["modal"]
        else:
            continue
        if gt is None:
            iou = 1.0 if row["box"] is None else 0.0
        else:
            iou = _iou(row["box"], gt)
        ious.append(iou)
        flagged.append(row["status"] == "needs_review")
        by_object[row["object"]].append(iou)
        by_source[row["source"]].append(iou)
    if not ious:
        raise EvalError(f"{annotated} has no rows with ground truth: evaluate sim captures, "
                        "or pass --truth REVIEWED")
    values = np.asarray(ious)
    flags = np.asarray(flagged)
    wrong = values < 0.5
    histogram, _ = np.histogram(values, bins=IOU_BINS)
    overall = _score(values)
    return EvalReport(
        shard_set=str(annotated),
        truth=str(truth) if truth else "sim ground truth (modal boxes)",
        rows=rows,
        evaluated=int(values.size),
        recall_50=overall.recall_50,
        recall_75=overall.recall_75,
        mean_iou=overall.mean_iou,
        iou_histogram=[int(v) for v in histogram],
        per_object={k: _score(v) for k, v in sorted(by_object.items())},
        per_source={k: _score(v) for k, v in sorted(by_source.items())},
        wrong=int(wrong.sum()),
        caught_by_review=float(flags[wrong].mean()) if wrong.any() else 1.0,
        false_alarms=float(flags[~wrong].mean()) if (~wrong).any() else 0.0,
        needs_review=int(flags.sum()),
    )


def plot_report(report: EvalReport, path: str | Path) -> Path:
    """A PNG of the IoU histogram and per-object recall@0.5 (``ovla_data.report.plot``)."""
    from ovla_data.report import plot

    panels = [plot.histogram_panel("IoU with ground truth", report.iou_histogram, IOU_BINS),
              plot.bar_panel(f"recall@0.5 per object (all: {report.recall_50:.2f})",
                             [(name, score.recall_50)
                              for name, score in report.per_object.items()], full=1.0)]
    return plot.write_png(path, plot.grid(panels))


def write_report(report: EvalReport, directory: str | Path) -> tuple[Path, Path]:
    """``eval.json`` and ``eval.png`` in ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    json_path = directory / "eval.json"
    write_atomic(json_path, report.to_json() + "\n")
    return json_path, plot_report(report, directory / "eval.png")

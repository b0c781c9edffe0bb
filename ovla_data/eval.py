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
    """A PNG of the IoU histogram and per-object recall@0.5 (drawn with OpenCV)."""
    import cv2

    width, height, pad = 900, 420, 50
    canvas = np.full((height, width, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    half = width // 2
    cv2.putText(canvas, "IoU with ground truth", (pad, 30), font, 0.6, (0, 0, 0), 1)
    counts = np.asarray(report.iou_histogram, dtype=np.float64)
    top = max(counts.max(), 1.0)
    bar_w = (half - 2 * pad) / len(counts)
    base = height - pad
    for i, count in enumerate(counts):
        x0 = int(pad + i * bar_w)
        y0 = int(base - (base - 60) * count / top)
        color = (60, 60, 220) if i < 5 else (60, 170, 60)
        cv2.rectangle(canvas, (x0 + 2, y0), (int(x0 + bar_w) - 2, base), color, -1)
        cv2.putText(canvas, f"{IOU_BINS[i]:.1f}", (x0, base + 18), font, 0.35, (0, 0, 0), 1)
        cv2.putText(canvas, str(int(count)), (x0 + 4, y0 - 4), font, 0.35, (0, 0, 0), 1)
    cv2.putText(canvas, f"recall@0.5 per object (all: {report.recall_50:.2f})",
                (half + pad // 2, 30), font, 0.6, (0, 0, 0), 1)
    objects = list(report.per_object.items())
    row_h = min(40, (height - 80) / max(1, len(objects)))
    for i, (name, score) in enumerate(objects):
        y = int(60 + i * row_h)
        length = int((half - 3 * pad) * score.recall_50)
        cv2.rectangle(canvas, (half + pad + 80, y), (half + pad + 80 + length,
                      int(y + row_h * 0.7)), (200, 140, 40), -1)
        cv2.putText(canvas, name[:14], (half + pad // 2, int(y + row_h * 0.55)), font, 0.4,
                    (0, 0, 0), 1)
        cv2.putText(canvas, f"{score.recall_50:.2f}", (half + pad + 86 + length,
                    int(y + row_h * 0.55)), font, 0.4, (0, 0, 0), 1)
    path = Path(path)
    ok, buf = cv2.imencode(".png", canvas)
    if not ok:
        raise EvalError("the eval plot could not be encoded")
    write_atomic(path, buf.tobytes())
    return path


def write_report(report: EvalReport, directory: str | Path) -> tuple[Path, Path]:
    """``eval.json`` and ``eval.png`` in ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    json_path = directory / "eval.json"
    write_atomic(json_path, report.to_json() + "\n")
    return json_path, plot_report(report, directory / "eval.png")

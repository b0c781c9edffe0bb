"""Rows of the report tests: annotated images of three objects, sim captures and annotated
robot episodes with keyframes (real JPEGs, known boxes and counts)."""

from __future__ import annotations

from pathlib import Path

from ovla_data.records import (
    AnnotatedImage,
    AnnotatedRobotStep,
    Box,
    Candidate,
    CapturedImage,
    Provenance,
)
from ovla_data.shards import ShardWriter

from factories import make_captured, make_robot_step, sim_truth

TOP = Box(x1=16, y1=12, x2=48, y2=36)
"""The top candidate and chosen box on the 64x48 images: a quarter of the image, 32x24 px."""
SECOND = Box(x1=4, y1=4, x2=20, y2=20)
EDIT = Box(x1=0, y1=0, x2=48, y2=40)
"""A box a person drew (no candidate equals it): 0.625 of the image, 48x40 px."""
ROBOT_BOX = Box(x1=4, y1=4, x2=24, y2=18)
"""The target's box on the 32x24 robot frames."""


def image_row(i: int, obj: str, status: str, score: float | None, *, reasons=(),
              box: Box | None = TOP, human: bool = False, flags=()) -> AnnotatedImage:
    base = make_captured(i, obj=obj)
    candidates = [] if score is None else [Candidate(box=TOP, score=score, query=obj),
                                           Candidate(box=SECOND, score=score / 2, query=obj)]
    if human:
        provenance = Provenance(source="human", reviewer="ana", decided_at="2025-01-01T00:00:00",
                                replaced=TOP)
    elif candidates:
        provenance = Provenance(source="model", detector="fixed", score=score)
    else:
        provenance = None
    return AnnotatedImage(
        **base.model_dump(exclude={"quality_flags"}), quality_flags=list(flags),
        candidates=candidates, box=box, provenance=provenance, status=status,
        reasons=list(reasons))


def image_rows() -> list[AnnotatedImage]:
    """Six rows: apple x3 (auto .9; needs_review .4; corrected by hand), pear x2 (needs_review
    .2; auto .8), banana x1 (needs_review, no detection)."""
    return [
        image_row(0, "apple", "auto", 0.9, flags=("blur",)),
        image_row(1, "pear", "needs_review", 0.2, reasons=("low_score", "ambiguous")),
        image_row(2, "apple", "needs_review", 0.4, reasons=("low_score",)),
        image_row(3, "banana", "needs_review", None, reasons=("no_detection",), box=None),
        image_row(4, "apple", "corrected", 0.3, box=EDIT, human=True),
        image_row(5, "pear", "auto", 0.8),
    ]


def robot_rows() -> list[AnnotatedRobotStep]:
    """Episode 0 (apple): 10 steps, keyframes 0, 4 and 9 (detected), the rest propagated, all
    auto. Episode 1 (cup): 6 steps, keyframes 0 and 5; keyframe 5 needs review, step 2 is
    flagged ``frozen``."""
    rows = []
    for episode, steps, keys, obj in ((0, 10, {0, 4, 9}, "apple"), (1, 6, {0, 5}, "cup")):
        for frame in range(steps):
            step = make_robot_step(episode, frame)
            key = frame in keys
            review = episode == 1 and frame == 5
            score = 0.3 if review else 0.9
            rows.append(AnnotatedRobotStep(
                **step.model_dump(exclude={"object", "flags"}), object=obj,
                flags=["frozen"] if (episode, frame) == (1, 2) else [],
                candidates=[Candidate(box=ROBOT_BOX, score=score, query=obj)] if key else [],
                box=ROBOT_BOX,
                provenance=Provenance(source="model", detector="fixed", score=score),
                status="needs_review" if review else "auto",
                reasons=["low_score"] if review else [],
                box_origin="detected" if key else "propagated",
                keyframe=key,
            ))
    return rows


def sim_rows() -> list[CapturedImage]:
    """Four sim captures (mug x2, bowl x2) with their visible boxes as ground truth."""
    rows = []
    for i, obj in enumerate(("mug", "bowl", "mug", "bowl")):
        base = make_captured(10 + i, obj=obj)
        rows.append(base.model_copy(update={"source": "sim", "truth": sim_truth(obj, TOP)}))
    return rows


def write_set(path: Path, rows) -> Path:
    with ShardWriter(path, type(rows[0]), command="test", row_group_rows=4) as writer:
        writer.write_many(rows)
    return path

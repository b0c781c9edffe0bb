"""Tiny annotated rows and shard sets for the review tests (synthetic rows, real JPEGs)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ovla_data.records import (
    AnnotatedImage,
    AnnotatedRobotStep,
    Box,
    Candidate,
    Provenance,
)
from ovla_data.shards import ShardWriter

from factories import make_captured, make_robot_step, sim_truth

TOP = Box(x1=16, y1=12, x2=48, y2=36)
SECOND = Box(x1=4, y1=4, x2=20, y2=20)
TRUTH = Box(x1=17, y1=12, x2=47, y2=37)


def make_row(i: int, *, status: str = "needs_review", score: float | None = 0.4,
             obj: str = "apple", source: str = "phone", reasons: Sequence[str] = ("low_score",),
             candidates: int = 2, truth: Box | None | str = "none") -> AnnotatedImage:
    """An annotated 64x48 image: ``candidates`` boxes (TOP scored ``score``, then SECOND), the
    top one chosen; ``truth`` a modal box, None (not visible) or "none" (no ground truth)."""
    base = make_captured(i, obj=obj)
    cands = [Candidate(box=TOP, score=score or 0.0, query=obj),
             Candidate(box=SECOND, score=(score or 0.0) / 2, query=obj)][:candidates]
    return AnnotatedImage(
        **base.model_dump(exclude={"source"}),
        source=source,
        candidates=cands,
        box=TOP if cands else None,
        provenance=Provenance(source="model", detector="fixed", model_id="fixed-v1",
                              prompt=obj, score=score) if cands else None,
        status=status,
        reasons=list(reasons) if status == "needs_review" else [],
    ).model_copy(update={"truth": None if truth == "none" else sim_truth(obj, truth)})


def make_robot_row(episode: int, frame: int, *, score: float = 0.3) -> AnnotatedRobotStep:
    step = make_robot_step(episode, frame)
    box = Box(x1=4, y1=4, x2=20, y2=16)
    return AnnotatedRobotStep(
        **step.model_dump(),
        candidates=[Candidate(box=box, score=score, query="apple")],
        box=box,
        provenance=Provenance(source="model", detector="fixed", prompt="apple", score=score),
        status="needs_review",
        reasons=["low_score"],
        box_origin="detected",
        keyframe=True,
    )


def write_set(path: Path, rows: Sequence) -> Path:
    with ShardWriter(path, type(rows[0]), command="test", row_group_rows=4) as writer:
        writer.write_many(rows)
    return path


def standard_rows() -> list[AnnotatedImage]:
    """Six rows: four to review (scores .4 .2 .3 and no detection), two auto-accepted."""
    return [
        make_row(0, score=0.4, truth=TRUTH),
        make_row(1, score=0.2, obj="pear", source="sim", reasons=("ambiguous",), truth=None),
        make_row(2, status="auto", score=0.9, truth=TOP),
        make_row(3, score=0.3, truth=SECOND),
        make_row(4, score=None, candidates=0, reasons=("no_detection",), truth=TRUTH),
        make_row(5, status="auto", score=0.8, obj="pear", truth=TOP),
    ]


KEYFRAME_BOXES = {0: (2.0, 2.0, 10.0, 10.0), 5: (20.0, 14.0, 30.0, 22.0),
                  9: (12.0, 6.0, 20.0, 14.0)}
"""The model's keyframe boxes of ``make_episode``: frame 5's is the wrong one."""
KEYFRAME_SCORES = {0: 0.6, 5: 0.2, 9: 0.5}


def make_episode(episode: int = 0, steps: int = 10, *,
                 keyframes: dict[int, tuple[float, float, float, float] | None] | None = None,
                 scores: dict[int, float] | None = None, status: str = "needs_review",
                 ) -> list[AnnotatedRobotStep]:
    """An annotated robot episode as annotate writes it: detected keyframes (default 0, 5, 9
    with ``KEYFRAME_BOXES``), the steps between interpolated by ``propagate``."""
    import numpy as np

    from ovla_data.annotate_robot import propagate

    keyframes = KEYFRAME_BOXES if keyframes is None else keyframes
    scores = KEYFRAME_SCORES if scores is None else scores
    boxes = propagate(steps, {t: None if b is None else np.array(b) for t, b in
                              keyframes.items()})
    rows = []
    for t, (xyxy, origin) in enumerate(boxes):
        step = make_robot_step(episode, t)
        box = Box.from_xyxy(xyxy) if xyxy is not None else None
        score = scores.get(t, 0.3) if t in keyframes else None
        rows.append(AnnotatedRobotStep(
            **step.model_dump(),
            candidates=[Candidate(box=box, score=score, query="apple")]
            if t in keyframes and box is not None else [],
            box=box,
            provenance=Provenance(source="model", detector="fixed", prompt="apple",
                                  score=score) if box is not None else None,
            status=status,
            reasons=["box_jump"] if status == "needs_review" else [],
            box_origin=origin,
            keyframe=t in keyframes,
        ))
    return rows

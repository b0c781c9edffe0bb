"""Annotate robot episodes: the instruction's target boxed in one camera at every step.

The detector runs on keyframes only: the first step, then every K steps (``every:K``) or only
the first (``first``), plus the last; where the chosen box jumps between two keyframes (low IoU
or a large shift), the steps between are bisected and detected too, until neighbours agree or
are adjacent. Between keyframes the box is interpolated (or carried) and marked ``propagated``;
keyframes are ``detected``. A step whose keyframe finds nothing is ``none`` (the target is not
visible: an explicit empty reasoning, never a stale box; the episode goes to review so a person
confirms it is not a miss), and the steps between a visible and an invisible keyframe are all
detected, so the change is found exactly. An episode with a
low-scoring or ambiguous keyframe, or a jump that survives bisection, goes to review as a
whole: the reviewer fixes a keyframe and ``propagate`` redoes the steps around it.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from ovla_data.annotate import (
    AnnotateError,
    DecisionRules,
    DetectionCache,
    DetectorSpec,
    _worker_detector,
    _worker_reader,
    decide,
    decode_rgb,
)
from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError
from ovla_data.records import AnnotatedRobotStep, Box, Candidate, Provenance, RobotStep
from ovla_data.shards import ShardReader


@dataclass(frozen=True)
class KeyframePolicy:
    """Which steps the detector sees: ``every`` K steps (K=None: the first and last only),
    bisecting where consecutive keyframe boxes disagree (IoU below ``jump_iou``)."""

    every: int | None = 10
    jump_iou: float = 0.3

    @classmethod
    def parse(cls, text: str) -> KeyframePolicy:
        """``every:K`` or ``first`` (one-line error otherwise)."""
        if text == "first":
            return cls(every=None)
        match = re.fullmatch(r"every:(\d+)", text.strip())
        if not match or int(match.group(1)) < 1:
            raise AnnotateError(f"--keyframes must be every:K (K >= 1) or first, got {text!r}")
        return cls(every=int(match.group(1)))

    def initial(self, steps: int) -> list[int]:
        picks = {0, steps - 1}
        if self.every is not None:
            picks.update(range(0, steps, self.every))
        return sorted(p for p in picks if 0 <= p < steps)


@dataclass
class KeyframeResult:
    """The detector's answer on one keyframe: sorted candidates, chosen box, status, reasons."""

    candidates: Detections
    box: np.ndarray | None
    status: str
    reasons: list[str]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    from ovla_data.boxes import box_iou

    return float(box_iou(a, b)[0, 0])


def propagate(steps: int, keyframes: dict[int, np.ndarray | None], *,
              interpolate: bool = True) -> list[tuple[np.ndarray | None, str]]:
    """(box or None, origin) for every step from keyframe boxes (pixel xyxy or None).

    Between two visible keyframes boxes are interpolated linearly (or carried from the earlier
    one); a step next to an invisible keyframe, with no visible keyframe on both sides, gets
    None and origin ``none``. Keyframes keep their own box (origin ``detected``, or ``none``).
    """
    if not keyframes:
        return [(None, "none")] * steps
    frames = sorted(keyframes)
    out: list[tuple[np.ndarray | None, str]] = []
    for t in range(steps):
        if t in keyframes:
            box = keyframes[t]
            out.append((box, "detected" if box is not None else "none"))
            continue
        before = [f for f in frames if f < t]
        after = [f for f in frames if f > t]
        a = keyframes[before[-1]] if before else None
        b = keyframes[after[0]] if after else None
        if a is not None and b is not None:
            if interpolate:
                w = (t - before[-1]) / (after[0] - before[-1])
                out.append(((1 - w) * a + w * b, "propagated"))
            else:
                out.append((a.copy(), "propagated"))
        elif a is not None and not after:
            out.append((a.copy(), "propagated"))
        elif b is not None and not before:
            out.append((b.copy(), "propagated"))
        else:
            out.append((None, "none"))
    return out


def _confident(result: KeyframeResult) -> np.ndarray | None:
    """The keyframe's box unless it is missing or scored low."""
    return result.box if result.box is not None and "low_score" not in result.reasons else None


def _may_see(box: np.ndarray, calib_from, calib_to, width: int, height: int) -> bool:
    """Whether the other camera could see what ``box`` holds (always, without calibration)."""
    from ovla_data.cross_view import ray_enters

    if calib_from is None or calib_to is None:
        return True
    return ray_enters(box, calib_from, calib_to, width, height)


def _calibration(step: RobotStep, camera: str):
    """The camera's calibration at this step, from sim rows' truth; None for real data."""
    from ovla_data.cross_view import Calibration

    truth = step.truth[step.cameras.index(camera)] if step.truth else None
    return Calibration.from_lists(truth.intrinsics, truth.world_from_camera) if truth else None


@dataclass(frozen=True)
class EpisodeTask:
    """One episode: its id and the global row indices of its steps, in frame order."""

    episode_id: str
    rows: tuple[int, ...]


def episode_tasks(reader: ShardReader) -> list[EpisodeTask]:
    """One task per episode, episodes in the order they first appear."""
    order: dict[str, list[tuple[int, int]]] = {}
    index = 0
    for batch in reader.iter_batches(columns=["episode_id", "frame_index"]):
        for episode, frame in zip(batch.column(0).to_pylist(), batch.column(1).to_pylist(),
                                  strict=True):
            order.setdefault(episode, []).append((frame, index))
            index += 1
    return [EpisodeTask(ep, tuple(i for _, i in sorted(rows))) for ep, rows in order.items()]


@dataclass(frozen=True)
class RobotAnnotateStage:
    """The per-episode function of robot annotation (picklable; one detector per worker)."""

    input_dir: str
    detector: DetectorSpec
    camera: str | None = None
    keyframes: KeyframePolicy = field(default_factory=KeyframePolicy)
    rules: DecisionRules = field(default_factory=DecisionRules)
    top_k: int = 5
    threshold: float = 0.1
    interpolate: bool = True
    cache_dir: str | None = None
    check_camera: str | None = None

    def __call__(self, task: EpisodeTask) -> Iterator[AnnotatedRobotStep]:
        reader = _worker_reader(self.input_dir)
        steps = [RobotStep.model_validate(
            {k: v for k, v in reader.row(i).items() if k in RobotStep.model_fields})
            for i in task.rows]
        detector = _worker_detector(self.detector)
        cache = DetectionCache(self.cache_dir, detector) if self.cache_dir else None
        camera = self.camera or steps[0].annotated_camera
        if camera is None or camera not in steps[0].cameras:
            raise AnnotateError(f"episode {task.episode_id}: camera {camera!r} is not one of "
                                f"{steps[0].cameras}; pass --camera")
        target = steps[0].object
        if target is None:
            for step in steps:
                yield self._unannotated(step, camera, ["unparsed_instruction"])
            return
        results = self._keyframes(steps, camera, target, detector, cache)
        if self.check_camera is not None:
            self._cross_check(steps, camera, target, results, detector, cache)
        boxes = propagate(len(steps), {t: r.box for t, r in results.items()},
                          interpolate=self.interpolate)
        reasons = sorted({reason for r in results.values() for reason in r.reasons
                          if r.status == "needs_review"} | self._jumps(results))
        status = "needs_review" if reasons else "auto"
        for t, step in enumerate(steps):
            box, origin = boxes[t]
            result = results.get(t)
            yield self._row(step, camera, box, origin, result, status, reasons, detector)

    def _detect(self, step: RobotStep, camera: str, target: str, detector: Detector,
                cache: DetectionCache | None) -> Detections:
        index = step.cameras.index(camera)
        image = step.images[index].bytes
        key = cache.key(image, (target,)) if cache else ""
        if cache and (hit := cache.get(key)) is not None:
            return hit
        truth = step.truth[index] if step.truth else None
        request = DetectionRequest(decode_rgb(image), (target,),
                                   {"sample_id": step.sample_id, "truth": truth,
                                    "camera": camera})
        (found,) = detector.detect([request]) or [None]
        if found is None:
            raise DetectorError(f"{detector.name} returned no answer for {step.sample_id}")
        if cache:
            cache.put(key, found)
        return found

    def _decide(self, step: RobotStep, camera: str, found: Detections) -> KeyframeResult:
        index = step.cameras.index(camera)
        candidates = found.for_query(0).sorted()
        keep = candidates.scores >= self.threshold
        candidates = Detections(candidates.xyxy[keep][: self.top_k],
                                candidates.scores[keep][: self.top_k],
                                candidates.query_ids[keep][: self.top_k], found.extra)
        box, status, reasons = decide(candidates, step.widths[index], step.heights[index],
                                      self.rules, found.extra.get("flags", ()))
        return KeyframeResult(candidates, box, status, reasons)

    def _keyframes(self, steps: Sequence[RobotStep], camera: str, target: str,
                   detector: Detector, cache: DetectionCache | None) -> dict[int, KeyframeResult]:
        results: dict[int, KeyframeResult] = {}

        def run(t: int) -> KeyframeResult:
            if t not in results:
                results[t] = self._decide(steps[t], camera,
                                          self._detect(steps[t], camera, target, detector,
                                                       cache))
            return results[t]

        todo = self.keyframes.initial(len(steps))
        for t in todo:
            run(t)
        changed = True
        while changed:
            changed = False
            frames = sorted(results)
            for a, b in zip(frames, frames[1:], strict=False):
                if b - a < 2:
                    continue
                box_a, box_b = results[a].box, results[b].box
                visible_change = (box_a is None) != (box_b is None)
                jump = (box_a is not None and box_b is not None
                        and _iou(box_a, box_b) < self.keyframes.jump_iou)
                if visible_change:
                    for t in range(a + 1, b):
                        run(t)
                    changed = True
                elif jump:
                    run((a + b) // 2)
                    changed = True
        return results

    def _cross_check(self, steps: Sequence[RobotStep], camera: str, target: str,
                     results: dict[int, KeyframeResult], detector: Detector,
                     cache: DetectionCache | None) -> None:
        """Flag keyframes whose box disagrees with the check camera's view of the same step."""
        from ovla_data.cross_view import views_disagree

        other = self.check_camera
        if other not in steps[0].cameras or other == camera:
            raise AnnotateError(f"--check-camera {other!r} must be another of this episode's "
                                f"cameras {steps[0].cameras} (annotated: {camera!r})")
        for t, result in results.items():
            step = steps[t]
            check = self._decide(step, other, self._detect(step, other, target, detector, cache))
            mine, theirs = _confident(result), _confident(check)
            calib_a, calib_b = _calibration(step, camera), _calibration(step, other)
            i, j = step.cameras.index(camera), step.cameras.index(other)
            presence = (
                (mine is not None and check.box is None and _may_see(
                    mine, calib_a, calib_b, step.widths[j], step.heights[j]))
                or (theirs is not None and result.box is None and _may_see(
                    theirs, calib_b, calib_a, step.widths[i], step.heights[i])))
            geometry = mine is not None and theirs is not None and views_disagree(
                mine, theirs, calib_a, calib_b)
            if presence or geometry:
                result.reasons = sorted({*result.reasons, "camera_disagreement"})
                result.status = "needs_review"

    def _jumps(self, results: dict[int, KeyframeResult]) -> set[str]:
        frames = sorted(results)
        for a, b in zip(frames, frames[1:], strict=False):
            box_a, box_b = results[a].box, results[b].box
            if box_a is not None and box_b is not None and \
                    _iou(box_a, box_b) < self.keyframes.jump_iou:
                return {"box_jump"}
        return set()

    def _row(self, step: RobotStep, camera: str, box, origin: str,
             result: KeyframeResult | None, status: str, reasons: list[str],
             detector: Detector) -> AnnotatedRobotStep:
        candidates = []
        provenance = None
        if result is not None:
            candidates = [Candidate(box=Box.from_xyxy(b), score=float(s), query=step.object)
                          for b, s in zip(result.candidates.xyxy, result.candidates.scores,
                                          strict=True)]
        if box is not None:
            score = float(result.candidates.scores[0]) if result is not None and len(
                result.candidates) else None
            provenance = Provenance(
                source="model", detector=detector.name, model_id=detector.model_id,
                revision=detector.revision, prompt=step.object, score=score,
                threshold=self.threshold, auto_accept=self.rules.auto_accept)
        return AnnotatedRobotStep(
            **step.model_dump(exclude={"annotated_camera"}),
            annotated_camera=camera,
            candidates=candidates,
            box=Box.from_xyxy(box) if box is not None else None,
            provenance=provenance,
            status=status,
            reasons=reasons,
            box_origin=origin,
            keyframe=result is not None,
        )

    def _unannotated(self, step: RobotStep, camera: str, reasons: list[str]
                     ) -> AnnotatedRobotStep:
        return AnnotatedRobotStep(**step.model_dump(exclude={"annotated_camera"}),
                                  annotated_camera=camera, status="needs_review",
                                  reasons=reasons, box_origin="none")

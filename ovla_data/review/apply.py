"""Apply the corrections log onto an annotated set: the REVIEWED shard set.

Every row of the annotated set is written once, in order. A row with a final decision in the
log gets the decided box with ``human`` provenance (the reviewer, the time, the model box it
replaced, and the detector and prompt that proposed it) and a status: ``accepted`` when the
decided box is the model's, ``corrected`` when it moved, ``not_visible`` (no box), or
``rejected`` (left out, or kept with that status when ``keep_rejected``). Rows nobody decided
keep their annotate status and model provenance. The log is matched by ``sample_id``, so it
applies onto a re-annotated set just the same: re-annotating never overwrites a decision.

Robot episodes are re-propagated from the reviewed keyframes (``repropagate``): in an episode
with a decision, every step with a decision (but a reject) is a fixed keyframe with the decided
box (None for "not visible"), and so is every undecided detector keyframe, with the model's
box. The steps in between are redone with ``annotate_robot.propagate`` (interpolated, or
carried when annotate carried: the manifest's ``propagation``) where a person decided one of
the two fixed keyframes beside them; steps between two model keyframes are left as annotate
wrote them. A redone step keeps ``box_origin`` ``propagated`` (``none`` without a box), gets
``propagation`` provenance (a ``model`` source naming the latest decision beside it;
``replaced``: its old box) and a reason ``propagated from reviewed keyframes A, B`` (frame
indices). No person looked at it, so its status is ``auto`` (never ``accepted``, which eval
takes for a person's truth); ``needs_review`` while a keyframe beside it is undecided, or when
one side is visible and the other not (where the object appears is not known; the box is then
None, reason ``visibility_change``, and review shows that step).

REVIEWED is written under a temporary name beside it and swapped in by rename, so it is always
either the previous complete set or the new one, never half written. A set that an earlier
apply wrote is replaced without ``overwrite``; anything else needs it.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ovla_data.records import AnnotatedRobotStep, Box, Provenance, ReviewDecision
from ovla_data.review.errors import ReviewError
from ovla_data.review.log import read_decisions, resolve, same_box, summarize
from ovla_data.review.queue import check_reviewable
from ovla_data.shards import (
    MANIFEST_NAME,
    ShardReader,
    ShardWriter,
    check_output,
    fsync_dir,
    read_manifest,
    sha256_file,
)

REVIEW_INFO_KEY = "review"
"""The key of a REVIEWED set's manifest ``info`` that says review wrote it."""


@dataclass
class ApplySummary:
    """What apply wrote: rows in and out, final statuses of the decided rows, how many rejected
    rows were left out, log decisions whose sample is not in the set, rows still to review,
    and the statuses of robot steps re-propagated from reviewed keyframes."""

    out: Path
    rows_in: int = 0
    rows_out: int = 0
    decided: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    excluded: int = 0
    unmatched: int = 0
    needs_review: int = 0
    propagated: dict[str, int] = field(default_factory=dict)


def human_provenance(record, decision: ReviewDecision) -> Provenance:
    """``human`` provenance for a decision on ``record``, keeping who proposed the box."""
    model = record.provenance if record.provenance and record.provenance.source == "model" \
        else None
    score = None
    if decision.box is not None:
        score = next((c.score for c in record.candidates if same_box(c.box, decision.box)), None)
    return Provenance(
        source="human",
        detector=model.detector if model else None,
        model_id=model.model_id if model else None,
        revision=model.revision if model else None,
        prompt=(model.prompt if model else None) or record.object,
        score=score,
        threshold=model.threshold if model else None,
        auto_accept=model.auto_accept if model else None,
        reviewer=decision.reviewer,
        decided_at=decision.decided_at,
        replaced=decision.replaced if decision.replaced is not None else record.box,
    )


def decided_row(record, decision: ReviewDecision):
    """``record`` with ``decision`` applied (status, box, provenance)."""
    update: dict = {"provenance": human_provenance(record, decision)}
    if decision.action in ("accept", "choose", "edit"):
        if decision.box is None:
            raise ReviewError(f"the {decision.action} decision on {decision.sample_id} has no "
                              "box: fix that log line")
        update["box"] = decision.box
        update["status"] = "accepted" if same_box(decision.box, record.box) else "corrected"
        if isinstance(record, AnnotatedRobotStep) and record.box_origin == "none":
            update["box_origin"] = "detected"  # a person boxed it: no longer "not visible"
    elif decision.action == "not_visible":
        update["box"] = None
        update["status"] = "not_visible"
        if isinstance(record, AnnotatedRobotStep):
            update["box_origin"] = "none"
    elif decision.action == "reject":
        update["box"] = None
        update["status"] = "rejected"
        if decision.reason:
            update["reasons"] = [*record.reasons, f"rejected: {decision.reason}"]
    else:
        raise ReviewError(f"cannot apply a {decision.action} decision")
    return record.model_copy(update=update)


@dataclass(frozen=True)
class Redone:
    """A robot step re-propagated from reviewed keyframes: its new box, origin, status, the
    decision its provenance names and the fixed frames it lies between."""

    box: Box | None
    origin: str
    status: str
    decision: ReviewDecision
    frames: tuple[int, ...]
    reason: str | None = None


def _fixed_box(decision: ReviewDecision) -> Box | None:
    return decision.box if decision.action in ("accept", "choose", "edit") else None


def repropagate(steps: list[dict], final: Mapping[str, ReviewDecision], *,
                interpolate: bool = True) -> dict[str, Redone]:
    """The steps of one episode to redo from its reviewed keyframes, by ``sample_id``.

    ``steps`` are the episode's rows (``sample_id``, ``frame_index``, ``keyframe``, ``box``
    as a dict or None, ``status``) in any order; the rule is the module's.
    """
    from ovla_data.annotate_robot import propagate

    steps = sorted(steps, key=lambda r: r["frame_index"])
    if not any(r["sample_id"] in final for r in steps):
        return {}
    fixed: dict[int, np.ndarray | None] = {}
    human: dict[int, ReviewDecision] = {}
    settled: dict[int, bool] = {}
    for t, row in enumerate(steps):
        decision = final.get(row["sample_id"])
        if decision is not None and decision.action == "reject":
            continue
        if decision is not None:
            box = _fixed_box(decision)
            human[t] = decision
            settled[t] = True
        elif row["keyframe"]:
            box = Box.model_validate(row["box"]) if row["box"] is not None else None
            settled[t] = row["status"] != "needs_review"
        else:
            continue
        fixed[t] = np.asarray(box.xyxy(), dtype=np.float64) if box is not None else None
    if not human:
        return {}
    boxes = propagate(len(steps), fixed, interpolate=interpolate)
    frames = sorted(fixed)
    out: dict[str, Redone] = {}
    for t, row in enumerate(steps):
        if t in fixed or row["sample_id"] in final:
            continue
        before = [f for f in frames if f < t][-1:]
        after = [f for f in frames if f > t][:1]
        beside = before + after
        decided = [human[f] for f in beside if f in human]
        if not decided:
            continue
        xyxy, origin = boxes[t]
        box = Box.from_xyxy(xyxy) if xyxy is not None else None
        change = len({fixed[f] is not None for f in beside}) > 1
        reason = "visibility_change" if change else None
        if change:
            box, origin = None, "none"
        status = "needs_review" if change or not all(settled[f] for f in beside) else "auto"
        latest = max(decided, key=lambda d: d.decided_at)
        out[row["sample_id"]] = Redone(box, origin, status, latest, tuple(
            steps[f]["frame_index"] for f in beside), reason)
    return out


def redone_row(record: AnnotatedRobotStep, redone: Redone) -> AnnotatedRobotStep:
    """``record`` re-propagated: the new box, origin and status, and a reason naming the
    keyframes. No person looked at the step, so its status is ``auto`` (or ``needs_review``)
    and its provenance is ``propagation`` (a ``model`` source) from the reviewed keyframes,
    naming the latest decision beside it and the box it replaces; eval never takes it for a
    person's truth."""
    decision = redone.decision
    provenance = Provenance(source="model", detector="propagation",
                            model_id="reviewed keyframes", prompt=record.object,
                            reviewer=decision.reviewer, decided_at=decision.decided_at,
                            replaced=record.box)
    reasons = [r for r in record.reasons if not r.startswith("propagated from reviewed")]
    reasons.append("propagated from reviewed keyframes "
                   + ", ".join(str(f) for f in redone.frames))
    if redone.reason and redone.reason not in reasons:
        reasons.append(redone.reason)
    return record.model_copy(update={"box": redone.box, "box_origin": redone.origin,
                                     "status": redone.status, "provenance": provenance,
                                     "reasons": reasons})


def _redone(reader: ShardReader, final: Mapping[str, ReviewDecision]) -> dict[str, Redone]:
    """Every robot step of ``reader`` to re-propagate (read from a column projection)."""
    if reader.model is not AnnotatedRobotStep or not final:
        return {}
    episodes: dict[str, list[dict]] = {}
    columns = ["sample_id", "episode_id", "frame_index", "keyframe", "box", "status"]
    for row in reader.iter_rows(columns=columns):
        episodes.setdefault(row["episode_id"], []).append(row)
    interpolate = reader.manifest.info.get("propagation", "interpolate") != "carry"
    out: dict[str, Redone] = {}
    for steps in episodes.values():
        out.update(repropagate(steps, final, interpolate=interpolate))
    return out


def _is_review_output(out: Path) -> bool:
    try:
        manifest = read_manifest(out)
    except Exception:
        return False
    return REVIEW_INFO_KEY in manifest.info


def check_reviewed_output(annotated: str | Path, out: str | Path, *,
                          overwrite: bool = False) -> None:
    """Refuse an ``out`` that would clobber the input or a set review did not write."""
    out, annotated = Path(out), Path(annotated)
    if out.resolve() == annotated.resolve():
        raise ReviewError(f"--out {out} is the annotated set itself: REVIEWED is a new set")
    if out.is_dir() and (out / MANIFEST_NAME).is_file() and _is_review_output(out):
        return
    check_output(out, overwrite=overwrite)


def apply_decisions(annotated: str | Path, log: str | Path | Mapping[str, ReviewDecision],
                    out: str | Path, *, keep_rejected: bool = False, overwrite: bool = False,
                    command: str | None = None) -> ApplySummary:
    """Write REVIEWED at ``out``: ``annotated`` with the final decisions of ``log`` (a log
    path, or final decisions by ``sample_id``)."""
    out = Path(out)
    check_reviewed_output(annotated, out, overwrite=overwrite)
    reader = ShardReader(annotated)
    check_reviewable(reader)
    info: dict = {"keep_rejected": keep_rejected}
    if isinstance(log, Mapping):
        final = dict(log)
        info.update(summarize(final.values()))
    else:
        decisions = read_decisions(log)
        final = resolve(decisions).final
        info.update(summarize(decisions), log=str(Path(log).resolve()))
        if Path(log).is_file():
            info["log_sha256"] = sha256_file(Path(log))
    summary = ApplySummary(out=out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.review-tmp")
    old = out.with_name(f".{out.name}.review-old")
    for leftover in (tmp, old):
        if leftover.exists():
            shutil.rmtree(leftover)
    seen: set[str] = set()
    redo = _redone(reader, final)
    with ShardWriter(tmp, reader.model, parents=[reader.as_parent()], command=command,
                     info={}) as writer:
        for record in reader.iter_records():
            summary.rows_in += 1
            decision = final.get(record.sample_id)
            redone = redo.get(record.sample_id)
            if redone is not None:
                record = redone_row(record, redone)
                summary.propagated[record.status] = summary.propagated.get(record.status,
                                                                           0) + 1
            if decision is not None:
                seen.add(record.sample_id)
                record = decided_row(record, decision)
                summary.decided += 1
                summary.statuses[record.status] = summary.statuses.get(record.status, 0) + 1
                if record.status == "rejected" and not keep_rejected:
                    summary.excluded += 1
                    continue
            elif record.status == "needs_review":
                summary.needs_review += 1
            writer.write(record)
            summary.rows_out += 1
        summary.unmatched = len(set(final) - seen)
        info.update(statuses=dict(sorted(summary.statuses.items())),
                    excluded=summary.excluded, unmatched=summary.unmatched,
                    needs_review=summary.needs_review)
        if summary.propagated:
            info["propagated"] = dict(sorted(summary.propagated.items()))
        writer.info = {REVIEW_INFO_KEY: info}
    if out.exists():
        out.rename(old)
    tmp.rename(out)
    fsync_dir(out.parent)
    if old.exists():
        shutil.rmtree(old)
    return summary

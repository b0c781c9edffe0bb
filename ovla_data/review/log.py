"""The corrections log: every human decision, one JSON line each, appended and fsynced.

A line is a ``ReviewDecision`` keyed by ``sample_id`` with the reviewer, the time and the model
box it replaces. The log is the only state of a review: the final decision of a sample is its
latest decision that no ``undo`` line took back, so a crash loses nothing (each line is flushed
and fsynced before the next sample is shown), rerunning resumes from the log, and re-annotating
cannot overwrite a person's work (the log is applied by ``sample_id`` onto whatever annotated
set is given). ``candidate`` is the 0-based index into the row's ``candidates`` (the terminal
and the viewer number them from 1).

A line torn by a kill mid-write is the last line and has no newline: it is dropped (and cut off
before the next append). Any other unreadable line is an error naming the line.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from ovla_data.records import Box, ReviewDecision
from ovla_data.review.errors import CorrectionsLogError
from ovla_data.shards import fsync_dir, utc_now

LOG_SUFFIX = ".corrections.jsonl"


def default_log_path(reviewed: str | Path) -> Path:
    """The log of a review that writes ``reviewed``: ``<reviewed>.corrections.jsonl`` beside it
    (a shard-set directory holds only shard files, so the log lives next to it)."""
    reviewed = Path(reviewed)
    return reviewed.with_name(reviewed.name + LOG_SUFFIX)


def _parse(lines: Sequence[bytes], path: Path) -> list[ReviewDecision]:
    decisions = []
    for number, raw in enumerate(lines, start=1):
        text = raw.strip()
        if not text:
            continue
        try:
            decisions.append(ReviewDecision.model_validate_json(text))
        except (ValidationError, ValueError) as err:
            first = err.errors()[0]["msg"] if isinstance(err, ValidationError) else str(err)
            raise CorrectionsLogError(
                f"{path}:{number} is not a review decision ({first}); fix or remove that line"
            ) from None
    return decisions


def _split(data: bytes) -> tuple[list[bytes], int]:
    """Complete lines and the byte length they cover (a torn last line is left out)."""
    end = data.rfind(b"\n") + 1
    return data[:end].splitlines(), end


def read_decisions(path: str | Path) -> list[ReviewDecision]:
    """Every decision in a log, in order (a missing log is empty; a torn last line dropped)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    lines, _ = _split(data)
    return _parse(lines, path)


@dataclass
class Resolved:
    """The state a log describes: each sample's final decision, and the decisions in force in
    the order they were made (undo takes back the last of these)."""

    final: dict[str, ReviewDecision]
    in_force: list[ReviewDecision]

    def add(self, decision: ReviewDecision) -> None:
        """Replay one more line: a decision stacks on its sample, ``undo`` pops its latest."""
        sample = decision.sample_id
        if decision.action != "undo":
            self.in_force.append(decision)
            self.final[sample] = decision
            return
        for k in range(len(self.in_force) - 1, -1, -1):
            if self.in_force[k].sample_id == sample:
                del self.in_force[k]
                break
        else:
            return
        previous = next((d for d in reversed(self.in_force) if d.sample_id == sample), None)
        if previous is None:
            self.final.pop(sample, None)
        else:
            self.final[sample] = previous


def resolve(decisions: Iterable[ReviewDecision]) -> Resolved:
    """Replay a log: a decision stacks on its sample, ``undo`` pops the sample's latest one."""
    state = Resolved({}, [])
    for decision in decisions:
        state.add(decision)
    return state


def final_decisions(path: str | Path) -> dict[str, ReviewDecision]:
    """Each sample's final decision in the log at ``path``, by ``sample_id``."""
    return resolve(read_decisions(path)).final


class CorrectionsLog:
    """An open corrections log: replays what is there, then appends one fsynced line a decision.

    One writer at a time: the file is locked while open (POSIX), so two reviews of one log
    refuse to run together rather than interleave.

    Examples:
        >>> with CorrectionsLog("data/reviewed.corrections.jsonl", reviewer="ana") as log:
        ...     log.record("4cea24ddba38e8734cf5", "accept", box=box, replaced=box)
    """

    def __init__(self, path: str | Path, *, reviewer: str) -> None:
        if not reviewer or not reviewer.strip():
            raise CorrectionsLogError("the reviewer's name must not be empty (--reviewer NAME)")
        self.path = Path(path)
        self.reviewer = reviewer
        if self.path.is_dir():
            raise CorrectionsLogError(f"{self.path} is a directory, not a corrections log")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        created = not self.path.exists()
        self._file = open(self.path, "a+b")  # kept open for the session
        try:
            self._lock()
            self._file.seek(0)
            data = self._file.read()
            lines, end = _split(data)
            self.decisions = _parse(lines, self.path)
            if end != len(data):  # a torn line from a killed run
                self._file.truncate(end)
                os.fsync(self._file.fileno())
        except BaseException:
            self._file.close()
            raise
        if created:
            fsync_dir(self.path.parent)
        self._state = resolve(self.decisions)

    def _lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # Windows: no advisory lock
            return
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise CorrectionsLogError(
                f"{self.path} is in use by another review: finish or stop that one first"
            ) from None

    def __enter__(self) -> CorrectionsLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    @property
    def final(self) -> dict[str, ReviewDecision]:
        """Each sample's final decision, by ``sample_id``."""
        return self._state.final

    @property
    def in_force(self) -> list[ReviewDecision]:
        return self._state.in_force

    def append(self, decision: ReviewDecision) -> ReviewDecision:
        """Write one decision line, flush and fsync it, then update the replayed state."""
        line = decision.model_dump_json(exclude_none=True) + "\n"
        self._file.write(line.encode("utf-8"))
        self._file.flush()
        os.fsync(self._file.fileno())
        self.decisions.append(decision)
        self._state.add(decision)
        return decision

    def record(self, sample_id: str, action: str, *, box: Box | None = None,
               candidate: int | None = None, replaced: Box | None = None,
               reason: str | None = None) -> ReviewDecision:
        """Append a decision by this log's reviewer, timed now."""
        decision = ReviewDecision(sample_id=sample_id, action=action, box=box,
                                  candidate=candidate, replaced=replaced, reason=reason,
                                  reviewer=self.reviewer, decided_at=utc_now())
        return self.append(decision)

    def undo_last(self) -> ReviewDecision | None:
        """Take back the latest decision still in force; returns it (None if there is none)."""
        if not self.in_force:
            return None
        last = self.in_force[-1]
        self.record(last.sample_id, "undo")
        return last


def same_box(a: Box | None, b: Box | None, tol: float = 1e-6) -> bool:
    """Whether two boxes are the same to ``tol`` pixels (two missing boxes are the same)."""
    if a is None or b is None:
        return a is None and b is None
    return all(abs(p - q) <= tol for p, q in zip(a.xyxy(), b.xyxy(), strict=True))


def changed_by(decision: ReviewDecision, model_box: Box | None) -> bool:
    """Whether a decision differs from what the model proposed (a reject or "not visible"
    always does; accept, choose and edit when the box moved)."""
    if decision.action in ("reject", "not_visible"):
        return True
    return not same_box(decision.box, model_box)


def summarize(decisions: Iterable[ReviewDecision]) -> dict[str, object]:
    """Counts of final actions and the reviewers, for a manifest's ``info``."""
    state = resolve(decisions)
    actions: dict[str, int] = {}
    for decision in state.final.values():
        actions[decision.action] = actions.get(decision.action, 0) + 1
    reviewers = sorted({d.reviewer for d in state.final.values()})
    return {"decided": len(state.final), "actions": dict(sorted(actions.items())),
            "reviewers": reviewers}

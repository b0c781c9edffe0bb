"""The review loop: the terminal takes the decisions, the log keeps them, Rerun shows them.

Decisions come from a ``Decider``: single keys on a terminal (``KeyDecider``), lines from stdin
or a file (``LineDecider``, for tests and automation) or the sim's ground truth
(``TruthDecider``: accept when the model box overlaps the exact box by IoU >= 0.5, else edit to
it, "not visible" when the object is not in view). Every decision is fsynced to the corrections
log before the next sample is shown, so killing the process loses nothing, and running the
same command again starts after the last decision in force (skipped samples come round again
at the end of that pass). A robot step propagated between keyframes is passed over once the
keyframes beside it are decided (``queue.covered``: apply redoes it from them) and counts as
decided; the terminal lists the episode's keyframes with each robot step.

The commands (one key on a terminal; a word or its first letter in a script)::

    a, accept            accept the box in force (the model's, or a draft made by nudges)
    r, reject [REASON]   not this object / unusable: the row is left out of REVIEWED
    1-9, choose K        take candidate K (numbered as the viewer and the terminal show them)
    e, edit X1 Y1 X2 Y2  type the box in pixels of the image
    x1-4 y2+3, nudge x1 -4   move edges by pixels: a draft that a saves (e opens the prompt)
    n, not-visible       the object is not in the image
    u, undo              take back the last decision (it shows that sample again)
    b, back              show the previous sample (decide again to change it)
    s, skip              leave it undecided for now
    q, quit              stop here (REVIEWED is written from the log)

Nothing here imports typer: the CLI wraps ``review`` in ``cli/review_cmd.py``.
"""

from __future__ import annotations

import os
import re
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from ovla_data.errors import BoxError
from ovla_data.records import Box, ReviewDecision
from ovla_data.review.errors import CommandError, ReviewError
from ovla_data.review.log import CorrectionsLog, changed_by, same_box
from ovla_data.review.queue import (
    FixedFrames,
    Prefetcher,
    QueueItem,
    QueueSpec,
    ReviewSample,
    SampleLoader,
    covered,
    fixed_frames,
)
from ovla_data.review.viewer import KEYS_HELP, ReviewViewer, describe

if TYPE_CHECKING:
    from ovla_data.review.apply import ApplySummary

ACTIONS = ("accept", "reject", "choose", "edit", "nudge", "not_visible", "undo", "back", "skip",
           "quit", "help")
ALIASES = {
    "a": "accept", "accept": "accept", "ok": "accept",
    "r": "reject", "reject": "reject",
    "c": "choose", "choose": "choose",
    "e": "edit", "edit": "edit",
    "nudge": "nudge",
    "n": "not_visible", "nv": "not_visible", "not-visible": "not_visible",
    "not_visible": "not_visible", "notvisible": "not_visible",
    "u": "undo", "undo": "undo",
    "b": "back", "back": "back", "prev": "back",
    "s": "skip", "skip": "skip", "next": "skip",
    "q": "quit", "quit": "quit", "exit": "quit",
    "h": "help", "help": "help", "?": "help",
}
EDGES = {"x1": 0, "left": 0, "y1": 1, "top": 1, "x2": 2, "right": 2, "y2": 3, "bottom": 3}
_NUDGE = re.compile(r"^(x1|y1|x2|y2|left|top|right|bottom)([+-]\d+(?:\.\d+)?)$")
HELP = __doc__.split("::", 1)[1].split("\n\n")[1]


@dataclass(frozen=True)
class Command:
    """One parsed command: ``candidate`` as typed (from 1), ``box`` pixel xyxy, ``nudges``
    (edge index, pixels) pairs."""

    action: str
    box: tuple[float, float, float, float] | None = None
    candidate: int | None = None
    nudges: tuple[tuple[int, float], ...] = ()
    reason: str | None = None
    text: str = ""


def _nudges(words: Sequence[str]) -> tuple[tuple[int, float], ...] | None:
    out = []
    for word in words:
        match = _NUDGE.match(word.lower())
        if not match:
            return None
        out.append((EDGES[match.group(1)], float(match.group(2))))
    return tuple(out)


def _numbers(words: Sequence[str]) -> list[float] | None:
    try:
        return [float(w) for w in " ".join(words).replace(",", " ").split()]
    except ValueError:
        return None


def parse_command(line: str) -> Command | None:
    """A command from one line (None for a blank line or a ``#`` comment).

    Examples:
        >>> parse_command("edit 10 20 30 40").box
        (10.0, 20.0, 30.0, 40.0)
        >>> parse_command("x1-4 y2+3").nudges
        ((0, -4.0), (3, 3.0))
    """
    text = line.strip()
    if not text or text.startswith("#"):
        return None
    words = text.split()
    head = words[0].lower()
    if head.isdigit():
        words, head = ["choose", *words], "choose"
    nudges = _nudges(words)
    if nudges is not None:
        return Command("nudge", nudges=nudges, text=text)
    action = ALIASES.get(head)
    if action is None:
        raise CommandError(f"unknown command {text!r} (type help for the list)")
    args = words[1:]
    if action == "choose":
        if len(args) != 1 or not args[0].isdigit() or int(args[0]) < 1:
            raise CommandError(f"{text!r}: choose takes one candidate number from 1")
        return Command("choose", candidate=int(args[0]), text=text)
    if action in ("edit", "nudge"):
        nudges = _nudges(args) if args else None
        if action == "nudge" and len(args) == 2 and args[0].lower() in EDGES:
            delta = _numbers(args[1:])
            if delta:
                nudges = ((EDGES[args[0].lower()], delta[0]),)
        if nudges:
            return Command("nudge", nudges=nudges, text=text)
        values = _numbers(args)
        if action == "edit" and values is not None and len(values) == 4:
            x1, y1, x2, y2 = values
            return Command("edit", box=(x1, y1, x2, y2), text=text)
        raise CommandError(f"{text!r}: edit takes x1 y1 x2 y2 in pixels, or nudges like "
                           "x1-4 y2+3")
    if action == "reject":
        return Command("reject", reason=" ".join(args) or None, text=text)
    if args:
        raise CommandError(f"{text!r}: {action.replace('_', ' ')} takes no arguments")
    return Command(action, text=text)


class Decider(ABC):
    """Where decisions come from. ``next_command`` returns None at the end of the input."""

    interactive = False
    where = "input"

    @abstractmethod
    def next_command(self, sample: ReviewSample) -> Command | None:
        """The next decision for ``sample``, or None when the input has ended."""

    def close(self) -> None:  # noqa: B027 - most deciders hold nothing to release
        """Release the input (idempotent)."""


class LineDecider(Decider):
    """One command a line from a text stream (stdin or a file); a bad line is an error that
    names it, unless ``interactive`` (then the person is told and asked again)."""

    def __init__(self, stream: TextIO, name: str = "stdin", *, interactive: bool = False,
                 out: TextIO | None = None, owned: bool = False) -> None:
        self.stream, self.name, self.interactive, self.out = stream, name, interactive, out
        self.owned = owned
        self.line = 0

    def close(self) -> None:
        if self.owned:
            self.stream.close()

    @property
    def where(self) -> str:
        return f"{self.name} line {self.line}"

    def next_command(self, sample: ReviewSample) -> Command | None:
        while True:
            if self.interactive and self.out is not None:
                self.out.write("> ")
                self.out.flush()
            raw = self.stream.readline()
            if not raw:
                return None
            self.line += 1
            try:
                command = parse_command(raw)
            except CommandError as err:
                if not self.interactive:
                    raise CommandError(f"{self.where}: {err}") from None
                if self.out is not None:
                    self.out.write(f"  ! {err}\n")
                continue
            if command is not None:
                if not self.interactive and self.out is not None:
                    self.out.write(f"> {command.text}\n")
                return command


class TruthDecider(Decider):
    """Answers from the sim's ground truth (the demo's unattended review): accept when the
    model box has IoU >= ``min_iou`` with the exact visible box, else edit to that box; "not
    visible" when the object is not in view; skip rows without ground truth."""

    where = "ground truth"

    def __init__(self, min_iou: float = 0.5, out: TextIO | None = None) -> None:
        self.min_iou, self.out = min_iou, out

    def next_command(self, sample: ReviewSample) -> Command | None:
        from ovla_data.boxes import box_iou

        if not sample.has_truth:
            command = Command("skip", text="skip (no ground truth)")
        elif sample.truth is None:
            command = Command("not_visible", text="not-visible")
        else:
            t = sample.truth
            box = (t.x1, t.y1, t.x2, t.y2)
            m = sample.model_box
            iou = 0.0 if m is None else float(box_iou([m.x1, m.y1, m.x2, m.y2], box)[0, 0])
            if iou >= self.min_iou:
                command = Command("accept", text=f"accept (IoU {iou:.2f})")
            else:
                command = Command("edit", box=box,
                                  text=f"edit {' '.join(f'{v:g}' for v in box)} (IoU {iou:.2f})")
        if self.out is not None:
            self.out.write(f"> {command.text}\n")
        return command


KEYS = {"a": "accept", "r": "reject", "n": "not_visible", "u": "undo", "b": "back",
        "s": "skip", "q": "quit", "h": "help", "?": "help", "\x04": "quit"}


class KeyDecider(Decider):
    """Single keys on a terminal (cbreak mode): a r 1-9 n u b s q ?, and e opens a line for
    ``x1 y1 x2 y2`` or nudges like ``x1-4``. Ctrl-C quits like q."""

    interactive = True
    where = "keyboard"

    def __init__(self, stream: TextIO, out: TextIO) -> None:
        self.stream, self.out = stream, out
        self.fd = stream.fileno()
        self._saved = None

    def _cbreak(self, on: bool) -> None:
        """Keys arrive one by one (no Enter, no echo) while on; a typed line while off. Input
        typed ahead is kept (TCSANOW, never TCSAFLUSH)."""
        import termios
        import tty

        if on and self._saved is None:
            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd, termios.TCSANOW)
        elif not on and self._saved is not None:
            termios.tcsetattr(self.fd, termios.TCSANOW, self._saved)
            self._saved = None

    def close(self) -> None:
        self._cbreak(False)

    def _line(self) -> str:
        """A line typed in cbreak mode, echoed here (backspace edits; Enter ends it)."""
        chars: list[str] = []
        while True:
            key = os.read(self.fd, 1).decode("utf-8", errors="replace")
            if key in ("", "\n", "\r", "\x04"):
                self.out.write("\n")
                return "".join(chars)
            if key in ("\x7f", "\b"):
                if chars:
                    chars.pop()
                    self.out.write("\b \b")
            elif key.isprintable():
                chars.append(key)
                self.out.write(key)
            self.out.flush()

    def next_command(self, sample: ReviewSample) -> Command | None:
        self._cbreak(True)
        while True:
            self.out.write("key> ")
            self.out.flush()
            key = os.read(self.fd, 1).decode("utf-8", errors="replace")
            if key == "":
                return None
            if key in ("\n", "\r", " "):
                self.out.write("\r")
                continue
            self.out.write((key if key.isprintable() else "") + "\n")
            if key.isdigit() and key != "0":
                return Command("choose", candidate=int(key), text=key)
            if key == "e":
                self.out.write("box x1 y1 x2 y2, or nudges like x1-4 y2+3: ")
                self.out.flush()
                line = self._line().strip()
                try:
                    command = parse_command("edit " + line) if line else None
                except CommandError as err:
                    self.out.write(f"  ! {err}\n")
                    continue
                if command is not None:
                    return command
                continue
            if key in KEYS:
                return Command(KEYS[key], text=key)
            self.out.write(f"  ! {key!r} is not a key here; ? shows them\n")


def keyframe_line(item: QueueItem, final: Mapping[str, ReviewDecision]) -> str:
    """The episode's keyframes for the terminal: ``[5]`` is this step, ``0✓`` is decided.

    Examples: ``episode episode_000000 · keyframes 0✓ [5] 9 · 5 is a keyframe``,
    ``... · keyframes 0 5 9 · step 3 is propagated from 0 and 5``.
    """
    episode, frame = item.keyframes, item.frame_index
    marks = []
    for f, sample_id in zip(episode.frames, episode.sample_ids, strict=True):
        mark = f"[{f}]" if f == frame else str(f)
        marks.append(mark + ("✓" if sample_id in final else ""))
    line = f"episode {item.episode_id} · keyframes {' '.join(marks) or 'none'}"
    around = [episode.frames[k] for k in episode.around(frame)] if frame is not None else []
    if item.keyframe:
        return f"{line} · {frame} is a keyframe"
    if around:
        return f"{line} · step {frame} is propagated from {' and '.join(map(str, around))}"
    return line


def _xyxy(box: Box | None) -> tuple[float, float, float, float] | None:
    return None if box is None else (box.x1, box.y1, box.x2, box.y2)


@dataclass
class SessionSummary:
    """What a review session did; ``spot_changed`` is how many spot-checked auto rows the
    reviewer changed, ``latencies`` the seconds from each decision to the next sample shown."""

    queue: int = 0
    decided_before: int = 0
    decided: int = 0
    this_session: int = 0
    undone: int = 0
    skipped: int = 0
    actions: dict[str, int] = field(default_factory=dict)
    spot_checks: int = 0
    spot_decided: int = 0
    spot_changed: int = 0
    elapsed_s: float = 0.0
    quit: bool = False
    latencies: list[float] = field(default_factory=list)

    @property
    def left(self) -> int:
        return self.queue - self.decided

    @property
    def rate_per_min(self) -> float:
        return 60.0 * self.this_session / self.elapsed_s if self.elapsed_s > 0 else 0.0


class _Null:
    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


def _write_line(out: TextIO, text: str) -> None:
    out.write(text + "\n")
    out.flush()


class ReviewSession:
    """Walks a queue: shows a sample, takes a command, logs the decision, shows the next.

    ``load`` reads queue entry k as a ``ReviewSample`` (a ``SampleLoader``); the next entry
    is read in a thread while the person decides.
    """

    def __init__(self, queue: Sequence[QueueItem], load: Callable[[int], ReviewSample],
                 log: CorrectionsLog, decider: Decider, *, viewer: ReviewViewer | None = None,
                 out: TextIO | None = None, clock: Callable[[], float] = time.perf_counter,
                 until_boxed: bool = False) -> None:
        self.queue = list(queue)
        self.until_boxed = until_boxed
        self.log = log
        self.decider = decider
        self.viewer = viewer or ReviewViewer()
        self.out = out if out is not None else _Null()
        self.clock = clock
        self._prefetch = Prefetcher(load)
        self._positions = {item.sample_id: k for k, item in enumerate(self.queue)}
        self._by_episode: dict[str, list[int]] = {}
        for k, item in enumerate(self.queue):
            if item.episode_id is not None:
                self._by_episode.setdefault(item.episode_id, []).append(k)
        self._flags: list[bool] | None = None
        self.summary = SessionSummary(queue=len(self.queue),
                                      spot_checks=sum(it.spot_check for it in self.queue))

    # -- where to go --------------------------------------------------------------------

    def _decided(self, position: int, fixed: FixedFrames | None = None) -> bool:
        """Decided, or a propagated step the fixed steps beside it cover."""
        item = self.queue[position]
        return item.sample_id in self.log.final or covered(item, self.log.final, fixed)

    def _walk(self) -> list[int]:
        """Queue positions in visiting order: after the last decision in force, round once."""
        start = 0
        for decision in reversed(self.log.in_force):
            if decision.sample_id in self._positions:
                start = self._positions[decision.sample_id] + 1
                break
        n = len(self.queue)
        return [(start + k) % n for k in range(n)]

    def _next_undecided(self, walk: list[int], cursor: int) -> int:
        k = cursor
        while k < len(walk) and self._decided(walk[k]):
            k += 1
        return k

    def _count(self, changed: str | None = None) -> int:
        """Decided queue entries; after a decision on ``changed`` only its episode (or the
        row itself) is looked at again, so a keystroke costs O(episode), not O(queue)."""
        position = self._positions.get(changed) if changed is not None else None
        if self._flags is None or position is None:
            self._flags = [self._decided(k) for k in range(len(self.queue))]
        else:
            item = self.queue[position]
            fixed = fixed_frames(item.keyframes, self.log.final) if item.keyframes else None
            positions = self._by_episode.get(item.episode_id, [position]) if item.episode_id \
                else [position]
            for k in positions:
                self._flags[k] = self._decided(k, fixed)
        return sum(self._flags)

    def _progress(self) -> str:
        s = self.summary
        s.elapsed_s = self.clock() - self._started
        return (f"{s.decided}/{s.queue} decided · {s.left} left · "
                f"{s.rate_per_min:.1f} decisions/min")

    # -- the loop -----------------------------------------------------------------------

    def run(self) -> SessionSummary:
        s = self.summary
        self._started = self.clock()
        s.decided_before = s.decided = self._count()
        if not self.queue:
            _write_line(self.out, "the queue is empty: nothing to review")
            return self._finish()
        if s.decided_before:
            _write_line(self.out, f"resuming: {s.decided_before} of {s.queue} already decided "
                                  f"(log {self.log.path})")
        if self.decider.interactive:
            _write_line(self.out, f"keys: {KEYS_HELP}; ? for help")
        walk = self._walk()
        cursor = self._next_undecided(walk, 0)
        if cursor == len(walk):
            _write_line(self.out, "every sample of the queue is decided")
        pending: float | None = None
        try:
            while cursor < len(walk) and not (self.until_boxed and self._boxed()):
                position = walk[cursor]
                sample = self._prefetch.get(position)
                nxt = self._next_undecided(walk, cursor + 1)
                self._prefetch.prefetch(walk[nxt] if nxt < len(walk) else None)
                moved, pending = self._visit(sample, walk, cursor, pending)
                if moved is None:
                    s.quit = True
                    break
                cursor = moved
        except KeyboardInterrupt:
            s.quit = True
            _write_line(self.out, "\ninterrupted: every decision so far is in the log")
        finally:
            self._prefetch.close()
        return self._finish()

    def _boxed(self) -> bool:
        """A decision in force gives a box (the first exemplar of its object)."""
        return any(d.box is not None and d.action in ("accept", "choose", "edit")
                   for d in self.log.final.values())

    def _finish(self) -> SessionSummary:
        s = self.summary
        s.decided = self._count()
        self._progress()
        s.spot_decided = s.spot_changed = 0
        for item in self.queue:
            decision = self.log.final.get(item.sample_id)
            if item.spot_check and decision is not None:
                s.spot_decided += 1
                s.spot_changed += changed_by(decision, decision.replaced)
        return s

    def _show(self, sample: ReviewSample, decision: ReviewDecision | None) -> None:
        item = sample.item
        reasons = f" ({', '.join(item.reasons)})" if item.reasons else ""
        where = f"camera {sample.annotated}" if sample.is_robot else (
            f"camera {item.camera}" if item.camera else item.source)
        lines = [f"[{sample.position + 1}/{len(self.queue)}] {item.object} · {where} · "
                 f"{sample.width}x{sample.height} · {item.sample_id} · {item.status}{reasons}"]
        current = decision.box if decision is not None else sample.model_box
        for k, cand in enumerate(sample.candidates, start=1):
            mark = "*" if same_box(cand.box, current) else " "
            box = " ".join(f"{v:g}" for v in _xyxy(cand.box))
            lines.append(f"  {k}{mark} {cand.score:.2f}  [{box}]")
        if not sample.candidates:
            lines.append("  no candidates: edit a box (e) or mark not visible (n)")
        if decision is not None:
            lines.append(f"  decision: {describe(decision)}")
        if sample.is_robot and item.keyframes is not None:
            lines.append("  " + keyframe_line(item, self.log.final))
        _write_line(self.out, "\n".join(lines))
        self.viewer.show(sample, total=len(self.queue), decision=decision,
                         progress=self._progress(), decisions=self.log.final)

    def _visit(self, sample: ReviewSample, walk: list[int], cursor: int,
               pending: float | None) -> tuple[int | None, float | None]:
        """Show one sample and take commands until one moves on; returns the new cursor (None
        to quit) and the time of the decision that moved on (for the latency figures)."""
        decision = self.log.final.get(sample.sample_id)
        self._show(sample, decision)
        if pending is not None:
            self.summary.latencies.append(self.clock() - pending)
        draft: Box | None = None
        while True:
            command = self.decider.next_command(sample)
            if command is None or command.action == "quit":
                return None, None
            started = self.clock()
            try:
                result = self._apply(sample, command, decision, draft, walk, cursor)
            except (CommandError, BoxError) as err:
                if not self.decider.interactive:
                    raise CommandError(f"{self.decider.where}: {err}") from None
                _write_line(self.out, f"  ! {err}")
                continue
            if isinstance(result, Box):
                draft = result
                self.viewer.update(sample, total=len(self.queue), decision=decision,
                                   draft=draft, progress=self._progress(),
                                   decisions=self.log.final)
                _write_line(self.out, "  draft: " + " ".join(f"{v:g}" for v in _xyxy(draft))
                            + " (a saves it)")
                continue
            if result is None:
                continue
            return result, started

    def _record(self, sample: ReviewSample, action: str, *, box: Box | None = None,
                candidate: int | None = None, reason: str | None = None) -> ReviewDecision:
        s = self.summary
        decision = self.log.record(sample.sample_id, action, box=box, candidate=candidate,
                                   replaced=sample.model_box, reason=reason)
        s.decided = self._count(sample.sample_id)
        s.this_session += 1
        s.actions[action] = s.actions.get(action, 0) + 1
        self.viewer.update(sample, total=len(self.queue), decision=decision,
                           progress=self._progress(), decisions=self.log.final)
        _write_line(self.out, f"  -> {describe(decision)} · {self._progress()}")
        return decision

    def _box(self, sample: ReviewSample, xyxy) -> Box:
        from ovla_data.boxes import check_xyxy

        return Box.from_xyxy(check_xyxy(list(xyxy), sample.width, sample.height))

    def _apply(self, sample: ReviewSample, command: Command, decision: ReviewDecision | None,
               draft: Box | None, walk: list[int], cursor: int) -> int | Box | None:
        """Carry out one command: a new cursor (moves on), a draft box, or None (stay)."""
        action = command.action
        current = draft or (decision.box if decision is not None else sample.model_box)
        if action == "help":
            _write_line(self.out, HELP)
            return None
        if action == "nudge":
            if current is None:
                raise CommandError("no box to nudge: type a full box (edit x1 y1 x2 y2)")
            xyxy = list(_xyxy(current))
            for edge, delta in command.nudges:
                xyxy[edge] += delta
            xyxy = [min(max(v, 0.0), float(sample.width if k % 2 == 0 else sample.height))
                    for k, v in enumerate(xyxy)]
            return self._box(sample, xyxy)
        if action == "back":
            if cursor == 0:
                _write_line(self.out, "  ! this is the first sample of this pass")
                return None
            return cursor - 1
        if action == "skip":
            self.summary.skipped += 1
            return self._next_undecided(walk, cursor + 1)
        if action == "undo":
            last = self.log.undo_last()
            if last is None:
                _write_line(self.out, "  ! nothing to undo")
                return None
            self.summary.undone += 1
            self.summary.decided = self._count(last.sample_id)
            _write_line(self.out, f"  undid: {describe(last)} on {last.sample_id}")
            if last.sample_id == sample.sample_id:
                self.viewer.update(sample, total=len(self.queue),
                                   decision=self.log.final.get(sample.sample_id),
                                   progress=self._progress(), decisions=self.log.final)
            position = self._positions.get(last.sample_id)
            if position is None:
                _write_line(self.out, "  (that sample is not in this queue)")
                return None
            return walk.index(position)
        if action == "accept":
            if draft is not None:
                kind = "accept" if same_box(draft, sample.model_box) else "edit"
                self._record(sample, kind, box=draft)
            elif decision is not None:
                _write_line(self.out, f"  kept: {describe(decision)}")
            elif sample.model_box is None:
                raise CommandError("nothing to accept (no model box): choose, edit or mark "
                                   "not visible")
            else:
                self._record(sample, "accept", box=sample.model_box)
        elif action == "choose":
            k = command.candidate
            if not 1 <= k <= len(sample.candidates):
                raise CommandError(f"no candidate {k}: this sample has "
                                   f"{len(sample.candidates)}")
            self._record(sample, "choose", box=sample.candidates[k - 1].box, candidate=k - 1)
        elif action == "edit":
            self._record(sample, "edit", box=self._box(sample, command.box))
        elif action == "reject":
            self._record(sample, "reject", reason=command.reason)
        elif action == "not_visible":
            self._record(sample, "not_visible")
        else:  # pragma: no cover - parse_command makes only known actions
            raise ReviewError(f"unhandled command {action}")
        return self._next_undecided(walk, cursor + 1)


# ---- the whole review, as the CLI runs it --------------------------------------------------


def make_decider(scripted: str | None, stdin: TextIO, out: TextIO) -> Decider:
    """``truth``, ``-`` (stdin) or a file path; None: keys on a terminal, else stdin lines."""
    if scripted == "truth":
        return TruthDecider(out=out)
    if scripted in ("-", "stdin"):
        return LineDecider(stdin, "stdin", out=out)
    if scripted is not None:
        path = Path(scripted)
        if not path.is_file():
            raise ReviewError(f"--scripted {scripted}: no such file (or use - for stdin, "
                              "truth for ground truth)")
        return LineDecider(open(path, encoding="utf-8"), str(path), out=out, owned=True)
    if _is_terminal(stdin):
        try:
            import termios  # noqa: F401
        except ImportError:
            return LineDecider(stdin, "keyboard", interactive=True, out=out)
        return KeyDecider(stdin, out)
    return LineDecider(stdin, "stdin", out=out)


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def default_reviewer() -> str:
    """The user name, as ``--reviewer`` defaults to."""
    import getpass

    try:
        return getpass.getuser()
    except Exception:  # no passwd entry and no $USER (containers)
        return os.environ.get("USER") or "reviewer"


@dataclass
class ReviewRun:
    """A finished review: the session's summary and, if it was written, what apply did."""

    session: SessionSummary
    log_path: Path
    applied: ApplySummary | None = None
    viewer_url: str | None = None
    rrd: Path | None = None


def review(annotated: str | Path, out: str | Path, *, queue_spec: QueueSpec | None = None,
           log_path: str | Path | None = None, reviewer: str | None = None,
           scripted: str | None = None, viewer: str = "none", save: str | Path | None = None,
           bind: str = "127.0.0.1", port: int | None = None, web_port: int | None = None,
           apply: bool = True, keep_rejected: bool = False, overwrite: bool = False,
           command: str | None = None, stdin: TextIO | None = None,
           stdout: TextIO | None = None, until_boxed: bool = False,
           decider: Decider | None = None) -> ReviewRun:
    """Review ``annotated``: decisions from ``scripted`` (a file, ``-`` for stdin, ``truth``)
    or the keyboard, shown in ``viewer`` (spawn, serve, save, none; ``save`` adds an .rrd to
    any), logged to ``log_path`` (default beside ``out``); on quit, unless ``apply`` is off,
    ``out`` is written from the log. Running it again resumes. ``until_boxed`` stops at the
    first decision that gives a box (add-object matches that crop in the other photos);
    ``decider`` (kept open: the caller's) replaces ``scripted``, so two sessions can read one
    script in turn."""
    from ovla_data.review.apply import apply_decisions, check_reviewed_output
    from ovla_data.review.log import default_log_path
    from ovla_data.review.queue import build_queue
    from ovla_data.shards import ShardReader

    stdin = stdin if stdin is not None else sys.stdin
    stdout = stdout if stdout is not None else sys.stdout
    reader = ShardReader(annotated)
    if apply:
        check_reviewed_output(annotated, out, overwrite=overwrite)
    queue = build_queue(reader, queue_spec or QueueSpec())
    log_path = Path(log_path) if log_path else default_log_path(out)

    def notify(text: str) -> None:
        _write_line(stdout, text)

    own_decider = decider is None
    decider = decider if decider is not None else make_decider(scripted, stdin, stdout)
    try:
        with CorrectionsLog(log_path, reviewer=reviewer or default_reviewer()) as log:
            shown = ReviewViewer.open(viewer, save=save, bind=bind, port=port,
                                      web_port=web_port, notify=notify)
            try:
                session = ReviewSession(queue, SampleLoader(reader, queue), log, decider,
                                        viewer=shown, out=stdout, until_boxed=until_boxed)
                summary = session.run()
            finally:
                url = shown.url
                shown.close()
    finally:
        if own_decider:
            decider.close()
    run = ReviewRun(summary, log_path, viewer_url=url, rrd=Path(save) if save else None)
    if apply:
        run.applied = apply_decisions(annotated, log_path, out, keep_rejected=keep_rejected,
                                      overwrite=overwrite, command=command)
    return run

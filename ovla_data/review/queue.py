"""The review queue: which annotated rows a person looks at, in which order, and spot checks.

By default the queue is the ``needs_review`` rows, lowest confidence first (a row without a
detection has no confidence and comes first; ties keep the set's order). ``--queue all``,
``low-score`` (the top score under ``score_below``) and ``object=NAME`` pick other rows; object,
source and reason filters narrow any of them. ``sample_accepted`` adds that share of the
auto-accepted rows, drawn with ``seed`` and mixed in at drawn places, so the reviewer cannot
tell them apart: the guard against agreeing with the model by habit.

Robot steps come by episode: episodes in the order of their lowest-scoring queued keyframe, and
in an episode its keyframes first (lowest score first), then its other steps in frame order. The
detector only ran on keyframes; the steps between were propagated from them, and apply redoes
them from the keyframes a person fixed (``apply``), so a propagated step is passed over
(``covered``) once the keyframes on both sides of it are decided and agree on visibility (both
boxed or both not visible). It still comes up when a neighbouring keyframe is undecided or was
rejected, or when one neighbour is visible and the other not (where the object appears or
disappears is not known: a person places that step). An episode without keyframes (nothing
annotated) is reviewed step by step. ``--queue all`` orders robot steps the same way.

The queue is built from a column projection (no image bytes); a sample's images are read when
it is shown (``load_sample``), one row group at a time, and ``Prefetcher`` reads the next one
while the person decides. Robot steps are reviewed in their annotated camera; the other cameras
come along as extra views, and ``SampleLoader`` adds the episode's keyframes (the annotated
camera's image and model box at each, read once per episode) for the viewer's keyframe strip.
"""

from __future__ import annotations

import bisect
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from ovla_data.records import (
    AnnotatedImage,
    AnnotatedRobotStep,
    Box,
    Candidate,
    ReviewDecision,
)
from ovla_data.review.errors import ReviewError
from ovla_data.shards import ShardReader

QUEUE_MODES = ("needs-review", "all", "low-score", "object=NAME")


@dataclass(frozen=True)
class QueueSpec:
    """Which rows to review. ``mode`` is one of ``QUEUE_MODES``; empty filters pass all."""

    mode: str = "needs-review"
    objects: tuple[str, ...] = ()
    sources: tuple[str, ...] = ()
    reasons: tuple[str, ...] = ()
    score_below: float = 0.5
    sample_accepted: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        mode = self.mode.replace("_", "-")
        object.__setattr__(self, "mode", mode)
        if mode not in ("needs-review", "all", "low-score") and not (
                mode.startswith("object=") and len(mode) > len("object=")):
            raise ReviewError(f"unknown queue {self.mode!r}: use one of {', '.join(QUEUE_MODES)}")
        if not 0.0 <= self.sample_accepted <= 1.0:
            raise ReviewError(f"--sample-accepted must be a share in [0, 1], got "
                              f"{self.sample_accepted}")
        if not 0.0 <= self.score_below <= 1.0:
            raise ReviewError(f"--score-below must be a score in [0, 1], got {self.score_below}")


@dataclass(frozen=True)
class EpisodeKeyframes:
    """The keyframes of one robot episode, in frame order (one object shared by its steps):
    frame, global row, ``sample_id``, whether the model boxed the target there, and whether
    the keyframe is settled without a person (its status is not ``needs_review``)."""

    episode_id: str
    frames: tuple[int, ...] = ()
    rows: tuple[int, ...] = ()
    sample_ids: tuple[str, ...] = ()
    visible: tuple[bool, ...] = ()
    settled: tuple[bool, ...] = ()
    steps: tuple[tuple[int, str], ...] = ()
    """(frame, ``sample_id``) of every step of the episode, in frame order."""

    def around(self, frame: int) -> tuple[int, ...]:
        """Positions (into ``frames``) of the nearest keyframe before and after ``frame``
        (one when ``frame`` is outside them; none when it is a keyframe itself)."""
        k = bisect.bisect_left(self.frames, frame)
        if k < len(self.frames) and self.frames[k] == frame:
            return ()
        return tuple(([k - 1] if k > 0 else []) + ([k] if k < len(self.frames) else []))


@dataclass(frozen=True)
class QueueItem:
    """One row to review: where it is (global row index) and what ranks and filters it.

    Robot steps carry their episode, frame, whether the detector ran there (``keyframe``) and
    the episode's keyframes."""

    index: int
    sample_id: str
    object: str | None
    source: str
    camera: str | None
    status: str
    reasons: tuple[str, ...]
    score: float | None
    spot_check: bool = False
    episode_id: str | None = None
    frame_index: int | None = None
    keyframe: bool = False
    keyframes: EpisodeKeyframes | None = field(default=None, repr=False)

    @property
    def propagated(self) -> bool:
        """A robot step whose box was propagated from the episode's keyframes."""
        return (not self.keyframe and self.keyframes is not None
                and bool(self.keyframes.frames))


FixedFrames = tuple[tuple[int, ...], tuple[tuple[bool, bool, bool], ...]]
"""Sorted frames of an episode's fixed steps and, for each, (visible, settled, by a person)."""


def fixed_frames(episode: EpisodeKeyframes, final: Mapping[str, ReviewDecision]
                 ) -> FixedFrames:
    """The steps ``apply`` re-propagates from: every decided step but a reject (a person's),
    and every undecided keyframe (the model's; settled unless it needs review)."""
    fixed: dict[int, tuple[bool, bool, bool]] = {}
    for k, frame in enumerate(episode.frames):
        if episode.sample_ids[k] not in final:
            fixed[frame] = (episode.visible[k], episode.settled[k], False)
    for frame, sample_id in episode.steps:
        decision = final.get(sample_id)
        if decision is not None and decision.action != "reject":
            fixed[frame] = (decision.box is not None, True, True)
    frames = tuple(sorted(fixed))
    return frames, tuple(fixed[f] for f in frames)


def covered(item: QueueItem, final: Mapping[str, ReviewDecision],
            fixed: FixedFrames | None = None) -> bool:
    """Whether a propagated step needs no look of its own, by ``apply``'s rule: a person fixed
    a step beside it, every fixed step beside it is settled, and they agree on visibility.
    ``fixed`` is ``fixed_frames`` of its episode, when the caller already has it."""
    if not item.propagated or item.frame_index is None or item.sample_id in final:
        return False
    frames, states = fixed if fixed is not None else fixed_frames(item.keyframes, final)
    k = bisect.bisect_left(frames, item.frame_index)
    beside = [states[j] for j in (k - 1, k) if 0 <= j < len(frames)]
    return (any(human for _, _, human in beside) and all(s for _, s, _ in beside)
            and len({visible for visible, _, _ in beside}) == 1)


def _score(row: dict) -> float | None:
    provenance = row.get("provenance")
    if provenance and provenance.get("score") is not None:
        return float(provenance["score"])
    candidates = row.get("candidates") or []
    return max((float(c["score"]) for c in candidates), default=None)


def _is_robot(reader: ShardReader) -> bool:
    return reader.model is AnnotatedRobotStep


def check_reviewable(reader: ShardReader) -> None:
    """Refuse sets that annotate has not been run on (no candidates, boxes or statuses)."""
    if reader.model not in (AnnotatedImage, AnnotatedRobotStep):
        raise ReviewError(
            f"{reader.directory} holds {reader.manifest.row_model} rows; review reads an "
            "annotated set (run ovla-data annotate first)")


def read_items(reader: ShardReader) -> list[QueueItem]:
    """Every row of an annotated set as a queue item (no image bytes are read)."""
    check_reviewable(reader)
    robot = _is_robot(reader)
    keys: list[tuple] = []
    columns = ["sample_id", "object", "status", "reasons", "candidates", "provenance"]
    columns += ["dataset", "annotated_camera", "episode_id", "frame_index", "keyframe",
                "box"] if robot else ["source", "camera"]
    items = []
    for index, row in enumerate(reader.iter_rows(columns=columns)):
        items.append(QueueItem(
            index=index,
            sample_id=row["sample_id"],
            object=row["object"],
            source=row["dataset"] if robot else row["source"],
            camera=row["annotated_camera"] if robot else row["camera"],
            status=row["status"],
            reasons=tuple(row["reasons"] or ()),
            score=_score(row),
            episode_id=row.get("episode_id"),
            frame_index=row.get("frame_index"),
            keyframe=bool(row.get("keyframe")),
        ))
        if robot and row.get("keyframe"):
            keys.append((row["episode_id"], row["frame_index"], index, row["sample_id"],
                         row["box"] is not None, row["status"] != "needs_review"))
    if not robot:
        return items
    by_episode: dict[str, list[tuple]] = {}
    for key in keys:
        by_episode.setdefault(key[0], []).append(key[1:])
    steps: dict[str, list[tuple[int, str]]] = {}
    for item in items:
        steps.setdefault(item.episode_id, []).append((item.frame_index, item.sample_id))
    episodes = {}
    for item in items:
        if item.episode_id not in episodes:
            found = sorted(by_episode.get(item.episode_id, []))
            columns = [tuple(c) for c in zip(*found, strict=True)] if found else [()] * 5
            episodes[item.episode_id] = EpisodeKeyframes(
                item.episode_id, *columns, steps=tuple(sorted(steps[item.episode_id])))
    return [replace(item, keyframes=episodes[item.episode_id]) for item in items]


def _passes(item: QueueItem, spec: QueueSpec, *, reasons: bool = True) -> bool:
    if spec.objects and item.object not in spec.objects:
        return False
    if spec.sources and item.source not in spec.sources:
        return False
    if reasons and spec.reasons and not set(item.reasons) & set(spec.reasons):
        return False
    return True


def _selected(item: QueueItem, spec: QueueSpec) -> bool:
    if spec.mode == "needs-review":
        return item.status == "needs_review"
    if spec.mode == "low-score":
        return item.score is None or item.score < spec.score_below
    if spec.mode.startswith("object="):
        return item.object == spec.mode.removeprefix("object=")
    return True


def _rank(item: QueueItem) -> tuple[float, int]:
    return (-1.0 if item.score is None else item.score, item.index)


def _ordered(chosen: list[QueueItem]) -> list[QueueItem]:
    """Lowest score first; robot steps by episode (its lowest-scoring keyframe; a propagated
    step has no score of its own), keyframes first."""
    first: dict[object, tuple[float, int]] = {}
    for item in sorted(chosen, key=lambda it: it.propagated):
        group = item.episode_id if item.episode_id is not None else ("row", item.index)
        if item.propagated and group in first:
            continue
        first[group] = min(first.get(group, _rank(item)), _rank(item))

    def key(item: QueueItem):
        group = item.episode_id if item.episode_id is not None else ("row", item.index)
        if item.propagated:
            return (first[group], 1, (item.frame_index or 0, item.index))
        return (first[group], 0, _rank(item))

    return sorted(chosen, key=key)


def select(items: Sequence[QueueItem], spec: QueueSpec) -> list[QueueItem]:
    """The queue for ``spec``: selected rows lowest score first, spot checks mixed in."""
    chosen = _ordered([it for it in items if _selected(it, spec) and _passes(it, spec)])
    if spec.sample_accepted <= 0:
        return chosen
    taken = {it.index for it in chosen}
    pool = [it for it in items if it.status == "auto" and it.index not in taken
            and _passes(it, spec, reasons=False)]
    if not pool:
        return chosen
    count = min(len(pool), max(1, round(spec.sample_accepted * len(pool))))
    rng = np.random.default_rng([spec.seed, 7])
    picks = sorted(rng.choice(len(pool), count, replace=False).tolist())
    spots = [replace(pool[k], spot_check=True) for k in picks]
    places = sorted(rng.integers(0, len(chosen) + 1, count).tolist())
    queue: list[QueueItem] = []
    start = 0
    for place, spot in zip(places, rng.permutation(len(spots)).tolist(), strict=True):
        queue.extend(chosen[start:place])
        queue.append(spots[spot])
        start = place
    queue.extend(chosen[start:])
    return queue


def build_queue(reader: ShardReader, spec: QueueSpec) -> list[QueueItem]:
    """The review queue of an annotated set (deterministic for a set, ``spec`` and seed)."""
    return select(read_items(reader), spec)


@dataclass(frozen=True)
class View:
    """One encoded camera image of a sample, as stored (JPEG or PNG bytes)."""

    name: str
    data: bytes
    width: int
    height: int


@dataclass(frozen=True)
class Keyframe:
    """One keyframe of a robot step's episode: the annotated camera's image as stored, and the
    model's box there (None: not visible)."""

    frame_index: int
    sample_id: str
    view: View
    box: Box | None
    status: str


@dataclass(frozen=True)
class ReviewSample:
    """A queue item with its row: the views, the candidates and the model's box.

    ``annotated`` names the view the boxes are on; ``truth`` is the sim's exact visible box
    when the row has ground truth (``has_truth``; None then means the object is not visible).
    """

    item: QueueItem
    position: int
    record: AnnotatedImage | AnnotatedRobotStep
    views: tuple[View, ...]
    annotated: str
    candidates: tuple[Candidate, ...]
    model_box: Box | None
    has_truth: bool = False
    truth: Box | None = None
    keyframes: tuple[Keyframe, ...] = ()
    width: int = field(init=False)
    height: int = field(init=False)

    def __post_init__(self) -> None:
        view = next(v for v in self.views if v.name == self.annotated)
        object.__setattr__(self, "width", view.width)
        object.__setattr__(self, "height", view.height)

    @property
    def sample_id(self) -> str:
        return self.item.sample_id

    @property
    def is_robot(self) -> bool:
        return isinstance(self.record, AnnotatedRobotStep)


IMAGE_VIEW = "image"
"""The view name of an image row (its camera, if any, is shown in the prompt)."""


KEYFRAME_COLUMNS = ("sample_id", "frame_index", "cameras", "images", "widths", "heights",
                    "annotated_camera", "box", "status")


def load_keyframes(reader: ShardReader, item: QueueItem,
                   row_of: Callable[[int], dict] | None = None) -> tuple[Keyframe, ...]:
    """The keyframes of ``item``'s episode (none for an image row), read from ``reader``, or
    by ``row_of(global index)`` (a loader's cached row groups)."""
    episode = item.keyframes
    if episode is None:
        return ()
    out = []
    for index, sample_id in zip(episode.rows, episode.sample_ids, strict=True):
        row = row_of(index) if row_of else reader.row(index, columns=KEYFRAME_COLUMNS)
        if row["sample_id"] != sample_id:
            raise ReviewError(f"{reader.directory} changed while reviewing (row {index})")
        camera = row["annotated_camera"]
        if camera not in row["cameras"]:
            continue
        i = row["cameras"].index(camera)
        view = View(camera, row["images"][i]["bytes"], row["widths"][i], row["heights"][i])
        box = Box.model_validate(row["box"]) if row["box"] is not None else None
        out.append(Keyframe(row["frame_index"], sample_id, view, box, row["status"]))
    return tuple(out)


def sample_from_record(record: AnnotatedImage | AnnotatedRobotStep, item: QueueItem,
                       position: int, keyframes: tuple[Keyframe, ...] = ()) -> ReviewSample:
    if isinstance(record, AnnotatedRobotStep):
        if record.annotated_camera is None:
            raise ReviewError(f"robot step {record.sample_id} has no annotated camera to review")
        views = tuple(View(name, image.bytes, w, h) for name, image, w, h in zip(
            record.cameras, record.images, record.widths, record.heights, strict=True))
        i = record.camera_index()
        truth = record.truth[i] if record.truth else None
        annotated = record.annotated_camera
    else:
        views = (View(IMAGE_VIEW, record.image.bytes, record.width, record.height),)
        truth = record.truth
        annotated = IMAGE_VIEW
    return ReviewSample(item=item, position=position, record=record, views=views,
                        annotated=annotated, candidates=tuple(record.candidates),
                        model_box=record.box, has_truth=truth is not None,
                        truth=truth.modal if truth is not None else None, keyframes=keyframes)


def load_sample(reader: ShardReader, queue: Sequence[QueueItem], position: int, *,
                keyframes: bool = False) -> ReviewSample:
    """The full row of queue entry ``position`` (reads one row group of the set), with its
    episode's keyframes when ``keyframes`` (a robot step)."""
    item = queue[position]
    row = reader.row(item.index)
    if row["sample_id"] != item.sample_id:
        raise ReviewError(f"{reader.directory} changed while reviewing (row {item.index})")
    shown = load_keyframes(reader, item) if keyframes else ()
    return sample_from_record(reader.model.model_validate(row), item, position, shown)


class SampleLoader:
    """``load_sample`` with the last ``cache_groups`` row groups kept, so a queue that jumps
    between row groups (lowest score first) re-reads none of them in a small set; a robot
    step comes with its episode's keyframes, read once while the queue stays in the episode."""

    def __init__(self, reader: ShardReader, queue: Sequence[QueueItem],
                 cache_groups: int = 3, *, keyframes: bool = True) -> None:
        self.reader, self.queue, self.cache_groups = reader, queue, max(1, cache_groups)
        self.keyframes = keyframes
        self._tables: OrderedDict[tuple[int, int], object] = OrderedDict()
        self._episode: tuple[str | None, tuple[Keyframe, ...]] = (None, ())

    def _row(self, index: int) -> dict:
        """Row ``index`` from the cached row groups (reading its group if not cached)."""
        file_index, group, row = self.reader.locate(index)
        key = (file_index, group)
        table = self._tables.pop(key, None)
        if table is None:
            table = self.reader.read_row_group(file_index, group)
        self._tables[key] = table
        while len(self._tables) > self.cache_groups:
            self._tables.popitem(last=False)
        return table.slice(row, 1).to_pylist()[0]

    def __call__(self, position: int) -> ReviewSample:
        item = self.queue[position]
        keyframes = self._keyframes(item)  # first: the step's own group stays the freshest
        data = self._row(item.index)
        if data["sample_id"] != item.sample_id:
            raise ReviewError(f"{self.reader.directory} changed while reviewing "
                              f"(row {item.index})")
        return sample_from_record(self.reader.model.model_validate(data), item, position,
                                  keyframes)

    def _keyframes(self, item: QueueItem) -> tuple[Keyframe, ...]:
        if not self.keyframes or item.keyframes is None:
            return ()
        if self._episode[0] != item.episode_id:
            self._episode = (item.episode_id, load_keyframes(self.reader, item, self._row))
        return self._episode[1]


class Prefetcher:
    """Loads one queue entry ahead in a thread, so the next sample is ready at the decision.

    Every load runs in the one worker thread (a ``ShardReader`` is not shared across threads).
    """

    def __init__(self, load: Callable[[int], ReviewSample]) -> None:
        self._load = load
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="review-prefetch")
        self._pending: tuple[int, Future] | None = None

    def prefetch(self, position: int | None) -> None:
        if position is None or (self._pending and self._pending[0] == position):
            return
        self._pending = (position, self._pool.submit(self._load, position))

    def get(self, position: int) -> ReviewSample:
        if self._pending and self._pending[0] == position:
            future = self._pending[1]
            self._pending = None
            return future.result()
        return self._pool.submit(self._load, position).result()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def spot_check_count(queue: Sequence[QueueItem]) -> int:
    return sum(1 for it in queue if it.spot_check)

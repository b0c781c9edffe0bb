"""The robot capture stage: episodes become tasks, one picklable function turns a task into rows.

``capture_robot`` opens a dataset (LeRobot v3.0/v2.1, ACT/DexVLA HDF5, or sidecar videos and
frame folders), chooses the cameras and the annotated camera, and runs one task per episode
through ``ovla_data.engines.run_stage``: ``capture_task`` reads the episode's kept steps
(``every``-th frame), parses the instruction's target object and yields ``RobotStep`` rows, so
a Ray engine can run the same function. Nothing here prints; heavy libraries load lazily.

Broken episodes: an episode whose files are missing or unreadable (a missing or truncated
video, a corrupt HDF5 file, a bad sidecar) is listed in the manifest's ``quarantine`` with the
reason and the run goes on; with ``strict`` it is an error. A dataset-level problem (unknown
version, missing metadata, unknown camera) is an error before anything is written, and so is a
dataset with no readable episode at all (no shard set is written).
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ovla_data.errors import OvlaError
from ovla_data.records import Image, QuarantineEntry, RobotStep, make_sample_id

FORMATS = ("lerobot", "hdf5", "video")
"""Source readers, each a module of this package with ``open_dataset`` and ``iter_steps``."""

UNPARSED_FLAG = "unparsed_instruction"
"""Flag of a step whose instruction names no target object the patterns recognise."""


# ---- errors --------------------------------------------------------------------------------


class RobotDatasetError(OvlaError):
    """A robot dataset that cannot be captured as asked."""


class UnsupportedDatasetError(RobotDatasetError):
    """A dataset of a format or version ovla-data does not read, or missing its metadata."""


class UnknownCameraError(RobotDatasetError):
    """A camera name that the dataset does not have."""


class NoEpisodesError(RobotDatasetError):
    """A dataset without any readable episode (nothing is written)."""


class EpisodeError(RobotDatasetError):
    """One episode cannot be read; it is quarantined unless the run is strict."""

    def __init__(self, task_index: int, episode: str, reason: str) -> None:
        super().__init__(f"episode {episode}: {reason}")
        self.task_index = task_index
        self.episode = episode
        self.reason = reason

    def __reduce__(self):  # keep the fields across process boundaries
        return (type(self), (self.task_index, self.episode, self.reason))


# ---- what readers produce ----------------------------------------------------------------


@dataclass(frozen=True)
class RawStep:
    """One kept step as a reader yields it: images aligned with the task's cameras."""

    frame_index: int
    timestamp: float
    instruction: str
    state: list[float]
    action: list[float]
    images: list[Any]  # video.EncodedImage, one per camera


@dataclass(frozen=True)
class EpisodeRef:
    """One episode of a dataset: its id, where it is (for quarantine) and what its reader
    needs (a small picklable value)."""

    episode_id: str
    where: str
    payload: Any
    aliases: tuple[str, ...] = ()


@dataclass
class RobotSource:
    """An opened dataset: its format, cameras, episodes and what goes into the manifest."""

    reader: str
    source_format: str
    root: str
    name: str
    fps: float | None
    cameras: list[str]
    episodes: list[EpisodeRef]
    camera_aliases: dict[str, str] = field(default_factory=dict)
    quarantine: list[QuarantineEntry] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)
    sample_video: Callable[[Sequence[str]], str | None] | None = None


@dataclass(frozen=True)
class RobotTask:
    """One episode to capture (picklable): everything ``capture_task`` needs."""

    index: int
    reader: str
    root: str
    dataset: str
    episode_id: str
    payload: Any
    cameras: tuple[str, ...]
    annotated_camera: str
    every: int = 1
    object_override: str | None = None
    decoder: str = "opencv"
    skip: bool = False


# ---- the per-task function ---------------------------------------------------------------


def _reader_module(name: str):
    if name not in FORMATS:
        raise UnsupportedDatasetError(f"unknown robot format {name!r}; known: {', '.join(FORMATS)}")
    return importlib.import_module(f"ovla_data.capture.robot.{name}")


def _data_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [OSError, ValueError, KeyError, IndexError, EOFError]
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        errors.append(cv2.error)
    return tuple(errors)


def target_object(instruction: str, override: str | None) -> tuple[str | None, str, list[str]]:
    """(object, object_from, flags) of a step: the map's object, the instruction's, or none."""
    from ovla_data.templates import parse_instruction

    if override is not None:
        return override, "map", []
    match = parse_instruction(instruction)
    if match is None:
        return None, "none", [UNPARSED_FLAG]
    return match.object, "instruction", []


def _row(task: RobotTask, raw: RawStep, parsed: dict) -> RobotStep:
    if raw.instruction not in parsed:
        parsed[raw.instruction] = target_object(raw.instruction, task.object_override)
    obj, obj_from, flags = parsed[raw.instruction]
    images = []
    for camera, image in zip(task.cameras, raw.images, strict=True):
        ext = "png" if image.data.startswith(b"\x89PNG") else "jpg"
        images.append(Image(bytes=image.data,
                            path=f"{task.episode_id}/{camera}/{raw.frame_index:06d}.{ext}"))
    return RobotStep(
        sample_id=make_sample_id("robot", task.dataset, task.episode_id, str(raw.frame_index)),
        dataset=task.dataset,
        episode_id=task.episode_id,
        frame_index=raw.frame_index,
        timestamp=round(float(raw.timestamp), 6),
        instruction=raw.instruction,
        object=obj,
        object_from=obj_from,
        state=[float(v) for v in raw.state],
        action=[float(v) for v in raw.action],
        cameras=list(task.cameras),
        images=images,
        widths=[im.width for im in raw.images],
        heights=[im.height for im in raw.images],
        annotated_camera=task.annotated_camera,
        flags=list(flags),
    )


def capture_task(task: RobotTask) -> Iterator[RobotStep]:
    """The rows of one episode: every ``task.every``-th step, with the chosen cameras' frames.

    Any problem reading the episode is an ``EpisodeError`` carrying the task's index and the
    reason, which the caller turns into a quarantine entry (or an error when strict).
    """
    if task.skip:
        return
    module = _reader_module(task.reader)
    parsed: dict[str, tuple] = {}
    try:
        for raw in module.iter_steps(task):
            yield _row(task, raw, parsed)
    except EpisodeError:
        raise
    except OvlaError as err:
        raise EpisodeError(task.index, task.episode_id, str(err)) from None
    except _data_errors() as err:
        raise EpisodeError(task.index, task.episode_id,
                           f"{type(err).__name__}: {' '.join(str(err).split())}") from None


# ---- choosing what to capture ------------------------------------------------------------


def detect_format(path: Path) -> str:
    """``lerobot``, ``hdf5`` or ``video`` from what ``path`` holds."""
    if not path.exists():
        raise FileNotFoundError(2, "No such file or directory", str(path))
    if path.is_file():
        if path.suffix.lower() in (".hdf5", ".h5"):
            return "hdf5"
        if path.suffix.lower() == ".json":
            return "video"
    elif (path / "meta").is_dir() or (path / "meta" / "info.json").exists():
        return "lerobot"
    elif any(path.glob("*.hdf5")) or any(path.glob("*.h5")):
        return "hdf5"
    elif any(path.glob("*.json")) or any(path.glob("*/episode.json")):
        return "video"
    raise UnsupportedDatasetError(
        f"cannot tell what robot dataset {path} is: expected a LeRobot dataset (meta/info.json), "
        "ACT/DexVLA HDF5 episodes (episode_*.hdf5) or sidecar JSON episodes (episode.json)"
    )


def open_dataset(path: str | Path, format: str | None = None,
                 name: str | None = None) -> RobotSource:
    """Open a robot dataset (format detected unless given) without reading its frames."""
    path = Path(path)
    fmt = format if format not in (None, "auto") else detect_format(path)
    source = _reader_module(fmt).open_dataset(path)
    if name:
        source.name = name
    return source


def resolve_cameras(
    source: RobotSource, cameras: Sequence[str] | None, annotate: str | None
) -> tuple[list[str], str, str]:
    """(chosen cameras, annotated camera, why that one) or ``UnknownCameraError``.

    Default annotated camera: the first chosen camera whose name contains ``right`` (the paper
    boxes the right external camera), else the first chosen camera.
    """
    available = source.cameras
    if not available:
        raise UnsupportedDatasetError(f"{source.root} has no camera streams")

    def known(name: str, what: str) -> str:
        name = source.camera_aliases.get(name, name)
        if name not in available:
            raise UnknownCameraError(
                f"unknown {what} {name!r}; {source.root} has: {', '.join(available)}"
            )
        return name

    chosen: list[str] = []
    for name in cameras or available:
        resolved = known(name, "camera")
        if resolved not in chosen:
            chosen.append(resolved)
    if annotate is not None:
        annotated = known(annotate, "annotate camera")
        if annotated not in chosen:
            raise UnknownCameraError(
                f"annotate camera {annotated!r} is not among the chosen cameras "
                f"({', '.join(chosen)}); add it to the cameras"
            )
        return chosen, annotated, "chosen"
    rights = [c for c in chosen if "right" in c.lower()]
    if rights:
        return chosen, rights[0], "default: the first camera whose name contains 'right'"
    return chosen, chosen[0], "default: no camera name contains 'right', so the first camera"


def load_object_map(object_map: str | Path | dict, source: RobotSource) -> dict[str, str]:
    """Episode id -> object, from a JSON object file (or a dict); names are checked and ids
    the dataset lacks are refused (a typo would silently change nothing)."""
    from ovla_data.templates import check_object_name

    where = "object map" if isinstance(object_map, dict) else f"object map {object_map}"
    if isinstance(object_map, dict):
        data = object_map
    else:
        path = Path(object_map)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise RobotDatasetError(f"{where} is not readable JSON: {err}") from None
    if not isinstance(data, dict):
        raise RobotDatasetError(f"{where} must be a JSON object of episode id -> object name")
    ids = {}
    for ep in source.episodes:
        for key in (ep.episode_id, *ep.aliases):
            ids[key] = ep.episode_id
    mapping: dict[str, str] = {}
    unknown = []
    for key, value in data.items():
        if str(key) not in ids:
            unknown.append(str(key))
            continue
        if not isinstance(value, str):
            raise RobotDatasetError(f"{where}: {key!r} must map to an object name, got {value!r}")
        mapping[ids[str(key)]] = check_object_name(value)
    if unknown:
        examples = ", ".join(repr(e.episode_id) for e in source.episodes[:2])
        raise RobotDatasetError(
            f"{where} names episodes the dataset lacks: {', '.join(map(repr, unknown[:5]))}"
            f" (its episodes are like {examples})"
        )
    return mapping


# ---- the stage -----------------------------------------------------------------------------


@dataclass
class RobotCaptureSummary:
    """What ``capture_robot`` wrote."""

    out: Path
    source_format: str
    dataset: str
    episodes: int
    steps: int
    flagged_episodes: list[str]
    quarantine: list[QuarantineEntry]
    cameras: list[str]
    annotated_camera: str
    annotated_camera_reason: str
    fps: float | None
    decoder: str


class _Progress:
    """Forwards task completions once, across the reruns that quarantine broken episodes."""

    def __init__(self, advance: Callable[[int], None] | None) -> None:
        self.advance = advance
        self.reported = 0
        self.first = False

    def attempt(self, number: int) -> Callable[[int], None] | None:
        if self.advance is None:
            return None
        self.first = number > 0

        def report(n: int) -> None:
            if self.first:
                self.first = False
                n = max(0, n - self.reported)
            if n:
                self.reported += n
                self.advance(n)

        return report


def _discard_output(out: Path, existed: bool) -> None:
    """Remove what an unfinished run wrote (only shard-store files)."""
    from ovla_data.shards import MARKERS_DIR

    if not out.is_dir():
        return
    markers = out / MARKERS_DIR
    if markers.is_dir():
        shutil.rmtree(markers)
    for entry in out.iterdir():
        if entry.name.startswith(("part-", ".part-")):
            entry.unlink()
    if not existed and not any(out.iterdir()):
        out.rmdir()


def _flagged_episodes(out: Path) -> list[str]:
    from ovla_data.shards import ShardReader

    flagged: dict[str, None] = {}
    for batch in ShardReader(out).iter_batches(columns=["episode_id", "flags"]):
        for episode, flags in zip(batch.column(0).to_pylist(), batch.column(1).to_pylist(),
                                  strict=True):
            if flags and UNPARSED_FLAG in flags:
                flagged.setdefault(episode)
    return list(flagged)


def capture_robot(
    dataset: str | Path,
    out: str | Path,
    *,
    cameras: Sequence[str] | None = None,
    annotate_camera: str | None = None,
    every: int = 1,
    object_map: str | Path | dict[str, str] | None = None,
    workers: int | None = None,
    engine: Any = None,
    overwrite: bool = False,
    strict: bool = False,
    format: str | None = None,
    name: str | None = None,
    command: str | None = None,
    progress: Callable[[int], None] | None = None,
    on_start: Callable[[RobotSource, list[str], str, str], None] | None = None,
) -> RobotCaptureSummary:
    """Capture robot episodes into a robot-step shard set at ``out``.

    ``cameras`` (default: all) may use the dataset's full keys or short names;
    ``annotate_camera`` defaults to the first chosen camera named ``*right*``, else the first.
    ``every`` keeps every N-th step of each episode. ``object_map`` (a JSON file or a dict of
    episode id -> object) overrides the objects parsed from instructions. ``name`` is the
    dataset id in sample ids (default: the dataset folder's name). ``on_start`` is called with
    the opened source, the cameras, the annotated camera and why, before any frame is read.

    Examples:
        >>> summary = capture_robot("data/lerobot/pick_place", "data/robot-steps", every=5)
        >>> summary.episodes, summary.steps, summary.flagged_episodes
    """
    from ovla_data.engines import Stage, run_stage
    from ovla_data.shards import prepare_output

    from .video import choose_decoder

    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise RobotDatasetError(f"every must be a positive integer, got {every!r}")
    out = Path(out)
    source = open_dataset(dataset, format, name)
    if not source.episodes:
        raise _no_episodes(source, {})
    chosen, annotated, reason = resolve_cameras(source, cameras, annotate_camera)
    mapping = load_object_map(object_map, source) if object_map is not None else {}
    if strict and source.quarantine:
        first = source.quarantine[0]
        raise RobotDatasetError(f"{first.path}: {first.reason} (strict: no episode is skipped)")
    sample = source.sample_video(chosen) if source.sample_video else None
    decoder = choose_decoder(sample)
    if on_start is not None:
        on_start(source, chosen, annotated, reason)
    tasks = [
        RobotTask(index=i, reader=source.reader, root=source.root, dataset=source.name,
                  episode_id=ep.episode_id, payload=ep.payload, cameras=tuple(chosen),
                  annotated_camera=annotated, every=every,
                  object_override=mapping.get(ep.episode_id), decoder=decoder)
        for i, ep in enumerate(source.episodes)
    ]
    where = {i: ep.where for i, ep in enumerate(source.episodes)}
    failed: dict[int, QuarantineEntry] = {}
    precheck = getattr(_reader_module(source.reader), "precheck", None)
    for task in tasks if precheck is not None else ():
        problem = precheck(task)
        if problem is not None:
            if strict:
                raise RobotDatasetError(f"episode {task.episode_id}: {problem} (strict: no "
                                        "episode is skipped)")
            failed[task.index] = QuarantineEntry(path=where[task.index], reason=problem)
    info = {
        "source_format": source.source_format,
        "dataset": source.name,
        "source": str(Path(source.root).resolve()),
        "fps": source.fps,
        "cameras": chosen,
        "annotated_camera": annotated,
        "annotated_camera_reason": reason,
        "every": every,
        "decoder": decoder,
        **source.info,
    }
    if len(failed) == len(tasks):
        raise _no_episodes(source, failed)
    existed = out.exists()
    prepare_output(out, overwrite=overwrite)  # refuse a foreign or complete directory up front
    counter = _Progress(progress)
    attempt = 0
    while True:  # each round quarantines one more broken episode; finished tasks are kept
        if len(failed) == len(tasks):
            _discard_output(out, existed)
            raise _no_episodes(source, failed)
        stage = Stage(tasks=[replace(t, skip=True) if t.index in failed else t for t in tasks],
                      process=capture_task, model=RobotStep)
        quarantine = [*source.quarantine, *(failed[i] for i in sorted(failed))]
        try:
            result = run_stage(stage, out, engine=engine, workers=workers,
                               resume=attempt > 0, overwrite=False, command=command, info=info,
                               quarantine=quarantine, progress=counter.attempt(attempt))
            break
        except EpisodeError as err:
            if strict:
                _discard_output(out, existed)
                raise RobotDatasetError(f"{err} (strict: no episode is skipped)") from None
            failed[err.task_index] = QuarantineEntry(path=where[err.task_index],
                                                     reason=err.reason)
            attempt += 1
    flagged = _flagged_episodes(out)
    return RobotCaptureSummary(
        out=out,
        source_format=source.source_format,
        dataset=source.name,
        episodes=len(tasks) - len(failed),
        steps=result.rows,
        flagged_episodes=flagged,
        quarantine=quarantine,
        cameras=chosen,
        annotated_camera=annotated,
        annotated_camera_reason=reason,
        fps=source.fps,
        decoder=decoder,
    )


def _no_episodes(source: RobotSource, failed: dict[int, QuarantineEntry]) -> NoEpisodesError:
    entries = [*source.quarantine, *(failed[i] for i in sorted(failed))]
    reasons = "; ".join(f"{q.path}: {q.reason}" for q in entries[:3])
    more = f" (and {len(entries) - 3} more)" if len(entries) > 3 else ""
    return NoEpisodesError(f"no readable episode in {source.root}: {reasons}{more}")


def relative(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` when inside it, for messages and quarantine entries."""
    try:
        return os.path.relpath(path, root) if path.is_relative_to(root) else str(path)
    except ValueError:
        return str(path)

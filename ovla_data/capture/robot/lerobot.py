"""LeRobot datasets, ``codebase_version`` v3.0 and v2.1, read with pyarrow and OpenCV alone.

``meta/info.json`` gives the frame rate, the path templates (``data_path``, ``video_path``) and
the features: ``video`` features are cameras stored as mp4 files (AV1 by default, H.264 too),
``image`` features are cameras stored in the data parquet (``struct<bytes, path>``), and
``observation.state`` / ``action`` are the state and action vectors. A camera's name is its
feature key without ``observation.images.`` (``observation.images.right`` -> ``right``); either
form is accepted when choosing cameras.

v3.0
    Tasks in ``meta/tasks.parquet`` (the task text is the pandas index, stored as a ``task`` or
    ``__index_level_0__`` column, or a plain ``task`` column; ``task_index`` is a column).
    Episodes in ``meta/episodes/chunk-NNN/file-NNN.parquet``: ``data/chunk_index``,
    ``data/file_index`` locate the episode's rows in a multi-episode data file, and
    ``videos/<key>/chunk_index``, ``file_index``, ``from_timestamp`` its frames in a
    multi-episode mp4: a row's frame is at ``from_timestamp + timestamp`` in that file.
v2.1
    Tasks in ``meta/tasks.jsonl``, episodes in ``meta/episodes.jsonl``, one data file
    (``data/chunk-NNN/episode_NNNNNN.parquet``) and one mp4 per camera per episode; a row's
    frame is at its ``timestamp``.

Other versions are refused (``UnsupportedDatasetError``) with the conversion to use. Episode
ids are ``episode_NNNNNN``; an object map may also use the bare episode index.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ovla_data.records import QuarantineEntry

from .common import (
    EpisodeRef,
    RawStep,
    RobotSource,
    RobotTask,
    UnsupportedDatasetError,
)
from .video import EncodedImage, encode_jpeg, read_frames_at, stored_image

SUPPORTED_VERSIONS = ("v2.1", "v3.0")
INFO_PATH = "meta/info.json"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
CAMERA_PREFIXES = ("observation.images.", "observation.")
CHUNKS_SIZE = 1000
"""LeRobot's default ``chunks_size`` (files per chunk), when ``info.json`` lacks it."""

_V21_TO_V30 = "python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id=<repo id>"


@dataclass(frozen=True)
class LeRobotInfo:
    """The parts of ``meta/info.json`` a capture needs (other keys are ignored)."""

    codebase_version: str
    fps: float
    data_path: str
    video_path: str | None
    chunks_size: int
    features: dict[str, dict]

    @classmethod
    def load(cls, root: Path) -> LeRobotInfo:
        path = root / INFO_PATH
        if not path.is_file():
            raise UnsupportedDatasetError(
                f"{root} has no {INFO_PATH}: not a LeRobot dataset, or an incomplete download "
                "(fetch the meta/ folder too)"
            )
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise UnsupportedDatasetError(f"{path} is not readable JSON: {err}") from None
        version = data.get("codebase_version")
        check_version(version, root)
        for key in ("fps", "data_path", "features"):
            if key not in data:
                raise UnsupportedDatasetError(f"{path} lacks {key!r}")
        if not isinstance(data["features"], dict):
            raise UnsupportedDatasetError(f"{path}: 'features' must be an object")
        return cls(
            codebase_version=version,
            fps=float(data["fps"]),
            data_path=data["data_path"],
            video_path=data.get("video_path"),
            chunks_size=int(data.get("chunks_size") or CHUNKS_SIZE),
            features=data["features"],
        )

    def keys_of(self, dtype: str) -> list[str]:
        return [k for k, f in self.features.items() if isinstance(f, dict) and
                f.get("dtype") == dtype]


def check_version(version: Any, root: Path) -> None:
    """Refuse any ``codebase_version`` but v2.1 and v3.0, naming the conversion to run."""
    if version in SUPPORTED_VERSIONS:
        return
    if not isinstance(version, str):
        raise UnsupportedDatasetError(
            f"{root / INFO_PATH} has no codebase_version: ovla-data reads LeRobot v2.1 and v3.0 "
            f"datasets; convert it with lerobot ({_V21_TO_V30})"
        )
    try:
        major, minor = (int(p) for p in version.lstrip("v").split(".")[:2])
    except ValueError:
        major, minor = (0, 0)
    if (major, minor) < (2, 1):
        raise UnsupportedDatasetError(
            f"{root} is a LeRobot {version} dataset; ovla-data reads v2.1 and v3.0: convert it "
            f"with lerobot (to v2.1 with a lerobot release that has "
            f"convert_dataset_v20_to_v21, then {_V21_TO_V30})"
        )
    raise UnsupportedDatasetError(
        f"{root} is a LeRobot {version} dataset; this ovla-data reads v2.1 and v3.0: update "
        "ovla-data, or convert the dataset to v3.0 with lerobot"
    )


def camera_name(key: str) -> str:
    for prefix in CAMERA_PREFIXES:
        if key.startswith(prefix) and len(key) > len(prefix):
            return key[len(prefix):]
    return key


@dataclass(frozen=True)
class LeRobotEpisode:
    """What a task needs to read one episode (picklable, small)."""

    version: str
    fps: float
    index: int
    length: int | None
    data_file: str
    # camera name -> (feature key, "video" | "image", video file or None, from_timestamp)
    cameras: tuple[tuple[str, str, str, str | None, float], ...]
    state_key: str | None
    action_key: str | None
    tasks: tuple[str, ...] = ()


# ---- metadata ------------------------------------------------------------------------------


def _read_parquet(path: Path, columns: Sequence[str] | None = None, filters=None):
    import pyarrow.parquet as pq

    return pq.read_table(path, columns=list(columns) if columns is not None else None,
                         filters=filters)


def _task_text_column(table) -> str | None:
    names = table.column_names
    if "task" in names:
        return "task"
    meta = table.schema.metadata or {}
    if b"pandas" in meta:
        index = json.loads(meta[b"pandas"]).get("index_columns", [])
        named = [c for c in index if isinstance(c, str) and c in names]
        if named:
            return named[0]
    if "__index_level_0__" in names:
        return "__index_level_0__"
    return None


def load_tasks(root: str, version: str) -> dict[int, str]:
    """``task_index -> task text`` of a dataset (read once per process while unchanged)."""
    base = Path(root)
    path = base / "meta" / ("tasks.parquet" if version == "v3.0" else "tasks.jsonl")
    if not path.is_file():
        raise UnsupportedDatasetError(f"{base} has no meta/{path.name} (LeRobot {version})")
    stat = path.stat()
    return _load_tasks(str(path), version, stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=8)
def _load_tasks(file: str, version: str, mtime_ns: int, size: int) -> dict[int, str]:
    path = Path(file)
    if version == "v3.0":
        table = _read_parquet(path)
        text = _task_text_column(table)
        if text is None or "task_index" not in table.column_names:
            raise UnsupportedDatasetError(
                f"{path} has no task text and task_index columns (found {table.column_names})"
            )
        return {int(i): str(t) for i, t in zip(table.column("task_index").to_pylist(),
                                               table.column(text).to_pylist(), strict=True)}
    tasks = {}
    for line_no, item in _jsonl(path):
        try:
            tasks[int(item["task_index"])] = str(item["task"])
        except (KeyError, TypeError, ValueError):
            raise UnsupportedDatasetError(
                f"{path}:{line_no}: expected {{\"task_index\": ..., \"task\": ...}}"
            ) from None
    return tasks


def _jsonl(path: Path) -> Iterator[tuple[int, dict]]:
    with path.open(encoding="utf-8") as f:
        for line_no, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                yield line_no, json.loads(line)
            except json.JSONDecodeError as err:
                raise UnsupportedDatasetError(f"{path}:{line_no}: not JSON: {err}") from None


def _episodes_v30(root: Path) -> list[dict]:
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise UnsupportedDatasetError(
            f"{root} has no meta/episodes/chunk-*/file-*.parquet (LeRobot v3.0 episode metadata)"
        )
    rows: list[dict] = []
    for path in files:
        names = pq.read_schema(path).names
        table = _read_parquet(path, [n for n in names if not n.startswith("stats/")])
        rows.extend(table.to_pylist())
    return rows


def _episodes_v21(root: Path) -> list[dict]:
    path = root / "meta" / "episodes.jsonl"
    if not path.is_file():
        raise UnsupportedDatasetError(f"{root} has no meta/episodes.jsonl (LeRobot v2.1)")
    return [item for _, item in _jsonl(path)]


def _episode(info: LeRobotInfo, row: dict, cameras: list[tuple[str, str, str]],
             state_key: str | None, action_key: str | None) -> LeRobotEpisode:
    index = int(row["episode_index"])
    v3 = info.codebase_version == "v3.0"
    if v3:
        data_file = info.data_path.format(chunk_index=int(row["data/chunk_index"]),
                                          file_index=int(row["data/file_index"]))
    else:
        data_file = info.data_path.format(episode_chunk=index // info.chunks_size,
                                          episode_index=index)
    entries = []
    for name, key, dtype in cameras:
        video, start = None, 0.0
        if dtype == "video":
            if info.video_path is None:
                raise UnsupportedDatasetError(f"meta/info.json has video feature {key!r} but "
                                              "no video_path")
            if v3:
                video = info.video_path.format(
                    video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
                    file_index=int(row[f"videos/{key}/file_index"]))
                start = float(row.get(f"videos/{key}/from_timestamp") or 0.0)
            else:
                video = info.video_path.format(video_key=key, episode_index=index,
                                               episode_chunk=index // info.chunks_size)
        entries.append((name, key, dtype, video, start))
    length = row.get("length")
    return LeRobotEpisode(
        version=info.codebase_version, fps=info.fps, index=index,
        length=int(length) if length is not None else None, data_file=data_file,
        cameras=tuple(entries), state_key=state_key, action_key=action_key,
        tasks=tuple(str(t) for t in (row.get("tasks") or ())),
    )


def open_dataset(path: Path) -> RobotSource:
    """Read a LeRobot dataset's metadata (no frames)."""
    root = Path(path)
    info = LeRobotInfo.load(root)
    load_tasks(str(root), info.codebase_version)  # a missing tasks file is a dataset error
    camera_keys = [k for k, f in info.features.items()
                   if isinstance(f, dict) and f.get("dtype") in ("video", "image")]
    cameras = [(camera_name(k), k, info.features[k]["dtype"]) for k in camera_keys]
    names = [c[0] for c in cameras]
    if len(set(names)) != len(names):  # short names collide: use the full keys
        cameras = [(k, k, d) for _, k, d in cameras]
    state_key = STATE_KEY if STATE_KEY in info.features else None
    action_key = ACTION_KEY if ACTION_KEY in info.features else None
    rows = _episodes_v30(root) if info.codebase_version == "v3.0" else _episodes_v21(root)
    episodes: list[EpisodeRef] = []
    quarantine: list[QuarantineEntry] = []
    for row in sorted(rows, key=lambda r: int(r.get("episode_index", -1))):
        where = f"{root}#episode_{row.get('episode_index')}"
        try:
            payload = _episode(info, row, cameras, state_key, action_key)
        except (KeyError, TypeError, ValueError) as err:
            quarantine.append(QuarantineEntry(path=where,
                                              reason=f"episode metadata lacks {err}"))
            continue
        episode_id = f"episode_{payload.index:06d}"
        episodes.append(EpisodeRef(episode_id=episode_id, where=f"{root}#{episode_id}",
                                   payload=payload, aliases=(str(payload.index),)))
    source = RobotSource(
        reader="lerobot",
        source_format=f"lerobot-{info.codebase_version}",
        root=str(root),
        name=root.resolve().name,
        fps=info.fps,
        cameras=[c[0] for c in cameras],
        episodes=episodes,
        camera_aliases={k: n for n, k, _ in cameras},
        quarantine=quarantine,
        info={"codebase_version": info.codebase_version,
              "camera_keys": {n: k for n, k, _ in cameras}},
    )
    source.sample_video = functools.partial(_sample_video, root, episodes)
    return source


def _sample_video(root: Path, episodes: list[EpisodeRef], cameras: Sequence[str]) -> str | None:
    for ep in episodes[:1]:
        for name, _, dtype, video, _ in ep.payload.cameras:
            if name in cameras and dtype == "video":
                return str(root / video)
    return None


# ---- reading one episode -----------------------------------------------------------------


def precheck(task: RobotTask) -> str | None:
    """Why the episode cannot be read, found without reading it (None when files exist)."""
    ep: LeRobotEpisode = task.payload
    root = Path(task.root)
    if not (root / ep.data_file).is_file():
        return f"data file {ep.data_file} is missing"
    for name, _, dtype, video, _ in ep.cameras:
        if name in task.cameras and dtype == "video" and not (root / video).is_file():
            return f"video file {video} (camera {name!r}) is missing"
    return None


def _image_value(value: Any, root: Path) -> bytes:
    if isinstance(value, dict):
        if value.get("bytes"):
            return value["bytes"]
        if value.get("path"):
            path = Path(value["path"])
            path = path if path.is_absolute() else root / path
            return path.read_bytes()
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    raise ValueError(f"image cell holds neither bytes nor a readable path: {value!r:.80}")


def iter_steps(task: RobotTask) -> Iterator[RawStep]:
    """The kept steps of one episode as ``RawStep``s (video frames seek when skipping)."""
    import pyarrow.parquet as pq

    ep: LeRobotEpisode = task.payload
    root = Path(task.root)
    tasks = load_tasks(task.root, ep.version)
    chosen = [c for name in task.cameras for c in ep.cameras if c[0] == name]
    path = root / ep.data_file
    available = set(pq.read_schema(path).names)
    if "timestamp" not in available:
        raise ValueError(f"{ep.data_file} has no timestamp column")
    wanted = ["timestamp", "frame_index", "task_index", ep.state_key, ep.action_key,
              *(key for _, key, dtype, _, _ in chosen if dtype == "image")]
    columns = [c for c in dict.fromkeys(wanted) if c is not None and c in available]
    missing = [key for _, key, dtype, _, _ in chosen if dtype == "image" and key not in available]
    if missing:
        raise ValueError(f"{ep.data_file} has no column {missing[0]!r}")
    filters = [("episode_index", "=", ep.index)] if "episode_index" in available else None
    table = _read_parquet(path, columns, filters).to_pydict()
    n = len(table["timestamp"])
    if n == 0:
        raise ValueError(f"{ep.data_file} holds no rows of episode {ep.index}")
    frame_index = table.get("frame_index") or list(range(n))
    order = sorted(range(n), key=lambda r: frame_index[r])
    kept = order[::task.every]
    streams = [
        _video_images(root / video, [start + float(table["timestamp"][r]) for r in kept],
                      ep.fps, task.decoder)
        if dtype == "video" else _parquet_images(table[key], kept, root)
        for _, key, dtype, video, start in chosen
    ]
    task_index = table.get("task_index")
    for r, *images in zip(kept, *streams, strict=True):
        if task_index is not None:
            index = int(task_index[r])
            if index not in tasks:
                raise ValueError(f"task_index {index} is not in the dataset's tasks")
            instruction = tasks[index]
        else:
            instruction = ep.tasks[0] if ep.tasks else ""
        yield RawStep(
            frame_index=int(frame_index[r]),
            timestamp=float(table["timestamp"][r]),
            instruction=instruction,
            state=_vector(table, ep.state_key, r),
            action=_vector(table, ep.action_key, r),
            images=images,
        )


def _video_images(path: Path, times: list[float], fps: float,
                  decoder: str) -> Iterator[EncodedImage]:
    for _, frame in read_frames_at(path, times, fps, decoder):
        yield encode_jpeg(frame)


def _parquet_images(cells: list, rows: list[int], root: Path) -> Iterator[EncodedImage]:
    for r in rows:
        yield stored_image(_image_value(cells[r], root))


def _vector(table: dict, key: str | None, row: int) -> list[float]:
    if key is None or key not in table:
        return []
    value = table[key][row]
    if value is None:
        return []
    return [float(v) for v in (value if isinstance(value, (list, tuple)) else [value])]

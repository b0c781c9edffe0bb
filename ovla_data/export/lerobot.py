"""LeRobot v3.0: the robot episodes of a mixed set as a LeRobot dataset, with the localisation
reasoning and the target box as per-frame features.

Layout (LeRobot's ``codebase_version`` v3.0, images stored in the data files, no videos)::

    meta/info.json                          features, fps, path templates, totals
    meta/tasks.parquet                      task text (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet  per episode: length, tasks, where its rows are
    meta/stats.json                         min / max / mean / std / count per feature
    data/chunk-000/file-000.parquet         one row per frame, several episodes per file

Per-frame features: ``observation.images.<camera>`` (``image``), ``observation.state``,
``action``, ``reasoning`` (``string``: the box in the grounding template, ``""`` when the target
is not visible), ``target_box`` (``float32`` x1 y1 x2 y2 pixels on ``box_camera``, zeros when not
visible), ``target_visible`` (``bool``), and LeRobot's ``timestamp``, ``frame_index``,
``episode_index``, ``index``, ``task_index``. The extra keys do not start with
``observation.``/``action`` so policies do not take them as inputs. Frames are renumbered
``0..T-1`` per episode at the dataset's fps (the median step of the source timestamps); an
episode's distinct frames are kept once, in frame order. Image-text rows have no place in a
LeRobot dataset and are skipped (counted): export them with ``qwen-vl`` or ``llamafactory``.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.export.common import (
    ExportError,
    ExportSummary,
    finish_export,
    open_mixed,
    prepare_export_dir,
)
from ovla_data.export.dexvla import _check_episode, _decode_rgb, fps_of
from ovla_data.export.episodes import index_episodes, iter_episodes
from ovla_data.shards import write_atomic

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_FPS = 30.0
IMAGE_STATS_FRAMES = 100
"""Frames per camera whose pixels the image statistics are computed from (evenly spaced)."""

ROBOT_COLUMNS = ("source", "dataset", "episode_id", "frame_index", "timestamp", "prompt",
                 "reasoning", "cameras", "images", "widths", "heights", "state", "action",
                 "box", "box_camera")


def _scalar(dtype: str) -> dict:
    return {"dtype": dtype, "shape": [1], "names": None}


def features_of(cameras: list[str], sizes: list[tuple[int, int]], state_dim: int,
                action_dim: int) -> dict[str, dict]:
    """``info.json`` features of the export."""
    features: dict[str, dict] = {}
    for camera, (width, height) in zip(cameras, sizes, strict=True):
        features[f"observation.images.{camera}"] = {
            "dtype": "image", "shape": [height, width, 3],
            "names": ["height", "width", "channels"]}
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim], "names": None}
    features["action"] = {"dtype": "float32", "shape": [action_dim], "names": None}
    features["reasoning"] = _scalar("string")
    features["target_box"] = {"dtype": "float32", "shape": [4],
                              "names": ["x1", "y1", "x2", "y2"]}
    features["target_visible"] = _scalar("bool")
    features["timestamp"] = _scalar("float32")
    for key in ("frame_index", "episode_index", "index", "task_index"):
        features[key] = _scalar("int64")
    return features


def _arrow_schema(features: dict[str, dict]):
    """The data files' Arrow schema with Hugging Face feature metadata (images decode)."""
    import pyarrow as pa

    fields, hf = [], {}
    for key, ft in features.items():
        if ft["dtype"] == "image":
            fields.append(pa.field(key, pa.struct([("bytes", pa.binary()),
                                                   ("path", pa.string())])))
            hf[key] = {"_type": "Image"}
        elif ft["shape"] == [1]:
            fields.append(pa.field(key, pa.type_for_alias(ft["dtype"])))
            hf[key] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            n = ft["shape"][0]
            fields.append(pa.field(key, pa.list_(pa.type_for_alias(ft["dtype"]), n)))
            hf[key] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": n,
                       "_type": "Sequence"}
    return pa.schema(fields, metadata={"huggingface": json.dumps({"info": {"features": hf}})})


def _tasks_table(tasks: dict[str, int]):
    """``meta/tasks.parquet`` as pandas writes a frame indexed by the task text."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    ordered = sorted(tasks.items(), key=lambda kv: kv[1])
    return pa.table({"task_index": pa.array([i for _, i in ordered], pa.int64()),
                     "task": pa.array([t for t, _ in ordered], pa.string())},
                    metadata={"pandas": json.dumps(pandas_meta)})


class _Stats:
    """Running min / max / sum / sum of squares of numeric features."""

    def __init__(self) -> None:
        self.values: dict[str, dict[str, Any]] = {}

    def add(self, key: str, array: np.ndarray) -> None:
        a = np.asarray(array, dtype=np.float64).reshape(len(array), -1)
        s = self.values.setdefault(key, {"min": np.full(a.shape[1], np.inf),
                                         "max": np.full(a.shape[1], -np.inf),
                                         "sum": np.zeros(a.shape[1]),
                                         "sq": np.zeros(a.shape[1]), "count": 0})
        if len(a):
            s["min"] = np.minimum(s["min"], a.min(axis=0))
            s["max"] = np.maximum(s["max"], a.max(axis=0))
            s["sum"] += a.sum(axis=0)
            s["sq"] += (a * a).sum(axis=0)
            s["count"] += len(a)

    def result(self) -> dict[str, dict[str, list]]:
        out = {}
        for key, s in self.values.items():
            n = max(1, s["count"])
            mean = s["sum"] / n
            std = np.sqrt(np.maximum(s["sq"] / n - mean * mean, 0.0))
            out[key] = {"min": s["min"].tolist(), "max": s["max"].tolist(),
                        "mean": mean.tolist(), "std": std.tolist(), "count": [s["count"]]}
        return out


def _image_stats(samples: list[np.ndarray]) -> dict[str, list]:
    pixels = np.stack([s.reshape(-1, 3) for s in samples]).reshape(-1, 3) / 255.0

    def shaped(v: np.ndarray) -> list:
        return v.reshape(3, 1, 1).tolist()

    return {"min": shaped(pixels.min(axis=0)), "max": shaped(pixels.max(axis=0)),
            "mean": shaped(pixels.mean(axis=0)), "std": shaped(pixels.std(axis=0)),
            "count": [len(samples)]}


def export(directory: str | Path, out: str | Path, *, overwrite: bool = False,
           budget_bytes: int | None = None, progress=None) -> ExportSummary:
    import pyarrow as pa
    import pyarrow.parquet as pq

    reader = open_mixed(directory)
    out = prepare_export_dir(out, overwrite=overwrite)
    summary = ExportSummary(format="lerobot", out=str(out), source=str(directory))
    episodes, robot_rows, image_rows = index_episodes(reader)
    summary.rows_read = robot_rows + image_rows
    if image_rows:
        summary.skip("image-text rows (LeRobot holds robot episodes)", image_rows)
    if not episodes:
        raise ExportError(f"{directory} holds no robot steps: a LeRobot export needs robot "
                          "episodes")
    options = {} if budget_bytes is None else {"budget_bytes": budget_bytes}
    tasks: dict[str, int] = {}
    fps_votes: Counter[float] = Counter()
    for episode in episodes:
        fps = fps_of([ts for ts in episode.timestamps if ts is not None])
        if fps is not None:
            fps_votes[fps] += len(episode.rows)
    fps = fps_votes.most_common(1)[0][0] if fps_votes else DEFAULT_FPS
    features = schema = writer = None
    layout: tuple | None = None
    chunk = file_index = 0
    file_bytes = 0
    episode_rows: list[dict] = []
    stats = _Stats()
    image_samples: dict[str, list[np.ndarray]] = {}
    total = summary.samples = 0
    data_files: list[str] = []
    stride = max(1, robot_rows // IMAGE_STATS_FRAMES)
    try:
        for n, (episode, rows) in enumerate(iter_episodes(reader, episodes, ROBOT_COLUMNS,
                                                          **options)):
            key = f"{episode.source}/{episode.episode_id}"
            cameras, sizes = _check_episode(key, rows)
            this = (tuple(cameras), tuple(sizes), len(rows[0]["state"]), len(rows[0]["action"]))
            if layout is None:
                layout = this
                features = features_of(cameras, sizes, this[2], this[3])
                schema = _arrow_schema(features)
            elif this != layout:
                raise ExportError(f"episode {key} has cameras, image sizes or vector sizes "
                                  f"{this} unlike the first episode's {layout}: a LeRobot "
                                  "dataset has one feature layout")
            task = rows[0]["prompt"]
            task_index = tasks.setdefault(task, len(tasks))
            t = len(rows)
            if writer is not None and file_bytes > DATA_FILES_SIZE_IN_MB * 2**20:
                writer.close()
                writer = None
                file_index += 1
                if file_index == CHUNKS_SIZE:
                    chunk, file_index = chunk + 1, 0
            if writer is None:
                rel = DATA_PATH.format(chunk_index=chunk, file_index=file_index)
                (out / rel).parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(out / rel, schema)
                data_files.append(rel)
                file_bytes = 0
            columns: dict[str, Any] = {}
            for c, camera in enumerate(cameras):
                columns[f"observation.images.{camera}"] = [
                    {"bytes": r["images"][c]["bytes"], "path": None} for r in rows]
            state = np.asarray([r["state"] for r in rows], np.float32).reshape(t, -1)
            action = np.asarray([r["action"] for r in rows], np.float32).reshape(t, -1)
            box = np.zeros((t, 4), np.float32)
            visible = np.array([r["box"] is not None for r in rows])
            for i, r in enumerate(rows):
                if r["box"] is not None:
                    box[i] = (r["box"]["x1"], r["box"]["y1"], r["box"]["x2"], r["box"]["y2"])
            columns["observation.state"] = state.tolist()
            columns["action"] = action.tolist()
            columns["reasoning"] = [r["reasoning"] or "" for r in rows]
            columns["target_box"] = box.tolist()
            columns["target_visible"] = visible.tolist()
            columns["timestamp"] = [i / fps for i in range(t)]
            columns["frame_index"] = list(range(t))
            columns["episode_index"] = [n] * t
            columns["index"] = list(range(total, total + t))
            columns["task_index"] = [task_index] * t
            writer.write_table(pa.table(columns, schema=schema))
            file_bytes += sum(len(r["images"][c]["bytes"]) for r in rows
                              for c in range(len(cameras))) + 200 * t
            for name, values in (("observation.state", state), ("action", action),
                                 ("target_box", box), ("target_visible", visible),
                                 ("timestamp", np.asarray(columns["timestamp"])),
                                 ("frame_index", np.arange(t)), ("episode_index", np.full(t, n)),
                                 ("index", np.arange(total, total + t)),
                                 ("task_index", np.full(t, task_index))):
                stats.add(name, values)
            for i in range(t):
                if (total + i) % stride:
                    continue
                for c, camera in enumerate(cameras):
                    frames = image_samples.setdefault(camera, [])
                    if len(frames) < IMAGE_STATS_FRAMES:
                        frames.append(_decode_rgb(rows[i]["images"][c]["bytes"]))
            episode_rows.append({
                "episode_index": n, "tasks": [task], "length": t,
                "data/chunk_index": chunk, "data/file_index": file_index,
                "dataset_from_index": total, "dataset_to_index": total + t,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            })
            total += t
            if progress is not None:
                progress(t)
    finally:
        if writer is not None:
            writer.close()
    assert features is not None
    if len(fps_votes) > 1:
        summary.notes.append(f"episodes have different frame rates {sorted(fps_votes)}; the "
                             f"dataset says {fps:g}")
    if not fps_votes:
        summary.notes.append(f"no timestamps: the dataset says {DEFAULT_FPS:g} fps")
    gaps = sum(e.gaps > 0 for e in episodes)
    if gaps:
        summary.notes.append(f"{gaps} episodes miss frames (the mixture subsampled them); "
                             "mix with the robot set as the anchor to keep every frame")
    episodes_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows, schema=pa.schema([
        ("episode_index", pa.int64()), ("tasks", pa.list_(pa.string())), ("length", pa.int64()),
        ("data/chunk_index", pa.int64()), ("data/file_index", pa.int64()),
        ("dataset_from_index", pa.int64()), ("dataset_to_index", pa.int64()),
        ("meta/episodes/chunk_index", pa.int64()), ("meta/episodes/file_index", pa.int64()),
    ])), episodes_path)
    pq.write_table(_tasks_table(tasks), out / "meta" / "tasks.parquet")
    all_stats = stats.result()
    for camera, frames in image_samples.items():
        all_stats[f"observation.images.{camera}"] = _image_stats(frames)
    write_atomic(out / "meta" / "stats.json", json.dumps(all_stats, indent=2) + "\n")
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": None,
        "total_episodes": len(episode_rows),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": int(fps) if float(fps).is_integer() else fps,
        "splits": {"train": f"0:{len(episode_rows)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
    }
    write_atomic(out / "meta" / "info.json", json.dumps(info, indent=4) + "\n")
    summary.samples = total
    summary.episodes = len(episode_rows)
    summary.images = total * len(layout[0]) if layout else 0
    summary.skip("repeated robot frames", robot_rows - total)
    summary.skipped = {k: v for k, v in summary.skipped.items() if v}
    summary.files = ["meta/info.json", "meta/tasks.parquet", "meta/stats.json",
                     str(episodes_path.relative_to(out)), *data_files]
    return finish_export(summary, reader)

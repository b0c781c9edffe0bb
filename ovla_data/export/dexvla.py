"""DexVLA: one HDF5 file per episode in the ACT/DexVLA layout, plus the image-text pairs as
LLaVA JSON, as DexVLA's co-training reads them (needs the ``hdf5`` extra: ``h5py``).

``OUT/episodes/episode_<n>.hdf5`` holds, for the T kept frames of one episode in frame order::

    /action                        (T, A) float32
    /observations/qpos             (T, D) float32    the step's state
    /observations/qvel             (T, D) float32    zeros (DexVLA reads it; ovla-data has none)
    /observations/images/<camera>  (T, H, W, 3) uint8 RGB, every camera of the steps
    /language_raw                  (1,) UTF-8 bytes: the instruction
    /substep_reasonings            (T,) UTF-8 bytes: the localisation reasoning of each step
                                   (the box in the grounding template; "" where the target is
                                   not visible, never a stale box)
    attrs: sim = False, compress = False, fps, and where the episode came from

DexVLA's loader reads ``language_raw[0].decode()`` and ``substep_reasonings[t].decode()`` and
appends its own "Next action:" to the reasoning, so none is added here.
``OUT/episodes.json`` maps each file to its source episode. ``OUT/llava.json`` holds the
image-text pairs (each distinct pair once: DexVLA mixes them in by its own ratio; the
mixture's weights are in ``export.json``) with images under ``OUT/images/``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ovla_data.errors import MissingDependencyError
from ovla_data.export.common import (
    ExportError,
    ExportSummary,
    ImageFiles,
    JsonListWriter,
    finish_export,
    iter_rows_of_kind,
    open_mixed,
    prepare_export_dir,
)
from ovla_data.export.episodes import index_episodes, iter_episodes
from ovla_data.export.qwen_vl import llava_record
from ovla_data.shards import write_atomic

ROBOT_COLUMNS = ("source", "dataset", "episode_id", "frame_index", "timestamp", "prompt",
                 "object", "reasoning", "cameras", "images", "widths", "heights", "state",
                 "action", "box", "box_camera", "template")


def require_h5py():
    try:
        import h5py
    except ImportError:
        raise MissingDependencyError(
            "the dexvla-hdf5 export needs h5py: pip install 'ovla-data[hdf5]'") from None
    return h5py


def _decode_rgb(data: bytes) -> np.ndarray:
    import cv2

    pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if pixels is None:
        raise ExportError("a robot frame of the mixed set cannot be decoded")
    return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)


def fps_of(timestamps: list[float]) -> float | None:
    """Frames per second from the median step between timestamps (None for one frame)."""
    steps = np.diff(np.asarray(timestamps, dtype=np.float64))
    steps = steps[steps > 0]
    if len(steps) == 0:
        return None
    fps = 1.0 / float(np.median(steps))
    return float(round(fps)) if abs(fps - round(fps)) < 1e-3 else fps


def _check_episode(key: str, rows: list[dict]) -> tuple[list[str], list[tuple[int, int]]]:
    cameras = rows[0]["cameras"]
    sizes = list(zip(rows[0]["widths"], rows[0]["heights"], strict=True))
    adim, sdim = len(rows[0]["action"]), len(rows[0]["state"])
    for row in rows:
        if row["cameras"] != cameras or list(zip(row["widths"], row["heights"],
                                                 strict=True)) != sizes:
            raise ExportError(f"episode {key}: its steps have different cameras or image sizes "
                              f"({cameras} {sizes} vs {row['cameras']} frame "
                              f"{row['frame_index']})")
        if len(row["action"]) != adim or len(row["state"]) != sdim:
            raise ExportError(f"episode {key}: frame {row['frame_index']} has another action "
                              "or state size than the episode's first frame")
    return cameras, sizes


def write_episode(h5py, path: Path, rows: list[dict], info: dict) -> None:
    """One ACT/DexVLA episode file from its rows in frame order (written, then renamed)."""
    key = f"{info['source']}/{info['episode_id']}"
    cameras, sizes = _check_episode(key, rows)
    t = len(rows)
    text = h5py.string_dtype("utf-8")
    tmp = path.with_name(f".{path.name}.tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs["sim"] = False
        f.attrs["compress"] = False
        for name, value in info.items():
            if value is not None:
                f.attrs[name] = value
        f.create_dataset("action", data=np.asarray([r["action"] for r in rows], np.float32)
                         .reshape(t, -1))
        qpos = np.asarray([r["state"] for r in rows], np.float32).reshape(t, -1)
        f.create_dataset("observations/qpos", data=qpos)
        f.create_dataset("observations/qvel", data=np.zeros_like(qpos))
        for c, (camera, (width, height)) in enumerate(zip(cameras, sizes, strict=True)):
            ds = f.create_dataset(f"observations/images/{camera}", shape=(t, height, width, 3),
                                  dtype=np.uint8, chunks=(1, height, width, 3))
            for i, row in enumerate(rows):
                pixels = _decode_rgb(row["images"][c]["bytes"])
                if pixels.shape != (height, width, 3):
                    raise ExportError(f"episode {key}: frame {row['frame_index']} camera "
                                      f"{camera} is {pixels.shape[1]}x{pixels.shape[0]}, its "
                                      f"row says {width}x{height}")
                ds[i] = pixels
        f.create_dataset("language_raw", data=np.array([rows[0]["prompt"].encode()],
                                                       dtype=object), dtype=text)
        f.create_dataset("substep_reasonings",
                         data=np.array([(r["reasoning"] or "").encode() for r in rows],
                                       dtype=object), dtype=text)
        box = np.full((t, 4), np.nan, dtype=np.float32)
        for i, row in enumerate(rows):
            if row["box"] is not None:
                b = row["box"]
                box[i] = (b["x1"], b["y1"], b["x2"], b["y2"])
        f.create_dataset("target_box", data=box)
        f.create_dataset("frame_index", data=np.asarray([r["frame_index"] for r in rows],
                                                        np.int64))
    tmp.replace(path)


def export(directory: str | Path, out: str | Path, *, overwrite: bool = False,
           budget_bytes: int | None = None, progress=None) -> ExportSummary:
    h5py = require_h5py()
    reader = open_mixed(directory)
    out = prepare_export_dir(out, overwrite=overwrite)
    summary = ExportSummary(format="dexvla-hdf5", out=str(out), source=str(directory))
    episodes, robot_rows, image_rows = index_episodes(reader)
    summary.rows_read = robot_rows + image_rows
    (out / "episodes").mkdir()
    index = []
    gaps = 0
    options = {} if budget_bytes is None else {"budget_bytes": budget_bytes}
    for n, (episode, rows) in enumerate(iter_episodes(reader, episodes, ROBOT_COLUMNS,
                                                      **options)):
        name = f"episode_{n:06d}.hdf5"
        info = {"source": episode.source, "dataset": episode.dataset,
                "episode_id": episode.episode_id, "object": rows[0]["object"],
                "template": rows[0]["template"],
                "fps": fps_of([r["timestamp"] for r in rows if r["timestamp"] is not None])}
        write_episode(h5py, out / "episodes" / name, rows, info)
        index.append({"file": f"episodes/{name}", **info, "frames": len(rows),
                      "first_frame": episode.frame_indices[0],
                      "missing_frames": episode.gaps})
        gaps += episode.gaps > 0
        summary.samples += len(rows)
        if progress is not None:
            progress(len(rows))
    summary.episodes = len(episodes)
    summary.skip("repeated robot frames", robot_rows - summary.samples)
    if gaps:
        summary.notes.append(f"{gaps} episodes miss frames (the mixture subsampled them): "
                             "DexVLA's action chunks assume consecutive steps; mix with the "
                             "robot set as the anchor to keep every frame")
    write_atomic(out / "episodes.json", json.dumps(index, indent=2) + "\n")
    images = ImageFiles(out)
    seen: set[tuple[str, str]] = set()
    with JsonListWriter(out / "llava.json") as writer:
        for sample in iter_rows_of_kind(reader, "image"):
            key = (sample["source"], sample["source_sample_id"])
            if key in seen:
                summary.skip("repeated image-text pairs")
                continue
            seen.add(key)
            writer.write(llava_record(sample, sample["prompt"], sample["answer"],
                                      images.path(sample, 0)))
    summary.images = len(images)
    summary.files = ["episodes/", "episodes.json", "llava.json"]
    summary.skipped = {k: v for k, v in summary.skipped.items() if v}
    return finish_export(summary, reader)

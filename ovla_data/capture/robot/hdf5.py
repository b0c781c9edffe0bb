"""HDF5 episodes in the ACT / DexVLA layout (needs the ``hdf5`` extra: ``h5py``).

One file per episode (``DATASET`` is a folder of ``episode_*.hdf5`` / ``*.h5`` files, or one
file), laid out as ACT's ``record_episodes.py`` writes it::

    /action                        (T, A) float
    /observations/qpos             (T, D) float   -> the step's state
    /observations/qvel             (T, D) float   (not stored)
    /observations/images/<camera>  (T, H, W, 3) uint8 RGB, or (T, N) uint8 padded JPEG bytes
    /language_raw                  the instruction (DexVLA), bytes or str, scalar or (1,)
    attrs: compress (bool), fps (optional)  /compress_len (cameras, T)

Raw RGB frames are stored as high-quality JPEG. Compressed frames (the ``compress`` attribute,
or 2-D image datasets) are stored as their JPEG/PNG bytes, cut at the image's end marker: the
zero padding ACT adds is dropped. The end marker is used rather than ``/compress_len`` because
that array's rows follow the recorder's camera order, which the file does not keep. ACT files
store no timestamps: step ``i`` is at ``i / fps`` with ``fps`` from the file's ``fps``
attribute, else ``DEFAULT_FPS`` (ACT's ``DT = 0.02``). The instruction is ``/language_raw``,
else an ``instruction`` attribute, else empty (the episode is then flagged as unparsed). The
episode id is the file's stem.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.errors import MissingDependencyError
from ovla_data.records import QuarantineEntry

from .common import EpisodeRef, RawStep, RobotSource, RobotTask, UnsupportedDatasetError
from .video import VideoError, encode_rgb, natural_key, stored_image

DEFAULT_FPS = 50.0
"""Steps per second when a file has no ``fps`` attribute (ACT records at DT = 0.02 s)."""

IMAGES_GROUP = "observations/images"
SUFFIXES = (".hdf5", ".h5")
_JPEG_EOI = b"\xff\xd9"
_PNG_END = b"IEND"


def require_h5py():
    """``h5py``, or ``MissingDependencyError`` naming the install command."""
    try:
        import h5py
    except ImportError:
        raise MissingDependencyError(
            "reading HDF5 episodes needs h5py: pip install 'ovla-data[hdf5]'"
        ) from None
    return h5py


@dataclass(frozen=True)
class Hdf5Episode:
    path: str


def episode_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    files = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES]
    return sorted(files, key=lambda p: natural_key(p.name))


def _cameras(f) -> list[str]:
    group = f.get(IMAGES_GROUP)
    if group is None:
        raise ValueError(f"no /{IMAGES_GROUP} group")
    return list(group.keys())


def _fps(f) -> float:
    fps = f.attrs.get("fps")
    try:
        return float(fps) if fps is not None and float(fps) > 0 else DEFAULT_FPS
    except (TypeError, ValueError):
        return DEFAULT_FPS


def _text(value: Any) -> str:
    if isinstance(value, np.ndarray):
        if value.size == 0:
            return ""
        value = value.reshape(-1)[0]
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode("utf-8", errors="replace")
    return str(value)


def instruction_of(f) -> str:
    if "language_raw" in f:
        return _text(f["language_raw"][()]).strip()
    for key in ("language_raw", "instruction", "language_instruction"):
        if key in f.attrs:
            return _text(f.attrs[key]).strip()
    return ""


def open_dataset(path: Path) -> RobotSource:
    """The HDF5 episodes at ``path``; cameras and frame rate are read from the first file."""
    h5py = require_h5py()
    files = episode_files(Path(path))
    if not files:
        raise UnsupportedDatasetError(f"{path} holds no HDF5 episodes (*.hdf5, *.h5)")
    cameras: list[str] | None = None
    fps = None
    quarantine: list[QuarantineEntry] = []
    episodes: list[EpisodeRef] = []
    for file in files:
        if cameras is None:
            try:
                with h5py.File(file, "r") as f:
                    cameras, fps = _cameras(f), _fps(f)
            except (OSError, ValueError) as err:
                quarantine.append(QuarantineEntry(path=str(file),
                                                  reason=f"not a readable ACT episode: {err}"))
                continue
        episodes.append(EpisodeRef(episode_id=file.stem, where=str(file),
                                   payload=Hdf5Episode(str(file))))
    root = path if path.is_dir() else path.parent
    source = RobotSource(
        reader="hdf5", source_format="hdf5", root=str(root),
        name=Path(root).resolve().name if path.is_dir() else path.stem,
        fps=fps, cameras=cameras or [], episodes=episodes, quarantine=quarantine,
        info={"layout": "act"},
    )
    return source


def _trim(data: bytes) -> bytes:
    """Encoded image bytes without ACT's zero padding."""
    if data.startswith(b"\x89PNG"):
        end = data.rfind(_PNG_END)
        return data[:end + 8] if end >= 0 else data
    end = data.rfind(_JPEG_EOI)
    return data[:end + 2] if end >= 0 else data.rstrip(b"\0")


def _image(ds, i: int, compressed: bool):
    frame = ds[i]
    if compressed:
        data = _trim(frame.tobytes())
        try:
            return stored_image(data)
        except VideoError:
            raise ValueError(f"{ds.name}[{i}] is not a JPEG or PNG image") from None
    return encode_rgb(frame)


def iter_steps(task: RobotTask) -> Iterator[RawStep]:
    """The kept steps of one HDF5 episode (frames are read by index, so ``every`` skips)."""
    h5py = require_h5py()
    path = Path(task.payload.path)
    with h5py.File(path, "r") as f:
        for name in ("action", "observations/qpos"):
            if name not in f:
                raise ValueError(f"{path.name} has no /{name}")
        action = np.asarray(f["action"][()], dtype=float)
        qpos = np.asarray(f["observations/qpos"][()], dtype=float)
        n = action.shape[0]
        if qpos.shape[0] != n:
            raise ValueError(f"{path.name}: /observations/qpos has {qpos.shape[0]} steps, "
                             f"/action {n}")
        available = _cameras(f)
        datasets = []
        compress = bool(f.attrs.get("compress", False))
        for camera in task.cameras:
            if camera not in available:
                raise ValueError(f"{path.name} has no camera {camera!r}; it has "
                                 f"{', '.join(available)}")
            ds = f[f"{IMAGES_GROUP}/{camera}"]
            compressed = compress or ds.ndim == 2
            if ds.shape[0] != n:
                raise ValueError(f"{path.name}: camera {camera!r} has {ds.shape[0]} frames, "
                                 f"/action {n} steps")
            if not compressed and (ds.ndim != 4 or ds.shape[-1] != 3):
                raise ValueError(f"{path.name}: camera {camera!r} has shape {ds.shape}, "
                                 "expected (T, H, W, 3) or (T, bytes)")
            datasets.append((ds, compressed))
        instruction = instruction_of(f)
        fps = _fps(f)
        for i in range(0, n, task.every):
            yield RawStep(
                frame_index=i,
                timestamp=i / fps,
                instruction=instruction,
                state=qpos[i].reshape(-1).tolist(),
                action=action[i].reshape(-1).tolist(),
                images=[_image(ds, i, compressed) for ds, compressed in datasets],
            )

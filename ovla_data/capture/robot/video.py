"""Video decoding for every robot format, and episodes stored as video files or frame folders.

Decoding
    ``read_frames_at(path, times, fps)`` yields one frame per wanted time. Frames are matched by
    their presentation time to the nearest wanted time within half a frame (``0.5 / fps``), so a
    float32 timestamp or a concatenated multi-episode file (LeRobot v3.0) maps to the right
    frame. When the next wanted frame is more than ``SEEK_GAP_FRAMES`` frames ahead the reader
    seeks (``CAP_PROP_POS_MSEC``) instead of decoding every frame in between. OpenCV
    (``cv2.VideoCapture``, FFmpeg backend: AV1 and H.264) decodes by default; PyAV is the
    fallback, used only when it is installed and OpenCV cannot decode the dataset's videos.

Sidecar episodes (``source_format="video"``)
    An episode is a JSON sidecar naming one video file or frame folder per camera, relative to
    the sidecar::

        {
          "instruction": "pick the red cup from the bin",   # required: the task text
          "fps": 15,                                        # required: frames per second
          "cameras": {"right": "right.mp4",                 # required: camera -> video file
                      "wrist": "wrist_frames"},             #   or folder of images
          "state": [[0.0, 0.1], ...],                       # optional: one vector per frame
          "action": [[0.2, 0.0], ...],                      # optional: one vector per frame
          "episode_id": "pick-cup-03"                       # optional
        }

    ``DATASET`` is one sidecar file, or a folder: each ``*.json`` in it and each
    ``*/episode.json`` one level down is an episode. The episode id is ``episode_id``, else the
    sidecar's stem (the folder's name for ``episode.json``). A frame folder holds one image per
    frame, in natural name order (``2.png`` before ``10.png``); JPEG and PNG files are stored as
    they are, other image files are decoded and stored as JPEG. Frame ``i`` is at ``i / fps``
    seconds; a video file's own frame rate must agree with ``fps`` (within 1%). The episode has
    as many steps as ``state``/``action`` have entries, else as many frames as its cameras
    (which must then agree). Every episode must have the cameras chosen for the run.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ovla_data.errors import OvlaError
from ovla_data.records import QuarantineEntry

from .common import EpisodeRef, RawStep, RobotSource, UnsupportedDatasetError, relative

JPEG_QUALITY = 95
"""Quality of the JPEG a decoded video frame or raw array is stored as (with 4:4:4 chroma, so
colour edges are not subsampled a second time)."""

SEEK_GAP_FRAMES = 24
"""Seek instead of decoding forward when the next wanted frame is further ahead than this."""

FPS_TOLERANCE = 0.01
"""How far (relative) a video's own frame rate may be from the declared one."""

STORED_AS_IS = (".jpg", ".jpeg", ".png")
IMAGE_SUFFIXES = (*STORED_AS_IS, ".bmp", ".tif", ".tiff", ".webp")
SIDECAR_NAME = "episode.json"
DECODERS = ("opencv", "pyav")

_JPEG_SOI = b"\xff\xd8"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class VideoError(OvlaError):
    """A video that cannot be opened or decoded, or lacks a wanted frame."""


# ---- encoded images ----------------------------------------------------------------------


@dataclass(frozen=True)
class EncodedImage:
    """JPEG or PNG bytes and the image's size in pixels."""

    data: bytes
    width: int
    height: int


def encode_jpeg(bgr: Any) -> EncodedImage:
    """A decoded BGR frame (H, W, 3 uint8) as a high-quality JPEG."""
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY,
              cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    ok, buf = cv2.imencode(".jpg", bgr, params)
    if not ok:
        raise VideoError(f"cannot encode a {bgr.shape} frame as JPEG")
    return EncodedImage(buf.tobytes(), int(bgr.shape[1]), int(bgr.shape[0]))


def encode_rgb(rgb: Any) -> EncodedImage:
    """A raw RGB array (H, W, 3 uint8) as a high-quality JPEG."""
    return encode_jpeg(rgb[:, :, ::-1])


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height = int.from_bytes(data[i + 5:i + 7], "big")
            width = int.from_bytes(data[i + 7:i + 9], "big")
            return (width, height) if width and height else None
        i += 2 + length
    return None


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) of JPEG or PNG bytes, read from the header (decoding as a fallback)."""
    size = None
    if data.startswith(_PNG_MAGIC) and len(data) >= 24:
        size = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    elif data.startswith(_JPEG_SOI):
        size = _jpeg_size(data)
    if size is None:
        import cv2
        import numpy as np

        pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if pixels is None:
            raise VideoError("bytes are not a decodable image")
        size = int(pixels.shape[1]), int(pixels.shape[0])
    return size


def stored_image(data: bytes) -> EncodedImage:
    """Image bytes from a source: JPEG and PNG kept as they are, anything else as JPEG."""
    if data.startswith(_JPEG_SOI) or data.startswith(_PNG_MAGIC):
        width, height = image_size(data)
        return EncodedImage(bytes(data), width, height)
    import cv2
    import numpy as np

    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if pixels is None:
        raise VideoError("bytes are not a decodable image")
    return encode_jpeg(pixels)


# ---- decoders ------------------------------------------------------------------------------


class _OpenCvReader:
    """``cv2.VideoCapture`` with times in seconds from the stream's start."""

    name = "opencv"

    def __init__(self, path: Path) -> None:
        import cv2

        self._cv2 = cv2
        self.path = path
        self._cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        if not self._cap.isOpened():
            raise VideoError(
                f"OpenCV cannot open {path} (truncated or not a video; if the file plays, this "
                "OpenCV lacks its codec: pip install av to decode with PyAV)"
            )

    def fps(self) -> float:
        return float(self._cap.get(self._cv2.CAP_PROP_FPS) or 0.0)

    def frame_count(self) -> int:
        return int(self._cap.get(self._cv2.CAP_PROP_FRAME_COUNT) or 0)

    def seek(self, seconds: float) -> None:
        self._cap.set(self._cv2.CAP_PROP_POS_MSEC, max(0.0, seconds) * 1000.0)

    def read(self) -> tuple[float, Any] | None:
        ok, frame = self._cap.read()
        if not ok or frame is None:
            return None
        return self._cap.get(self._cv2.CAP_PROP_POS_MSEC) / 1000.0, frame

    def close(self) -> None:
        self._cap.release()


class _PyAvReader:
    """PyAV's decoder with the same interface (times from the stream's start)."""

    name = "pyav"

    def __init__(self, path: Path) -> None:
        import av

        self._av = av
        self.path = path
        try:
            self._container = av.open(str(path))
            self._stream = self._container.streams.video[0]
        except (av.error.FFmpegError, IndexError, OSError) as err:
            raise VideoError(f"PyAV cannot open {path}: {err}") from None
        self._base = float(self._stream.time_base)
        self._start = self._stream.start_time or 0
        self._frames = self._container.decode(self._stream)

    def fps(self) -> float:
        rate = self._stream.average_rate or self._stream.guessed_rate
        return float(rate) if rate else 0.0

    def frame_count(self) -> int:
        return int(self._stream.frames or 0)

    def seek(self, seconds: float) -> None:
        offset = int(max(0.0, seconds) / self._base) + self._start
        self._container.seek(offset, stream=self._stream, backward=True)
        self._frames = self._container.decode(self._stream)

    def read(self) -> tuple[float, Any] | None:
        try:
            frame = next(self._frames)
        except StopIteration:
            return None
        except self._av.error.FFmpegError:
            return None
        return (frame.pts - self._start) * self._base, frame.to_ndarray(format="bgr24")

    def close(self) -> None:
        self._container.close()


def open_reader(path: str | Path, decoder: str = "opencv") -> _OpenCvReader | _PyAvReader:
    """A frame reader for ``path`` using ``decoder`` (``opencv`` or ``pyav``)."""
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"video file {path} is missing")
    if decoder == "pyav":
        return _PyAvReader(path)
    if decoder != "opencv":
        raise VideoError(f"unknown decoder {decoder!r}; known: {', '.join(DECODERS)}")
    return _OpenCvReader(path)


def _pyav_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("av") is not None


def _reads_a_frame(path: Path, decoder: str) -> bool:
    try:
        reader = open_reader(path, decoder)
    except VideoError:
        return False
    try:
        return reader.read() is not None
    finally:
        reader.close()


def choose_decoder(sample: str | Path | None) -> str:
    """``opencv`` if OpenCV decodes ``sample`` (a video of the dataset), else ``pyav`` when
    PyAV is installed and decodes it; ``opencv`` when neither does (the file may be broken:
    its episode is then quarantined with the reason)."""
    if sample is None or not Path(sample).is_file() or _reads_a_frame(Path(sample), "opencv"):
        return "opencv"
    if _pyav_installed() and _reads_a_frame(Path(sample), "pyav"):
        return "pyav"
    return "opencv"


def read_frames_at(
    path: str | Path, times: Sequence[float], fps: float, decoder: str = "opencv"
) -> Iterator[tuple[float, Any]]:
    """One decoded BGR frame per time in ``times`` (seconds from the stream's start, ascending).

    A frame matches a time when its presentation time lies within half a frame (``0.5 / fps``)
    of it: with a constant frame rate that is the nearest frame. Raises ``VideoError`` when the
    video ends first (truncated) or has no frame near a wanted time.

    Examples:
        >>> for t, bgr in read_frames_at("right.mp4", [0.0, 0.5, 1.0], fps=30): ...
    """
    if fps <= 0:
        raise VideoError(f"{path}: frame rate must be positive, got {fps}")
    tolerance = 0.5 / fps + 1e-6
    gap = SEEK_GAP_FRAMES / fps
    reader = open_reader(path, decoder)
    try:
        position: float | None = None  # time of the frame read last
        last: tuple[float, Any] | None = None
        previous = float("-inf")
        for t in times:
            if t < previous:
                raise VideoError(f"{path}: wanted times must ascend ({t} after {previous})")
            previous = t
            if last is not None and abs(last[0] - t) <= tolerance:
                yield t, last[1]
                continue
            far = t > gap if position is None else t - position > gap
            seeked = retried = False
            if far:
                reader.seek(t - tolerance)
                seeked = True
            while True:
                got = reader.read()
                if got is None:
                    after = "" if position is None else f" after the frame at {position:.3f}s"
                    raise VideoError(f"{path}: no frame at {t:.3f}s, the video ends{after} "
                                     "(truncated?)")
                position, last = got[0], got
                if position < t - tolerance:
                    continue
                if position <= t + tolerance:
                    yield t, got[1]
                    break
                if seeked and not retried:  # the seek overshot: start earlier
                    reader.seek(t - 1.0 - gap)
                    retried = True
                    continue
                raise VideoError(
                    f"{path}: no frame within {tolerance * 1000:.1f} ms of {t:.3f}s (the next "
                    f"is at {position:.3f}s)"
                )
    finally:
        reader.close()


# ---- sidecar episodes --------------------------------------------------------------------


class Sidecar(BaseModel):
    """The JSON sidecar of one video or frame-folder episode (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")

    instruction: str
    fps: float = Field(gt=0)
    cameras: dict[str, str] = Field(min_length=1)
    state: list[list[float]] | None = None
    action: list[list[float]] | None = None
    episode_id: str | None = None


@dataclass(frozen=True)
class SidecarEpisode:
    """What a task needs to read one sidecar episode (picklable)."""

    sidecar: str


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers by value: ``frame_2`` before ``frame_10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def find_sidecars(path: Path) -> list[Path]:
    """The sidecar files of ``path``: itself when a file, else ``*.json`` and
    ``*/episode.json``."""
    if path.is_file():
        return [path]
    found = [p for p in path.glob("*.json") if p.is_file()]
    found += [p for p in path.glob(f"*/{SIDECAR_NAME}") if p.is_file()]
    return sorted(found, key=lambda p: natural_key(str(p.relative_to(path))))


def load_sidecar(path: Path) -> Sidecar:
    """Parse and check one sidecar; every problem is a ``VideoError`` naming the file."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise VideoError(f"{path}: not a readable JSON sidecar: {err}") from None
    try:
        return Sidecar.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "sidecar"
        raise VideoError(f"{path}: {where}: {first['msg']}") from None


def sidecar_episode_id(path: Path, sidecar: Sidecar) -> str:
    if sidecar.episode_id:
        return sidecar.episode_id
    return path.parent.name if path.name == SIDECAR_NAME else path.stem


def frame_files(folder: Path) -> list[Path]:
    """The image files of a frame folder, in natural name order."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda p: natural_key(p.name))


def _read_image_file(path: Path) -> EncodedImage:
    try:
        data = path.read_bytes()
    except OSError as err:
        raise VideoError(f"cannot read frame {path}: {err}") from None
    try:
        if path.suffix.lower() in STORED_AS_IS:
            width, height = image_size(data)
            return EncodedImage(data, width, height)
        return stored_image(data)
    except VideoError:
        raise VideoError(f"frame {path} is not a readable image") from None


@dataclass
class _Camera:
    name: str
    path: Path
    frames: list[Path] | None  # a frame folder's files; None for a video file
    count: int


def _open_camera(name: str, path: Path, fps: float, decoder: str) -> _Camera:
    if path.is_dir():
        files = frame_files(path)
        return _Camera(name, path, files, len(files))
    reader = open_reader(path, decoder)
    try:
        own = reader.fps()
        if own and abs(own - fps) > FPS_TOLERANCE * fps:
            raise VideoError(f"{path} runs at {own:g} fps but the sidecar says {fps:g}")
        return _Camera(name, path, None, reader.frame_count())
    finally:
        reader.close()


def _camera_images(cam: _Camera, indices: list[int], fps: float,
                   decoder: str) -> Iterator[EncodedImage]:
    if cam.frames is not None:
        for i in indices:
            yield _read_image_file(cam.frames[i])
        return
    times = [i / fps for i in indices]
    for _, frame in read_frames_at(cam.path, times, fps, decoder):
        yield encode_jpeg(frame)


def _episode_length(path: Path, sidecar: Sidecar, opened: list[_Camera]) -> int:
    vectors = [v for v in (sidecar.state, sidecar.action) if v is not None]
    if len({len(v) for v in vectors}) > 1:
        raise VideoError(f"{path}: state has {len(sidecar.state or [])} entries but action has "
                         f"{len(sidecar.action or [])}")
    if vectors:
        n = len(vectors[0])
    else:
        counts = {cam.count for cam in opened}
        if len(counts) > 1:
            raise VideoError(f"{path}: cameras have different frame counts ("
                             + ", ".join(f"{c.name} {c.count}" for c in opened) + ")")
        n = counts.pop()
    if n <= 0:
        raise VideoError(f"{path}: the episode has no frames")
    for cam in opened:
        if cam.frames is not None and cam.count < n:
            raise VideoError(f"{cam.path} holds {cam.count} frames, the episode has {n}")
    return n


def _camera_paths(path: Path, sidecar: Sidecar, cameras: Sequence[str]) -> list[Path]:
    missing = [c for c in cameras if c not in sidecar.cameras]
    if missing:
        raise VideoError(
            f"{path} has no camera {missing[0]!r}; it has {', '.join(sorted(sidecar.cameras))}"
        )
    paths = [path.parent / sidecar.cameras[c] for c in cameras]
    for camera, where in zip(cameras, paths, strict=True):
        if not where.exists():
            raise VideoError(f"camera {camera!r}: {where} is missing")
    return paths


# ---- the reader interface (see common.py) ------------------------------------------------


def open_dataset(path: Path):
    """The sidecar episodes at ``path`` (a sidecar file or a folder of them)."""
    sidecars = find_sidecars(path)
    if not sidecars:
        raise UnsupportedDatasetError(
            f"{path} holds no sidecar episodes (*.json or */{SIDECAR_NAME}); see "
            "ovla_data.capture.robot.video for the format"
        )
    root = path.parent if path.is_file() else path
    episodes: list = []
    quarantine: list[QuarantineEntry] = []
    first: Sidecar | None = None
    rates = set()
    seen: dict[str, Path] = {}
    for sidecar_path in sidecars:
        try:
            sidecar = load_sidecar(sidecar_path)
        except VideoError as err:
            quarantine.append(QuarantineEntry(path=str(sidecar_path), reason=str(err)))
            continue
        episode_id = sidecar_episode_id(sidecar_path, sidecar)
        if episode_id in seen:
            raise UnsupportedDatasetError(
                f"{sidecar_path} and {seen[episode_id]} are both episode {episode_id!r}: give "
                "one of them another episode_id"
            )
        seen[episode_id] = sidecar_path
        first = first or sidecar
        rates.add(sidecar.fps)
        episodes.append(EpisodeRef(episode_id=episode_id, where=str(sidecar_path),
                                   payload=SidecarEpisode(str(sidecar_path))))
    return RobotSource(
        reader="video",
        source_format="video",
        root=str(root),
        name=root.name if path.is_dir() else path.stem,
        fps=rates.pop() if len(rates) == 1 else None,
        cameras=list(first.cameras) if first else [],
        episodes=episodes,
        quarantine=quarantine,
        info={"sidecars": [relative(Path(e.where), root) for e in episodes]},
        sample_video=lambda cams: _sample_video(episodes, cams),
    )


def _sample_video(episodes: list, cameras: Sequence[str]) -> str | None:
    for ep in episodes[:1]:
        path = Path(ep.payload.sidecar)
        sidecar = load_sidecar(path)
        for camera in cameras:
            where = path.parent / sidecar.cameras.get(camera, "")
            if camera in sidecar.cameras and where.is_file():
                return str(where)
    return None


def precheck(task) -> str | None:
    """Why the task's episode cannot be read, found without decoding (None when it looks fine)."""
    path = Path(task.payload.sidecar)
    try:
        _camera_paths(path, load_sidecar(path), task.cameras)
    except VideoError as err:
        return str(err)
    return None


def iter_steps(task):
    """The kept steps of one sidecar episode as ``RawStep``s."""
    path = Path(task.payload.sidecar)
    sidecar = load_sidecar(path)
    paths = _camera_paths(path, sidecar, task.cameras)
    opened = [_open_camera(c, p, sidecar.fps, task.decoder)
              for c, p in zip(task.cameras, paths, strict=True)]
    n = _episode_length(path, sidecar, opened)
    indices = list(range(0, n, task.every))
    streams = [_camera_images(cam, indices, sidecar.fps, task.decoder) for cam in opened]
    for i, *images in zip(indices, *streams, strict=True):
        yield RawStep(
            frame_index=i,
            timestamp=i / sidecar.fps,
            instruction=sidecar.instruction,
            state=list(sidecar.state[i]) if sidecar.state is not None else [],
            action=list(sidecar.action[i]) if sidecar.action is not None else [],
            images=images,
        )

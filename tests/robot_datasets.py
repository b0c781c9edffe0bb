"""Builders of tiny real robot datasets on disk: LeRobot v3.0 / v2.1 with real AV1 and H.264
mp4 files (written with PyAV), ACT HDF5 episodes, and sidecar video / frame-folder episodes.

Every frame is distinctive (a per-frame background colour and a moving square, different per
camera), so a test can check that a stored frame is the source frame it claims to be. Builders
return a ``Built`` record with the source frames, by (episode id, camera), as RGB arrays.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FPS = 10
SIZE = (64, 48)  # width, height
AV1_CODECS = ("libsvtav1", "libaom-av1")
H264_CODECS = ("libx264", "h264")

TASKS = ("pick the red cup from the bin", "move to the banana", "wave hello")
"""Instructions of the built episodes: two parse, the third names no object (flagged)."""


@dataclass
class Built:
    root: Path
    frames: dict[tuple[str, str], list[np.ndarray]] = field(default_factory=dict)
    instructions: dict[str, str] = field(default_factory=dict)
    lengths: dict[str, int] = field(default_factory=dict)
    videos: dict[tuple[str, str], Path] = field(default_factory=dict)


def make_frames(n: int, seed: int, size: tuple[int, int] = SIZE) -> list[np.ndarray]:
    """``n`` RGB frames: background colour changes every frame, a white square moves."""
    width, height = size
    frames = []
    for i in range(n):
        k = i + 17 * seed
        frame = np.empty((height, width, 3), np.uint8)
        frame[:] = ((53 * k + 40) % 200 + 20, (97 * k + 90) % 200 + 20, (31 * k + 150) % 200 + 20)
        x = 2 + (3 * i) % (width - 18)
        y = 4 + (2 * i + 5 * seed) % (height - 18)
        frame[y:y + 14, x:x + 14] = 255
        frame[y + 4:y + 10, x + 4:x + 10] = (10, 10, 10)
        frames.append(frame)
    return frames


def pick_codec(kind: str) -> str:
    """An encoder of PyAV's bundled FFmpeg for ``av1`` or ``h264``."""
    import av

    choices = AV1_CODECS if kind == "av1" else H264_CODECS
    for name in choices:
        if name in av.codecs_available:
            try:
                av.codec.Codec(name, "w")
                return name
            except (av.error.FFmpegError, ValueError):
                continue
    raise RuntimeError(f"PyAV has no {kind} encoder among {choices}")


def encode_video(path: Path, frames: list[np.ndarray], kind: str, fps: int = FPS,
                 faststart: bool = False) -> Path:
    """Write RGB ``frames`` as an mp4 at high quality with a short GOP (cheap seeks)."""
    import av

    codec = pick_codec(kind)
    options = {"crf": "20", "preset": "8", "g": "4"} if kind == "av1" else \
        {"crf": "16", "g": "5", "preset": "veryfast"}
    path.parent.mkdir(parents=True, exist_ok=True)
    container_options = {"movflags": "faststart"} if faststart else {}
    with av.open(str(path), "w", options=container_options) as container:
        stream = container.add_stream(codec, rate=fps)
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = "yuv420p"
        stream.options = options
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def encode_png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    return buf.tobytes()


def encode_jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def _features(cameras: dict[str, str], state_dim: int, action_dim: int) -> dict:
    width, height = SIZE
    features = {}
    for name, dtype in cameras.items():
        features[f"observation.images.{name}"] = {
            "dtype": dtype, "shape": [height, width, 3], "names": ["height", "width", "channels"],
        }
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim], "names": None}
    features["action"] = {"dtype": "float32", "shape": [action_dim], "names": None}
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"),
                       ("episode_index", "int64"), ("index", "int64"), ("task_index", "int64")):
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def _state(episode: int, i: int, dim: int) -> list[float]:
    return [episode + i / 100 + d / 1000 for d in range(dim)]


def _data_table(rows: list[dict], image_keys: list[str]):
    import pyarrow as pa

    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    fields = [
        ("observation.state", pa.list_(pa.float32())),
        ("action", pa.list_(pa.float32())),
        ("timestamp", pa.float32()),
        ("frame_index", pa.int64()),
        ("episode_index", pa.int64()),
        ("index", pa.int64()),
        ("task_index", pa.int64()),
        *((key, image_type) for key in image_keys),
    ]
    schema = pa.schema(fields)
    return pa.Table.from_pylist(rows, schema=schema)


def build_lerobot(
    root: Path,
    version: str = "v3.0",
    *,
    lengths: tuple[int, ...] = (14, 12, 10),
    codec: str = "av1",
    videos: tuple[str, ...] = ("left", "right"),
    images: tuple[str, ...] = (),
    tasks_column: str | None = "task",
    episodes_per_file: int = 2,
) -> Built:
    """A LeRobot ``version`` dataset (v3.0 or v2.1) with mp4 ``videos`` cameras and parquet
    ``images`` cameras (PNG bytes). In v3.0, ``episodes_per_file`` episodes share a data file
    and each camera's mp4 (the rest go to file-001, so file indices are exercised);
    ``tasks_column`` is the name of tasks.parquet's pandas index (None: unnamed)."""
    import pandas as pd
    import pyarrow.parquet as pq

    built = Built(root=root)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    cameras = {**{c: "video" for c in videos}, **{c: "image" for c in images}}
    v3 = version == "v3.0"
    info = {
        "codebase_version": version,
        "robot_type": "test_arm",
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": len(TASKS),
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": ("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet" if v3 else
                      "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"),
        "video_path": ("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
                       if v3 else
                       "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"),
        "features": _features(cameras, state_dim=3, action_dim=2),
        "future_key_from_a_newer_lerobot": True,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    if v3:
        index = pd.Index(list(TASKS), name=tasks_column)
        pd.DataFrame({"task_index": range(len(TASKS))}, index=index).to_parquet(
            root / "meta" / "tasks.parquet")
    else:
        with open(root / "meta" / "tasks.jsonl", "w") as f:
            for i, task in enumerate(TASKS):
                f.write(json.dumps({"task_index": i, "task": task}) + "\n")

    files: dict[int, list[int]] = {}
    for ep in range(len(lengths)):
        files.setdefault(min(ep // episodes_per_file, 1) if v3 else ep, []).append(ep)
    episode_rows = []
    global_index = 0
    for file_index, members in files.items():
        data_rows = []
        cam_frames: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
        for ep in members:
            n = lengths[ep]
            episode_id = f"episode_{ep:06d}"
            built.instructions[episode_id] = TASKS[ep % len(TASKS)]
            built.lengths[episode_id] = n
            row = {"episode_index": ep, "tasks": [TASKS[ep % len(TASKS)]], "length": n,
                   "data/chunk_index": 0, "data/file_index": file_index,
                   "dataset_from_index": global_index, "dataset_to_index": global_index + n,
                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                   "stats/action/mean": [0.0, 0.0]}
            for c_index, camera in enumerate(cameras):
                frames = make_frames(n, seed=10 * ep + c_index + 1)
                built.frames[(episode_id, camera)] = frames
                if cameras[camera] == "video":
                    key = f"observation.images.{camera}"
                    start = len(cam_frames[camera]) / FPS
                    row.update({f"videos/{key}/chunk_index": 0,
                                f"videos/{key}/file_index": file_index,
                                f"videos/{key}/from_timestamp": start,
                                f"videos/{key}/to_timestamp": start + n / FPS})
                cam_frames[camera].extend(frames)
            for i in range(n):
                item = {"observation.state": _state(ep, i, 3), "action": _state(ep, -i, 2),
                        "timestamp": i / FPS, "frame_index": i, "episode_index": ep,
                        "index": global_index + i, "task_index": ep % len(TASKS)}
                for camera in images:
                    item[f"observation.images.{camera}"] = {
                        "bytes": encode_png(built.frames[(episode_id, camera)][i]),
                        "path": f"frame_{i:06d}.png"}
                data_rows.append(item)
            global_index += n
            episode_rows.append(row)
        if v3:
            data_file = root / info["data_path"].format(chunk_index=0, file_index=file_index)
        else:
            data_file = root / info["data_path"].format(episode_chunk=0,
                                                        episode_index=members[0])
        data_file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_data_table(data_rows, [f"observation.images.{c}" for c in images]),
                       data_file)
        for camera in videos:
            key = f"observation.images.{camera}"
            if v3:
                path = root / info["video_path"].format(video_key=key, chunk_index=0,
                                                        file_index=file_index)
            else:
                path = root / info["video_path"].format(video_key=key, episode_chunk=0,
                                                        episode_index=members[0])
            encode_video(path, cam_frames[camera], codec)
            for ep in members:
                built.videos[(f"episode_{ep:06d}", camera)] = path
    if v3:
        path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(episode_rows).to_parquet(path, index=False)
    else:
        with open(root / "meta" / "episodes.jsonl", "w") as f:
            for row in episode_rows:
                f.write(json.dumps({"episode_index": row["episode_index"],
                                    "tasks": row["tasks"], "length": row["length"]}) + "\n")
    return built


def build_hdf5(root: Path, *, lengths: tuple[int, ...] = (12, 10), compress: bool = False,
               cameras: tuple[str, ...] = ("cam_high", "cam_right_wrist"),
               language: bool = True) -> Built:
    """ACT-layout ``episode_<i>.hdf5`` files; ``compress`` stores padded JPEG bytes as ACT's
    recorder does (with ``compress_len``), else raw (T, H, W, 3) RGB."""
    import h5py

    built = Built(root=root)
    root.mkdir(parents=True, exist_ok=True)
    for ep, n in enumerate(lengths):
        episode_id = f"episode_{ep}"
        instruction = TASKS[ep % len(TASKS)]
        built.instructions[episode_id] = instruction
        built.lengths[episode_id] = n
        with h5py.File(root / f"{episode_id}.hdf5", "w") as f:
            f.attrs["sim"] = False
            f.attrs["compress"] = compress
            obs = f.create_group("observations")
            group = obs.create_group("images")
            encoded_lengths = []
            for c_index, camera in enumerate(cameras):
                frames = make_frames(n, seed=10 * ep + c_index + 1)
                built.frames[(episode_id, camera)] = frames
                if compress:
                    blobs = [encode_jpeg(fr) for fr in frames]
                    encoded_lengths.append([len(b) for b in blobs])
                    padded = np.zeros((n, max(len(b) for b in blobs) + 37), np.uint8)
                    for i, blob in enumerate(blobs):
                        padded[i, :len(blob)] = np.frombuffer(blob, np.uint8)
                    group.create_dataset(camera, data=padded, chunks=(1, padded.shape[1]))
                else:
                    group.create_dataset(camera, data=np.stack(frames),
                                         chunks=(1, *frames[0].shape))
            obs.create_dataset("qpos", data=np.array([_state(ep, i, 4) for i in range(n)]))
            obs.create_dataset("qvel", data=np.zeros((n, 4)))
            f.create_dataset("action", data=np.array([_state(ep, -i, 4) for i in range(n)]))
            if compress:
                f.create_dataset("compress_len", data=np.array(encoded_lengths, float))
            if language:
                f.create_dataset("language_raw", data=[instruction.encode()])
    return built


def build_sidecar(root: Path, *, n: int = 12, fps: int = FPS, episode: str = "pick-cup",
                  instruction: str = TASKS[0], kinds: dict[str, str] | None = None,
                  state: bool = True, frame_suffix: str = ".png") -> Built:
    """One sidecar episode ``root/<episode>/episode.json``: ``kinds`` maps camera ->
    ``video`` (H.264 mp4) or ``frames`` (a folder of ``frame_suffix`` images)."""
    import cv2

    kinds = kinds or {"right": "video", "wrist": "frames"}
    built = Built(root=root)
    folder = root / episode
    folder.mkdir(parents=True, exist_ok=True)
    cameras = {}
    for c_index, (camera, kind) in enumerate(kinds.items()):
        frames = make_frames(n, seed=c_index + 3)
        built.frames[(episode, camera)] = frames
        if kind == "video":
            path = encode_video(folder / f"{camera}.mp4", frames, "h264", fps=fps)
            built.videos[(episode, camera)] = path
            cameras[camera] = path.name
        else:
            frame_dir = folder / f"{camera}_frames"
            frame_dir.mkdir(exist_ok=True)
            for i, frame in enumerate(frames):  # unpadded names: natural order matters
                cv2.imwrite(str(frame_dir / f"{i}{frame_suffix}"), frame[:, :, ::-1])
            cameras[camera] = frame_dir.name
    sidecar = {"instruction": instruction, "fps": fps, "cameras": cameras}
    if state:
        sidecar["state"] = [_state(0, i, 3) for i in range(n)]
        sidecar["action"] = [_state(0, -i, 2) for i in range(n)]
    (folder / "episode.json").write_text(json.dumps(sidecar))
    built.instructions[episode] = instruction
    built.lengths[episode] = n
    return built


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def decode_rgb(data: bytes) -> np.ndarray:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert bgr is not None, "stored bytes are not an image"
    return bgr[:, :, ::-1]


def truncate(path: Path, keep: float = 0.6) -> None:
    """Cut a file to ``keep`` of its bytes (a crashed recorder, an interrupted copy)."""
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])


def read_rows(out: Path) -> list[dict]:
    from ovla_data.shards import ShardReader

    return list(ShardReader(out).iter_rows())


def check_frames(rows: list[dict], built: Built, min_psnr: float) -> float:
    """Every stored frame matches its source frame with PSNR above ``min_psnr`` and better than
    the source frames just before and after it (the right frame at the right time); returns
    the lowest PSNR seen."""
    worst = float("inf")
    for row in rows:
        i = row["frame_index"]
        for camera, image, width, height in zip(row["cameras"], row["images"], row["widths"],
                                                row["heights"], strict=True):
            source = built.frames[(row["episode_id"], camera)]
            got = decode_rgb(image["bytes"])
            assert got.shape == (height, width, 3) == source[i].shape
            score = psnr(got, source[i])
            assert score > min_psnr, (row["episode_id"], camera, i, score)
            for j in (i - 1, i + 1):
                if 0 <= j < len(source):
                    assert psnr(got, source[j]) < score - 3, (row["episode_id"], camera, i, j)
            worst = min(worst, score)
    return worst


def check_hf_images(out: Path, cameras: int) -> None:
    """The shard set loads in Hugging Face ``datasets`` with images decoded as PIL lists."""
    import datasets

    ds = datasets.load_dataset("parquet", data_files=str(out / "*.parquet"), split="train")
    first = ds[0]
    assert len(first["images"]) == cameras
    assert all(hasattr(im, "size") for im in first["images"])  # PIL images
    assert first["images"][0].size == (first["widths"][0], first["heights"][0])

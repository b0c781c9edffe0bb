"""Benchmark ``capture_phone`` against a bare OpenCV loop over the same photos, same run.

Makes N phone-like JPEGs (default 40 at 3024x4032, textured with sensor noise, every third one
stored landscape with EXIF orientation 6 as phones do) in a temporary folder, then measures
photos per second on one core and on all cores of:

- the bare loop: read, ``cv2.imdecode`` (which applies the EXIF orientation), ``INTER_AREA``
  resize to ``--max-side``, ``cv2.imencode`` JPEG 95, nothing stored;
- the same bare loop decoding at libjpeg's reduced scale (``IMREAD_REDUCED_COLOR_*``), the
  trick ``capture_phone`` uses, so its ratio shows what the rest of the work costs;
- ``capture_phone``: header probe, sha256 id, decode, orient, resize, encode, quality checks,
  dedup and near-duplicate checks, Parquet shard writing and the manifest.

The goal is a ratio of at least 0.8 against the bare loop per core. Run:

    python benchmarks/capture_phone.py [--photos 40] [--size 3024x4032] [--max-side 1024]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import multiprocessing  # noqa: E402
import shutil  # noqa: E402
import struct  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from ovla_data.capture.phone import capture_phone  # noqa: E402


def _exif_orientation_segment(orientation: int) -> bytes:
    """An APP1 Exif segment holding only the Orientation tag (little-endian TIFF)."""
    tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1)
    tiff += struct.pack("<HHIHH", 274, 3, 1, orientation, 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def make_photos(folder: Path, count: int, width: int, height: int, seed: int = 0) -> int:
    """Write ``count`` JPEGs under ``folder/object/``; returns how many carry orientation 6."""
    import cv2

    rng = np.random.default_rng(seed)
    coarse = rng.integers(30, 225, (height // 48 + 2, width // 48 + 2, 3), dtype=np.uint8)
    base = cv2.resize(coarse, (width + 96, height + 96), interpolation=cv2.INTER_CUBIC)
    for _ in range(12):  # some hard edges: a sharp photo has them
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.rectangle(base, (x, y), (x + width // 8, y + height // 10), color, -1)
    out = folder / "object"
    out.mkdir(parents=True, exist_ok=True)
    rotated = 0
    for i in range(count):
        dx, dy = int(rng.integers(0, 96)), int(rng.integers(0, 96))
        photo = base[dy:dy + height, dx:dx + width].copy()
        noise = rng.integers(0, 12, photo.shape, dtype=np.uint8)
        photo = cv2.add(cv2.subtract(photo, 6), noise)
        if i % 3 == 0:  # a portrait photo stored landscape, as the sensor reads it
            photo = cv2.rotate(photo, cv2.ROTATE_90_COUNTERCLOCKWISE)
        ok, buf = cv2.imencode(".jpg", photo, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        data = buf.tobytes()
        if i % 3 == 0:
            data = data[:2] + _exif_orientation_segment(6) + data[2:]
            rotated += 1
        (out / f"IMG_{i:04d}.jpg").write_bytes(data)
    return rotated


def _bare_one(args: tuple[str, int, int]) -> int:
    """One photo; ``longest`` > 0: decode reduced (the loop is told the photos' size)."""
    import cv2

    path, max_side, longest = args
    data = np.frombuffer(Path(path).read_bytes(), np.uint8)
    flags = cv2.IMREAD_COLOR
    if longest:
        for factor, reduced_flag in ((8, cv2.IMREAD_REDUCED_COLOR_8),
                                     (4, cv2.IMREAD_REDUCED_COLOR_4),
                                     (2, cv2.IMREAD_REDUCED_COLOR_2)):
            if longest // factor >= max_side:
                flags = reduced_flag
                break
    image = cv2.imdecode(data, flags)
    h, w = image.shape[:2]
    scale = max_side / max(h, w)
    if scale < 1:
        image = cv2.resize(image, (round(w * scale), round(h * scale)),
                           interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return len(buf)


def _init_bare() -> None:
    import cv2

    cv2.setNumThreads(1)


def bare_loop(files: list[str], max_side: int, longest: int, workers: int) -> float:
    tasks = [(f, max_side, longest) for f in files]
    start = time.perf_counter()
    if workers == 1:
        for task in tasks:
            _bare_one(task)
    else:
        ctx = multiprocessing.get_context("fork")  # the cheapest start: nothing to import
        with ctx.Pool(workers, initializer=_init_bare) as pool:
            for _ in pool.imap(_bare_one, tasks, chunksize=1):
                pass
    return time.perf_counter() - start


def ours(photos: Path, out: Path, max_side: int, workers: int) -> float:
    start = time.perf_counter()
    summary = capture_phone(photos, out, max_side=max_side, workers=workers, overwrite=True,
                            command="benchmark")
    elapsed = time.perf_counter() - start
    assert summary.rows == len(list(photos.rglob("*.jpg"))), summary
    return elapsed


def main() -> None:
    import cv2

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=40)
    parser.add_argument("--size", default="3024x4032", help="WIDTHxHEIGHT of the photos.")
    parser.add_argument("--max-side", type=int, default=1024)
    parser.add_argument("--repeat", type=int, default=2, help="Best of N runs each.")
    parser.add_argument("--workers", type=int, default=None, help="All cores (default: all).")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    longest = max(width, height)
    cores = sorted(os.sched_getaffinity(0))
    workers = args.workers or len(cores)
    tmp = Path(tempfile.mkdtemp(prefix="ovla-bench-phone-"))
    try:
        photos = tmp / "photos"
        start = time.perf_counter()
        rotated = make_photos(photos, args.photos, width, height)
        files = sorted(str(p) for p in photos.rglob("*.jpg"))
        size_mb = sum(Path(f).stat().st_size for f in files) / 2**20
        print(f"{len(files)} JPEGs {width}x{height} ({size_mb:.0f} MiB, {rotated} with EXIF "
              f"orientation 6) made in {time.perf_counter() - start:.1f} s; "
              f"--max-side {args.max_side}; best of {args.repeat}")

        def cpu() -> float:
            t = os.times()
            return t.user + t.system

        def measure(fn) -> tuple[float, float]:
            wall, used = time.perf_counter(), cpu()
            fn()
            return time.perf_counter() - wall, cpu() - used

        kinds = ("full", "reduced", "ours")
        results: dict[str, dict[str, tuple[float, float]]] = {}
        for label, n in (("1 core", 1), (f"{workers} workers", workers)):
            os.sched_setaffinity(0, {cores[0]} if n == 1 else set(cores))
            cv2.setNumThreads(1)
            runs = {
                "full": lambda n=n: bare_loop(files, args.max_side, 0, n),
                "reduced": lambda n=n: bare_loop(files, args.max_side, longest, n),
                "ours": lambda n=n: ours(photos, tmp / "out", args.max_side, n),
            }
            for k in kinds:  # warm up: imports, the forkserver, the page cache
                runs[k]()
            best = {k: (float("inf"), float("inf")) for k in kinds}
            for _ in range(args.repeat):  # interleaved, so a busy moment hits all three
                for k in kinds:
                    wall, used = measure(runs[k])
                    best[k] = (min(best[k][0], wall), min(best[k][1], used))
            results[label] = {k: (len(files) / w, len(files) / max(c, 0.01))
                              for k, (w, c) in best.items()}
        os.sched_setaffinity(0, set(cores))
        labels = list(results)
        one = labels[0]
        names = {"full": "bare loop (full decode)", "reduced": "bare loop (reduced decode)",
                 "ours": "capture_phone"}
        print(f"\n{'photos/second':<36}{'1 core, CPU':>14}" + "".join(f"{c:>14}" for c in labels))
        for k in kinds:
            print(f"{names[k]:<36}{results[one][k][1]:>14.2f}"
                  + "".join(f"{results[c][k][0]:>14.2f}" for c in labels))
        for base in ("full", "reduced"):
            print(f"{'ratio capture_phone / ' + base:<36}"
                  f"{results[one]['ours'][1] / results[one][base][1]:>13.2f}x"
                  + "".join(f"{results[c]['ours'][0] / results[c][base][0]:>13.2f}x"
                            for c in labels))
        scale = results[labels[1]]["ours"][0] / results[one]["ours"][0]
        print(f"\n'1 core, CPU' counts photos per CPU-second of this process (robust to a busy "
              f"machine); the other columns are wall-clock. capture_phone scales {scale:.2f}x "
              f"from 1 core to {workers} workers ({len(cores)} cores). Goal: >= 0.80x the bare "
              "loop per core.")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

"""Phone photos of new objects into an image shard set (``ovla-data capture phone``).

``PHOTOS`` is searched recursively; extensions are matched case-insensitively (jpg, jpeg, png,
webp, bmp, tif, tiff, and heic/heif with the optional ``pillow-heif``); hidden files and
folders are skipped, other files are counted as ignored. Without ``object_name`` the first
sub-folder under ``PHOTOS`` names the object (``photos/brown toy cat/day1/IMG_1.jpg`` is a
``brown toy cat``), NFC-normalised and checked with ``check_object_name``; a file directly in
``PHOTOS`` has no object and is quarantined (``no-object``), as are the files of a folder whose
name is refused (``bad-object-name``).

Every photo is normalised by ``images.normalise_image`` (orientation, 8-bit RGB, ``max_side``;
original bytes kept when nothing changed, else JPEG 95) and measured by the quality checks in
a process pool; results come back in sorted path order whatever the worker count, through a
bounded window (memory stays at a few images per worker), and a single ``CaptureSink`` in this
process stores exact duplicates once, flags near-duplicates of earlier stored photos of the
same object, drops flagged rows if asked and streams the rest to the shard writer.

``sample_id`` is ``make_sample_id("phone", object, original file bytes, "<w>x<h>")`` with the
stored size: the same photo of the same object is the same sample in every run (and an exact
copy of it is a duplicate), the JPEG encoder's settings and version never change an id, and a
different ``max_side`` (whose pixel boxes would not fit) gives a different id.
"""

from __future__ import annotations

import multiprocessing
import os
import unicodedata
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any

from ovla_data.capture.images import (
    DEFAULT_MAX_PIXELS,
    HEIF_EXTENSIONS,
    IMAGE_EXTENSIONS,
    JPEG_QUALITY,
    CaptureError,
    CaptureSink,
    CaptureSummary,
    ImageProblem,
    QualityThresholds,
    extension_format,
    measure_quality,
    normalise_image,
    opencv_in_this_process,
    probe_image,
    quality_flags,
)
from ovla_data.errors import InvalidObjectNameError
from ovla_data.records import CapturedImage, Image, make_sample_id
from ovla_data.templates import check_object_name

__all__ = ["PhotoFile", "PhotoScan", "capture_phone", "find_photos"]

PHOTO_EXTENSIONS = IMAGE_EXTENSIONS | HEIF_EXTENSIONS
_STORED_SUFFIX = {"jpeg": (".jpg", ".jpeg"), "png": (".png",)}


@dataclass(frozen=True)
class PhotoFile:
    """One photo to ingest: its path, its path relative to PHOTOS (posix) and its object.

    ``object`` is None when the file has none; ``problem`` then says why (the quarantine
    reason).
    """

    path: Path
    relative: str
    object: str | None
    problem: str | None = None


@dataclass(frozen=True)
class PhotoScan:
    """The photos found under a folder, in sorted relative-path order, and what was ignored."""

    files: list[PhotoFile]
    ignored: int


def _folder_object(name: str) -> tuple[str | None, str | None]:
    try:
        return check_object_name(unicodedata.normalize("NFC", name)), None
    except InvalidObjectNameError as err:
        return None, f"bad-object-name: folder {name!r}: {err}"


def find_photos(photos_dir: str | Path, object_name: str | None = None) -> PhotoScan:
    """List the photos under ``photos_dir`` with their objects (see the module docstring)."""
    root = Path(photos_dir)
    if not root.exists():
        raise CaptureError(f"{root}: no such folder of photos")
    if not root.is_dir():
        raise CaptureError(f"{root} is a file: PHOTOS must be a folder of photos")
    if object_name is not None:
        object_name = check_object_name(unicodedata.normalize("NFC", object_name))
    found: list[tuple[str, Path]] = []
    ignored = 0
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        for name in filenames:
            if name.startswith("."):
                continue
            path = Path(dirpath) / name
            if path.suffix.lower() not in PHOTO_EXTENSIONS:
                ignored += 1
                continue
            found.append((path.relative_to(root).as_posix(), path))
    found.sort(key=lambda item: item[0])
    folders: dict[str, tuple[str | None, str | None]] = {}
    files = []
    for relative, path in found:
        if object_name is not None:
            files.append(PhotoFile(path, relative, object_name))
            continue
        parts = relative.split("/")
        if len(parts) == 1:
            files.append(PhotoFile(path, relative, None, (
                "no-object: the file is directly in PHOTOS; without --object each sub-folder "
                "of PHOTOS names an object (PHOTOS/<object>/...)")))
            continue
        if parts[0] not in folders:
            folders[parts[0]] = _folder_object(parts[0])
        obj, problem = folders[parts[0]]
        files.append(PhotoFile(path, relative, obj, problem))
    return PhotoScan(files, ignored)


@dataclass(frozen=True)
class _Options:
    max_side: int | None
    max_pixels: int
    quality: int
    thresholds: QualityThresholds


def _stored_path(relative: str, fmt: str) -> str:
    path = Path(relative)
    if path.suffix.lower() in _STORED_SUFFIX[fmt]:
        return relative
    return path.with_suffix(_STORED_SUFFIX[fmt][0]).as_posix()


def _process(task: tuple[str, str, str], options: _Options) -> tuple:
    """One photo: ``("ok", row, phash)`` or ``("bad", code, detail)`` (picklable either way)."""
    path, relative, obj = task
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as err:
        return ("bad", "unreadable", err.strerror or str(err))
    try:
        header = probe_image(data)
        image = normalise_image(data, max_side=options.max_side, max_pixels=options.max_pixels,
                                quality=options.quality, header=header)
    except ImageProblem as problem:
        return ("bad", problem.code, problem.detail)
    metrics = measure_quality(image.pixels, original_size=image.original_size,
                              analysis_side=options.thresholds.analysis_side)
    flags = quality_flags(metrics, options.thresholds)
    named = extension_format(relative)
    if named is not None and named != header.format:
        flags.append(f"extension_mismatch:{header.format}")
    row = CapturedImage(
        sample_id=make_sample_id("phone", obj, data, f"{image.width}x{image.height}"),
        object=obj,
        source="phone",
        image=Image(bytes=image.data, path=_stored_path(relative, image.format)),
        width=image.width,
        height=image.height,
        original_path=relative,
        quality_flags=flags,
    )
    return ("ok", row, metrics.phash)


_WORKER_OPTIONS: _Options | None = None


def _init_worker(options: _Options) -> None:
    import cv2

    global _WORKER_OPTIONS
    _WORKER_OPTIONS = options
    cv2.setNumThreads(1)  # one process per core already
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


def _process_in_worker(task: tuple[str, str, str]) -> tuple:
    assert _WORKER_OPTIONS is not None
    return _process(task, _WORKER_OPTIONS)


def _pool_context():
    methods = multiprocessing.get_all_start_methods()
    # forkserver: workers fork from a clean server (no threads of ours, no rich refresh thread)
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    if ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(["ovla_data.capture.phone", "numpy", "cv2"])
    return ctx


def ordered_map(
    fn: Callable[[Any], Any],
    tasks: Iterable[Any],
    *,
    workers: int,
    initializer: Callable[..., None],
    initargs: tuple,
    window: int | None = None,
) -> Iterator[Any]:
    """``map(fn, tasks)`` over a process pool, results in task order, at most ``window`` in
    flight (``pool.imap`` would queue every result a slow consumer has not taken yet)."""
    from concurrent.futures import ProcessPoolExecutor

    window = window or workers * 4
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(),
                               initializer=initializer, initargs=initargs)
    try:
        it = iter(tasks)
        pending = deque(pool.submit(fn, task) for task in islice(it, window))
        while pending:
            result = pending.popleft().result()
            for task in islice(it, 1):
                pending.append(pool.submit(fn, task))
            yield result
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _run_tasks(tasks: list[tuple[str, str, str]], options: _Options, workers: int
               ) -> Iterator[tuple]:
    if workers <= 1 or len(tasks) <= 1:
        with opencv_in_this_process():
            for task in tasks:
                yield _process(task, options)
        return
    yield from ordered_map(_process_in_worker, tasks, workers=min(workers, len(tasks)),
                           initializer=_init_worker, initargs=(options,))


def capture_phone(
    photos_dir: str | Path,
    out_dir: str | Path,
    *,
    object_name: str | None = None,
    max_side: int | None = None,
    drop_flagged: bool = False,
    strict: bool = False,
    workers: int | None = None,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    command: str | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    thresholds: QualityThresholds | None = None,
    quality: int = JPEG_QUALITY,
) -> CaptureSummary:
    """Ingest a folder of phone photos into a ``CapturedImage`` shard set at ``out_dir``.

    Bad files (empty, not an image, truncated, corrupt, over ``max_pixels``, HEIC without
    ``pillow-heif``, no or refused object name) are quarantined in the manifest and the run
    goes on; with ``strict`` the first one is a ``CaptureError`` and nothing is written. A run
    that stores no row is a ``CaptureError`` too (no shard set is written), never an empty
    success. ``workers`` defaults to one per core (1 runs in this process); ``progress`` is
    called with 1 after each photo.

    Examples:
        >>> summary = capture_phone("photos", "data/phone", max_side=1024)  # doctest: +SKIP
        >>> summary.rows, summary.objects["pikachu"].kept  # doctest: +SKIP
        (41, 21)
    """
    if max_side is not None and max_side < 1:
        raise CaptureError(f"max_side must be at least 1, got {max_side}")
    if max_pixels < 1:
        raise CaptureError(f"max_pixels must be at least 1, got {max_pixels}")
    thresholds = thresholds or QualityThresholds()
    scan = find_photos(photos_dir, object_name)
    if not scan.files:
        kinds = ", ".join(sorted(e.lstrip(".") for e in PHOTO_EXTENSIONS))
        raise CaptureError(f"no photos ({kinds}) under {photos_dir}"
                           + (f"; {scan.ignored} other files ignored" if scan.ignored else ""))
    options = _Options(max_side=max_side, max_pixels=max_pixels, quality=quality,
                       thresholds=thresholds)
    info = {"capture": "phone", "photos_dir": str(Path(photos_dir).resolve()),
            "max_side": max_side, "max_pixels": max_pixels, "jpeg_quality": quality,
            "drop_flagged": drop_flagged}
    workers = _default_workers() if workers is None else max(1, workers)
    with CaptureSink(out_dir, thresholds=thresholds, drop_flagged=drop_flagged, strict=strict,
                     overwrite=overwrite, command=command, info=info) as sink:
        sink.ignored = scan.ignored
        for photo in scan.files:  # files without an object are not worth a worker
            if photo.object is None:
                sink.reject(photo.relative, photo.problem or "no-object")
                if progress is not None:
                    progress(1)
        good = [p for p in scan.files if p.object is not None]
        tasks = [(str(p.path), p.relative, p.object) for p in good]
        for photo, result in zip(good, _run_tasks(tasks, options, workers), strict=True):
            if result[0] == "ok":
                sink.offer(result[1], result[2])
            else:
                sink.reject(photo.relative, ImageProblem(result[1], result[2]), photo.object)
            if progress is not None:
                progress(1)
        loose = sum(1 for p in scan.files if p.object is None and p.problem
                    and p.problem.startswith("no-object"))
        if loose:
            sink.notes.append(f"{loose} files directly in PHOTOS were quarantined: put them in "
                              "a sub-folder named after their object, or pass --object")
        return sink.finish()

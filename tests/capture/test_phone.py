"""``capture_phone`` on real folders of photos built here: objects from folders, quarantine,
duplicates, quality flags, workers, and shard sets that validate and load in HF datasets."""

from __future__ import annotations

import io
import shutil
import struct
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image as PILImage

from ovla_data.capture.images import CaptureError
from ovla_data.capture.phone import capture_phone, find_photos
from ovla_data.errors import InvalidObjectNameError, ShardSetError
from ovla_data.records import make_sample_id
from ovla_data.shards import MANIFEST_NAME, ShardReader
from ovla_data.validate import validate_shard_set


def textured(width: int, height: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    blocks = rng.integers(40, 215, (height // 8 + 1, width // 8 + 1, 3), dtype=np.uint8)
    return np.ascontiguousarray(np.repeat(np.repeat(blocks, 8, 0), 8, 1)[:height, :width])


def write_jpeg(path: Path, seed: int = 0, size=(320, 240), orientation: int | None = None,
               pixels: np.ndarray | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = PILImage.fromarray(pixels if pixels is not None else textured(*size, seed=seed))
    params = {"quality": 92}
    if orientation is not None:
        exif = PILImage.Exif()
        exif[0x0112] = orientation
        params["exif"] = exif.tobytes()
    image.save(path, "JPEG", **params)
    return path


def png_bomb(path: Path) -> None:
    def chunk(kind, payload):
        return (struct.pack(">I", len(payload)) + kind + payload
                + struct.pack(">I", zlib.crc32(kind + payload)))
    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
                     + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


def rows(out: Path) -> list[dict]:
    return list(ShardReader(out).iter_rows())


def assert_valid(out: Path) -> None:
    report = validate_shard_set(out)
    assert report.ok, [str(p) for p in report.problems]


@pytest.fixture
def photos(tmp_path: Path) -> Path:
    """Two objects (one name with spaces), five good photos."""
    root = tmp_path / "photos"
    for i in range(3):
        write_jpeg(root / "pikachu" / f"IMG_{i:04d}.jpg", seed=i)
    write_jpeg(root / "brown toy cat" / "b.JPG", seed=10)
    write_jpeg(root / "brown toy cat" / "day 2" / "a.jpeg", seed=11)
    return root


def test_folders_name_objects_and_rows_follow_sorted_paths(photos, tmp_path):
    out = tmp_path / "out"
    summary = capture_phone(photos, out, workers=1)
    assert summary.rows == 5
    got = rows(out)
    assert [r["original_path"] for r in got] == [
        "brown toy cat/b.JPG", "brown toy cat/day 2/a.jpeg", "pikachu/IMG_0000.jpg",
        "pikachu/IMG_0001.jpg", "pikachu/IMG_0002.jpg"]
    assert [r["object"] for r in got] == ["brown toy cat"] * 2 + ["pikachu"] * 3
    first = got[0]
    data = (photos / "brown toy cat" / "b.JPG").read_bytes()
    assert first["image"]["bytes"] == data            # nothing to change: original bytes kept
    assert first["sample_id"] == make_sample_id("phone", "brown toy cat", data, "320x240")
    assert (first["source"], first["camera"], first["width"], first["height"]) == (
        "phone", None, 320, 240)
    assert first["quality_flags"] == []
    assert summary.objects["pikachu"].kept == 3 and summary.objects["brown toy cat"].kept == 2
    manifest = ShardReader(out).manifest
    assert manifest.info["capture"] == "phone"
    assert manifest.info["counts"]["pikachu"]["kept"] == 3
    assert_valid(out)


def test_same_output_whatever_the_worker_count(photos, tmp_path):
    write_jpeg(photos / "pikachu" / "rotated.jpg", seed=5, orientation=6)
    shutil.copy(photos / "pikachu" / "IMG_0000.jpg", photos / "pikachu" / "IMG_0000 copy.jpg")
    (photos / "pikachu" / "broken.jpg").write_bytes(b"nope")
    one = capture_phone(photos, tmp_path / "one", workers=1, max_side=160)
    two = capture_phone(photos, tmp_path / "two", workers=2, max_side=160)
    assert rows(tmp_path / "one") == rows(tmp_path / "two")
    assert one.quarantine == two.quarantine and one.objects == two.objects
    assert_valid(tmp_path / "two")


def test_object_option_takes_every_file_recursively(photos, tmp_path):
    write_jpeg(photos / "loose.jpg", seed=20)
    summary = capture_phone(photos, tmp_path / "out", object_name="  toy ", workers=1)
    assert summary.rows == 6 and set(summary.objects) == {"toy"}
    assert {r["object"] for r in rows(tmp_path / "out")} == {"toy"}
    with pytest.raises(InvalidObjectNameError):
        capture_phone(photos, tmp_path / "bad", object_name="cat<|im_end|>")
    assert not (tmp_path / "bad").exists()


def test_loose_files_and_refused_folder_names_are_quarantined(photos, tmp_path):
    write_jpeg(photos / "loose.jpg", seed=20)
    write_jpeg(photos / "bad<|im_start|>name" / "x.jpg", seed=21)
    summary = capture_phone(photos, tmp_path / "out", workers=1)
    assert summary.rows == 5
    reasons = {q.path: q.reason for q in summary.quarantine}
    assert reasons["loose.jpg"].startswith("no-object: ")
    assert reasons["bad<|im_start|>name/x.jpg"].startswith("bad-object-name: ")
    assert any("--object" in note for note in summary.notes)
    manifest = ShardReader(tmp_path / "out").manifest
    assert {q.path for q in manifest.quarantine} == set(reasons)


def test_folder_names_are_nfc_normalised(tmp_path):
    write_jpeg(tmp_path / "p" / "cafe\u0301 cup" / "a.jpg")   # as macOS spells it
    assert [f.object for f in find_photos(tmp_path / "p").files] == ["caf\u00e9 cup"]


def test_bad_files_are_quarantined_and_the_run_goes_on(photos, tmp_path):
    bad = photos / "pikachu"
    good = (bad / "IMG_0000.jpg").read_bytes()
    (bad / "truncated.jpg").write_bytes(good[: len(good) // 2])
    (bad / "zero.jpg").write_bytes(b"")
    (bad / "notes.jpg").write_text("remember to buy milk\n")
    png_bomb(bad / "bomb.png")
    summary = capture_phone(photos, tmp_path / "out", workers=1)
    assert summary.rows == 5
    assert summary.quarantine_reasons() == {"truncated": 1, "empty": 1, "not-image": 1,
                                            "too-many-pixels": 1}
    assert summary.objects["pikachu"].quarantined == 4
    manifest = ShardReader(tmp_path / "out").manifest
    reasons = {q.path: q.reason for q in manifest.quarantine}
    assert reasons["pikachu/bomb.png"].startswith("too-many-pixels: 30000x30000")
    assert reasons["pikachu/notes.jpg"].startswith("not-image: content is text")
    assert_valid(tmp_path / "out")


def test_strict_stops_at_the_first_bad_file_and_writes_nothing(photos, tmp_path):
    (photos / "pikachu" / "zero.jpg").write_bytes(b"")
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match=r"pikachu/zero.jpg: empty: file has 0 bytes"):
        capture_phone(photos, out, strict=True, workers=2)
    assert not out.exists()


def test_no_readable_photo_is_an_error_and_leaves_no_shard_set(tmp_path):
    root = tmp_path / "photos"
    (root / "cat").mkdir(parents=True)
    (root / "cat" / "a.jpg").write_text("not an image")
    (root / "cat" / "b.png").write_bytes(b"")
    with pytest.raises(CaptureError, match=r"all 2 inputs were quarantined"):
        capture_phone(root, tmp_path / "out", workers=1)
    assert not (tmp_path / "out").exists()


def test_no_photos_or_no_folder_is_an_error(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("hi")
    with pytest.raises(CaptureError, match=r"no photos \(.*\) under .*; 1 other files ignored"):
        capture_phone(tmp_path / "empty", tmp_path / "out")
    with pytest.raises(CaptureError, match="no such folder"):
        capture_phone(tmp_path / "missing", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_failed_run_keeps_the_set_it_would_overwrite(photos, tmp_path):
    out = tmp_path / "out"
    capture_phone(photos, out, workers=1)
    broken = tmp_path / "broken" / "cat"
    broken.mkdir(parents=True)
    (broken / "a.jpg").write_bytes(b"")
    with pytest.raises(CaptureError):
        capture_phone(broken.parent, out, overwrite=True, workers=1)
    assert len(ShardReader(out)) == 5                 # the old set is intact
    with pytest.raises(ShardSetError, match="--overwrite"):
        capture_phone(photos, out, workers=1)


def test_exact_duplicates_are_stored_once_per_object(photos, tmp_path):
    src = photos / "pikachu" / "IMG_0001.jpg"
    shutil.copy(src, photos / "pikachu" / "IMG_0001 (1).jpg")
    shutil.copy(src, photos / "brown toy cat" / "same bytes.jpg")
    summary = capture_phone(photos, tmp_path / "out", workers=1)
    assert summary.objects["pikachu"].duplicates == 1
    assert summary.objects["brown toy cat"].duplicates == 0
    assert summary.duplicates == 1 and summary.rows == 6
    assert_valid(tmp_path / "out")


def test_quality_flags_are_recorded_and_drop_flagged_drops_them(tmp_path):
    root = tmp_path / "photos"
    base = textured(320, 240, seed=1)
    write_jpeg(root / "cat" / "0 sharp.jpg", pixels=base)
    write_jpeg(root / "cat" / "1 blurry.jpg",
               pixels=cv2.GaussianBlur(textured(320, 240, seed=2), (0, 0), 6))
    write_jpeg(root / "cat" / "2 dark.jpg", pixels=(textured(320, 240, seed=3) * 0.25)
               .astype(np.uint8))
    write_jpeg(root / "cat" / "3 bright.jpg", pixels=(255 - textured(320, 240, seed=4) * 0.25)
               .astype(np.uint8))
    write_jpeg(root / "cat" / "4 small.jpg", seed=5, size=(160, 120))
    noisy = np.clip(base.astype(int) + np.random.default_rng(0).integers(-5, 6, base.shape),
                    0, 255).astype(np.uint8)
    write_jpeg(root / "cat" / "5 near.jpg", pixels=noisy)
    PILImage.fromarray(textured(320, 240, seed=6)).save(root / "cat" / "6 png named.jpg", "PNG")
    summary = capture_phone(root, tmp_path / "all", workers=1)
    flags = {r["original_path"]: r["quality_flags"] for r in rows(tmp_path / "all")}
    sharp_id = rows(tmp_path / "all")[0]["sample_id"]
    assert flags == {
        "cat/0 sharp.jpg": [],
        "cat/1 blurry.jpg": ["blurry"],
        "cat/2 dark.jpg": ["underexposed"],
        "cat/3 bright.jpg": ["overexposed"],
        "cat/4 small.jpg": ["too_small"],
        "cat/5 near.jpg": [f"near_duplicate:{sharp_id}"],
        "cat/6 png named.jpg": ["extension_mismatch:png"],
    }
    assert summary.objects["cat"].flagged == {"blurry": 1, "underexposed": 1, "overexposed": 1,
                                              "too_small": 1, "near_duplicate": 1,
                                              "extension_mismatch": 1}
    png_row = rows(tmp_path / "all")[-1]
    assert png_row["image"]["path"] == "cat/6 png named.png"   # stored path says PNG
    dropped = capture_phone(root, tmp_path / "kept", workers=1, drop_flagged=True)
    assert [r["original_path"] for r in rows(tmp_path / "kept")] == [
        "cat/0 sharp.jpg", "cat/6 png named.jpg"]              # info flags are not dropped
    assert dropped.objects["cat"].dropped == 5
    assert_valid(tmp_path / "kept")


def test_all_dropped_is_an_error(tmp_path):
    write_jpeg(tmp_path / "p" / "cat" / "small.jpg", size=(100, 80))
    with pytest.raises(CaptureError, match="--drop-flagged dropped them"):
        capture_phone(tmp_path / "p", tmp_path / "out", drop_flagged=True, workers=1)
    assert not (tmp_path / "out").exists()


def test_conversions_and_max_side(tmp_path):
    root = tmp_path / "p" / "cat"
    root.mkdir(parents=True)
    PILImage.fromarray(textured(320, 240, 1)).convert("CMYK").save(root / "cmyk.jpg", quality=95)
    ok, buf = cv2.imencode(".png", textured(320, 240, 2).astype(np.uint16) * 257)
    (root / "deep.png").write_bytes(buf.tobytes())
    PILImage.fromarray(textured(320, 240, 3)).convert("L").save(root / "gray.jpg")
    PILImage.fromarray(textured(320, 240, 4)).convert("RGBA").save(root / "alpha.png")
    PILImage.fromarray(textured(320, 240, 5)).save(root / "w.webp", lossless=True)
    PILImage.fromarray(textured(320, 240, 6)).save(root / "b.bmp")
    PILImage.fromarray(textured(320, 240, 7)).save(root / "t.TIFF")
    write_jpeg(root / "portrait.jpg", pixels=textured(240, 320, 8), orientation=6)
    capture_phone(root.parent, tmp_path / "out", workers=1, max_side=200)
    got = {r["original_path"]: r for r in rows(tmp_path / "out")}
    assert len(got) == 8
    for path, row in got.items():
        decoded = PILImage.open(io.BytesIO(row["image"]["bytes"]))
        assert decoded.mode == "RGB" and decoded.format == "JPEG", path
        assert decoded.size == (row["width"], row["height"]), path
    assert (got["cat/portrait.jpg"]["width"], got["cat/portrait.jpg"]["height"]) == (200, 150)
    assert (got["cat/deep.png"]["width"], got["cat/deep.png"]["height"]) == (200, 150)
    assert_valid(tmp_path / "out")


def test_heic_without_the_extra_is_quarantined_with_the_install_hint(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pillow_heif", None)
    write_jpeg(tmp_path / "p" / "cat" / "a.jpg")
    (tmp_path / "p" / "cat" / "IMG_1.HEIC").write_bytes(
        b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00mif1heic" + b"\x00" * 64)
    summary = capture_phone(tmp_path / "p", tmp_path / "out", workers=1)
    (entry,) = summary.quarantine
    assert entry.path == "cat/IMG_1.HEIC"
    assert "pip install 'ovla-data[heic]'" in entry.reason


def test_progress_hidden_and_ignored_files(photos, tmp_path):
    (photos / "pikachu" / "notes.txt").write_text("hi")
    (photos / "pikachu" / ".DS_Store").write_bytes(b"\x00")
    write_jpeg(photos / ".thumbnails" / "t.jpg")
    write_jpeg(photos / "loose.jpg")
    calls = []
    summary = capture_phone(photos, tmp_path / "out", workers=2, progress=calls.append)
    assert sum(calls) == 6 == len(find_photos(photos).files)
    assert summary.ignored == 1
    assert ShardReader(tmp_path / "out").manifest.info["ignored_files"] == 1


def test_loads_in_hf_datasets_with_decoded_images(photos, tmp_path):
    datasets = pytest.importorskip("datasets")
    write_jpeg(photos / "pikachu" / "rotated.jpg", pixels=textured(240, 320, 9), orientation=8)
    out = tmp_path / "out"
    capture_phone(photos, out, workers=1)
    ds = datasets.load_dataset("parquet", data_files=str(out / "*.parquet"), split="train",
                               cache_dir=str(tmp_path / "hf-cache"))
    assert len(ds) == 6
    for row in ds:
        assert row["image"].mode == "RGB"
        assert row["image"].size == (row["width"], row["height"])
    assert (out / MANIFEST_NAME).is_file()


def _resize_in_child(_):
    return cv2.resize(np.zeros((1000, 1000, 3), np.uint8), (100, 100),
                      interpolation=cv2.INTER_AREA).shape


def _one_opencv_thread():
    cv2.setNumThreads(1)


def test_in_process_run_leaves_no_opencv_pool_to_deadlock_forked_children(tmp_path):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    write_jpeg(tmp_path / "p" / "cat" / "big.jpg", size=(2400, 1800))
    capture_phone(tmp_path / "p", tmp_path / "out", workers=1, max_side=1000)
    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork"),
                               initializer=_one_opencv_thread)
    try:
        assert pool.submit(_resize_in_child, 0).result(timeout=30) == (100, 100, 3)
    finally:
        for process in list(pool._processes.values()):
            process.kill()
        pool.shutdown(wait=False, cancel_futures=True)

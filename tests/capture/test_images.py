"""Image normalisation and quality checks on real files built here (every EXIF orientation,
CMYK, 16-bit, gray, alpha, palette, broken files, bombs)."""

from __future__ import annotations

import io
import struct
import sys
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image as PILImage
from PIL import ImageOps

from ovla_data.capture.images import (
    ImageProblem,
    NearDuplicateIndex,
    QualityThresholds,
    apply_orientation,
    hamming,
    measure_quality,
    normalise_image,
    normalise_pixels,
    phash,
    probe_image,
    quality_flags,
    sniff_format,
)

RED, GREEN, BLUE, GRAY = (255, 0, 0), (0, 255, 0), (0, 0, 255), (128, 128, 128)


def upright(width: int = 48, height: int = 32) -> np.ndarray:
    """An RGB scene, as a viewer should show it: red block top-left, blue bottom-right."""
    scene = np.full((height, width, 3), GRAY, np.uint8)
    scene[: height // 4, : width // 4] = RED
    scene[-height // 4:, -width // 4:] = BLUE
    scene[: height // 4, -width // 4:] = GREEN
    return scene


def stored_for(scene: np.ndarray, orientation: int) -> np.ndarray:
    """The pixels a camera stores so that orientation ``o`` displays ``scene``."""
    return {
        1: lambda s: s,
        2: lambda s: s[:, ::-1],
        3: lambda s: s[::-1, ::-1],
        4: lambda s: s[::-1],
        5: lambda s: s.transpose(1, 0, 2),
        6: lambda s: np.rot90(s, 1),   # displayed after turning 90 degrees clockwise
        7: lambda s: s[::-1, ::-1].transpose(1, 0, 2),
        8: lambda s: np.rot90(s, -1),
    }[orientation](scene).copy()


def save(pixels: np.ndarray, fmt: str, *, orientation: int | None = None, mode: str | None = None,
         **params) -> bytes:
    image = PILImage.fromarray(pixels)
    if mode:
        image = image.convert(mode)
    if orientation is not None:
        exif = PILImage.Exif()
        exif[0x0112] = orientation
        params["exif"] = exif.tobytes()
    buf = io.BytesIO()
    image.save(buf, fmt, **params)
    return buf.getvalue()


def rgb(result) -> np.ndarray:
    return result.pixels[..., ::-1]


def textured(width: int, height: int, seed: int = 0) -> np.ndarray:
    """Sharp, mid-grey, seed-specific texture (passes every quality check)."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(40, 215, (height // 8 + 1, width // 8 + 1, 3), dtype=np.uint8)
    return np.ascontiguousarray(np.repeat(np.repeat(blocks, 8, 0), 8, 1)[:height, :width])


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (struct.pack(">I", len(payload)) + kind + payload
            + struct.pack(">I", zlib.crc32(kind + payload)))


def png_claiming(width: int, height: int) -> bytes:
    """A structurally complete PNG whose header claims width x height (a bomb)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr)
            + png_chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + png_chunk(b"IEND", b""))


# ---- formats and headers -------------------------------------------------------------------


@pytest.mark.parametrize(("head", "expected"), [
    (b"\xff\xd8\xff\xe0rest", "jpeg"),
    (b"\x89PNG\r\n\x1a\nrest", "png"),
    (b"RIFF\x00\x00\x00\x00WEBPVP8 ", "webp"),
    (b"BM" + b"\x00" * 30, "bmp"),
    (b"II*\x00\x08\x00\x00\x00", "tiff"),
    (b"MM\x00*\x00\x00\x00\x08", "tiff"),
    (b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00mif1heic", "heif"),
    (b"\x00\x00\x00\x18ftypisom\x00\x00\x00\x00isomavc1", None),
    (b"GIF89a...", None),
    (b"hello world", None),
    (b"", None),
])
def test_sniff_format(head, expected):
    assert sniff_format(head) == expected


@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "WEBP", "BMP", "TIFF"])
def test_probe_reads_size_and_orientation_without_decoding(fmt):
    params = {"orientation": 6} if fmt != "BMP" else {}
    header = probe_image(save(upright(40, 24), fmt, **params))
    assert (header.format, header.width, header.height) == (fmt.lower(), 40, 24)
    assert header.orientation == (6 if fmt != "BMP" else 1)
    assert header.oriented_size == ((24, 40) if fmt != "BMP" else (40, 24))


@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "WEBP", "TIFF"])
@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_exif_orientation_ends_upright(fmt, orientation):
    scene = upright()
    params = {"lossless": True} if fmt == "WEBP" else {"quality": 95} if fmt == "JPEG" else {}
    data = save(stored_for(scene, orientation), fmt, orientation=orientation, **params)
    result = normalise_image(data)
    got = rgb(result).astype(int)
    assert (result.width, result.height) == (48, 32)
    assert got.shape == scene.shape
    assert np.abs(got - scene).mean() < 4                 # same picture, upright
    assert np.abs(got[2, 2] - RED).max() < 40             # the known corner is top-left
    assert np.abs(got[-2, -2] - BLUE).max() < 40
    oracle = np.asarray(ImageOps.exif_transpose(PILImage.open(io.BytesIO(data))).convert("RGB"))
    assert np.abs(got - oracle).mean() < 4                # and PIL's exif_transpose agrees
    assert result.kept_original == (orientation == 1 and fmt in ("JPEG", "PNG"))
    if result.kept_original:
        assert result.data == data


@pytest.mark.parametrize("orientation", range(1, 9))
def test_apply_orientation_matches_pil(orientation):
    stored = np.random.default_rng(orientation).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    exif = PILImage.Exif()
    exif[0x0112] = orientation
    pil = PILImage.fromarray(stored)
    pil.info["exif"] = exif.tobytes()
    pil.getexif()[0x0112] = orientation
    expected = np.asarray(ImageOps.exif_transpose(pil))
    assert np.array_equal(apply_orientation(stored, orientation), expected)


def test_plain_jpeg_and_png_keep_their_bytes():
    for fmt in ("JPEG", "PNG"):
        data = save(textured(64, 48), fmt)
        result = normalise_image(data)
        assert result.kept_original and result.data == data and result.format == fmt.lower()


def test_cmyk_jpeg_becomes_rgb():
    scene = upright()
    data = save(scene, "JPEG", mode="CMYK", quality=95)
    assert probe_image(data).channels == 4
    result = normalise_image(data)
    assert "CMYK to RGB" in result.changes and result.format == "jpeg"
    oracle = np.asarray(PILImage.open(io.BytesIO(data)).convert("RGB")).astype(int)
    assert np.abs(rgb(result).astype(int) - oracle).mean() < 3
    assert np.abs(rgb(result)[2, 2].astype(int) - RED).max() < 40
    assert cv2.imdecode(np.frombuffer(result.data, np.uint8), cv2.IMREAD_UNCHANGED).shape[2] == 3


def test_grayscale_jpeg_becomes_three_channels():
    result = normalise_image(save(textured(64, 48), "JPEG", mode="L"))
    assert "grayscale to RGB" in result.changes
    decoded = PILImage.open(io.BytesIO(result.data))
    assert decoded.mode == "RGB" and decoded.size == (64, 48)


def test_sixteen_bit_png_becomes_eight_bit():
    levels = (np.arange(48 * 32).reshape(32, 48) % 256).astype(np.uint16)
    ok, buf = cv2.imencode(".png", cv2.merge([levels * 257] * 3))
    assert ok
    header = probe_image(buf.tobytes())
    assert header.bit_depth == 16
    result = normalise_image(buf.tobytes())
    assert "16-bit to 8-bit" in result.changes
    assert result.pixels.dtype == np.uint8
    assert np.abs(result.pixels[..., 0].astype(int) - levels).max() <= 3  # JPEG 95 of x*257/257


def test_rgba_png_is_composited_on_white_and_palette_is_expanded():
    pixels = np.zeros((32, 48, 4), np.uint8)
    pixels[..., :3] = RED
    pixels[:, :24, 3] = 255        # left half opaque red, right half fully transparent
    result = normalise_image(save(pixels, "PNG"))
    assert "alpha composited on white" in result.changes
    assert np.abs(rgb(result)[16, 4].astype(int) - RED).max() < 30
    assert np.abs(rgb(result)[16, 44].astype(int) - (255, 255, 255)).max() < 10
    palette = normalise_image(save(upright(), "PNG", mode="P"))
    assert "palette to RGB" in palette.changes and palette.format == "jpeg"


def test_max_side_resizes_with_reduced_jpeg_decode():
    scene = textured(800, 600)
    data = save(scene, "JPEG", quality=95)
    result = normalise_image(data, max_side=100)
    assert (result.width, result.height) == (100, 75)
    assert result.original_size == (800, 600)
    full = cv2.resize(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), (100, 75),
                      interpolation=cv2.INTER_AREA)
    assert np.abs(result.pixels.astype(int) - full).mean() < 6
    assert normalise_image(data, max_side=1000).kept_original


@pytest.mark.parametrize("orientation", [2, 5, 6, 7])
def test_max_side_applies_to_the_oriented_image(orientation):
    scene = textured(120, 180)
    data = save(stored_for(scene, orientation), "PNG", orientation=orientation)
    result = normalise_image(data, max_side=60)
    assert (result.width, result.height) == (40, 60)
    oracle = cv2.resize(scene, (40, 60), interpolation=cv2.INTER_AREA)  # turn, then resize
    assert np.abs(rgb(result).astype(int) - oracle).mean() < 3


# ---- broken files ----------------------------------------------------------------------------


def _jpeg() -> bytes:
    return save(textured(64, 48), "JPEG")


def _patched_sof(data: bytes, width: int, height: int) -> bytes:
    pos = data.index(b"\xff\xc0")
    return data[:pos + 5] + struct.pack(">HH", height, width) + data[pos + 9:]


@pytest.mark.parametrize(("data", "code"), [
    (b"", "empty"),
    (b"this is not a photo\n", "not-image"),
    (b"GIF89a" + b"\x00" * 40, "not-image"),
    (_jpeg()[: len(_jpeg()) // 2], "truncated"),
    (_jpeg()[:40], "truncated"),
    (save(textured(64, 48), "PNG")[:-30], "truncated"),
    (save(textured(64, 48), "WEBP")[:-30], "truncated"),
    (save(textured(64, 48), "BMP")[:-30], "truncated"),
    (png_claiming(30000, 30000), "too-many-pixels"),
    (_patched_sof(_jpeg(), 60000, 60000), "too-many-pixels"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"\x00" * 60, "corrupt"),
])
def test_bad_files_raise_a_coded_problem(data, code):
    with pytest.raises(ImageProblem) as info:
        normalise_image(data)
    assert info.value.code == code
    assert str(info.value).startswith(f"{code}: ")


def test_bomb_is_refused_from_the_header_with_the_limit_in_the_message():
    with pytest.raises(ImageProblem, match=r"30000x30000 = 900.0 MP exceeds the limit of 100 MP"):
        normalise_image(png_claiming(30000, 30000))
    with pytest.raises(ImageProblem, match="too-many-pixels"):
        normalise_image(_jpeg(), max_pixels=1000)
    assert normalise_image(_jpeg(), max_pixels=64 * 48).width == 64


def test_garbage_after_a_valid_header_is_corrupt():
    data = save(textured(64, 48), "PNG")
    broken = data[:60] + bytes(len(data) - 72) + data[-12:]  # IDAT bytes zeroed, IEND kept
    with pytest.raises(ImageProblem) as info:
        normalise_image(broken)
    assert info.value.code in ("corrupt", "truncated")


def test_heif_without_the_extra_names_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pillow_heif", None)
    data = b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00mif1heic" + b"\x00" * 64
    with pytest.raises(ImageProblem, match=r"needs-extra: .*pip install 'ovla-data\[heic\]'"):
        normalise_image(data)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_heif_with_the_extra_is_decoded_upright(orientation):
    pillow_heif = pytest.importorskip("pillow_heif")
    scene = upright()
    stored = stored_for(scene, orientation)
    exif = PILImage.Exif()
    exif[0x0112] = orientation  # the encoder writes it as HEIF transforms libheif applies
    heif = pillow_heif.from_bytes("RGB", (stored.shape[1], stored.shape[0]), stored.tobytes())
    buf = io.BytesIO()
    heif.save(buf, quality=95, exif=exif.tobytes())
    result = normalise_image(buf.getvalue())
    assert result.header.format == "heif" and result.format == "jpeg"
    assert (result.width, result.height) == (48, 32)
    assert np.abs(rgb(result)[2, 2].astype(int) - RED).max() < 40


# ---- quality -------------------------------------------------------------------------------


def _metrics(pixels_rgb: np.ndarray, original_size=None):
    return measure_quality(np.ascontiguousarray(pixels_rgb[..., ::-1]),
                           original_size=original_size)


@pytest.mark.parametrize(("make", "expected"), [
    (lambda: textured(320, 240), []),
    (lambda: cv2.GaussianBlur(textured(320, 240), (0, 0), 6), ["blurry"]),
    (lambda: (textured(320, 240) * 0.25).astype(np.uint8), ["underexposed"]),
    (lambda: (255 - textured(320, 240) * 0.25).astype(np.uint8), ["overexposed"]),
    (lambda: textured(200, 150), ["too_small"]),
])
def test_quality_flags(make, expected):
    assert quality_flags(_metrics(make()), QualityThresholds()) == expected


def test_too_small_uses_the_original_size_not_the_stored_one():
    small_stored = textured(100, 75)
    assert "too_small" not in quality_flags(_metrics(small_stored, (4032, 3024)),
                                            QualityThresholds())


def test_sharp_object_on_a_plain_table_is_not_blurry():
    scene = np.full((480, 640, 3), 150, np.uint8)
    scene[200:280, 280:360] = textured(80, 80)
    assert "blurry" not in quality_flags(_metrics(scene), QualityThresholds())


def test_phash_near_duplicates_and_distinct_images():
    base = textured(320, 240, seed=1)
    noisy = np.clip(base.astype(int) + np.random.default_rng(9).integers(-6, 7, base.shape),
                    0, 255).astype(np.uint8)
    gray = lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)  # noqa: E731
    assert hamming(phash(gray(base)), phash(gray(noisy))) <= 6
    assert hamming(phash(gray(base)), phash(gray(textured(320, 240, seed=2)))) > 12
    index = NearDuplicateIndex(max_distance=6)
    index.add("cat", phash(gray(base)), "id-base")
    assert index.find("cat", phash(gray(noisy))) == "id-base"
    assert index.find("dog", phash(gray(noisy))) is None
    assert NearDuplicateIndex(max_distance=-1).find("cat", 0) is None


def test_normalise_pixels_encodes_frames():
    frame = textured(320, 240)[..., ::-1].copy()
    result = normalise_pixels(frame, max_side=160)
    assert (result.width, result.height) == (160, 120) and result.original_size == (320, 240)
    assert result.data[:3] == b"\xff\xd8\xff"


def test_capture_modules_import_light():
    import subprocess

    code = ("import sys, ovla_data.capture.images, ovla_data.capture.phone, "
            "ovla_data.capture.camera\n"
            "print(sorted({'cv2', 'typer', 'rich', 'PIL', 'pillow_heif', 'torch', 'pyarrow'}"
            " & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

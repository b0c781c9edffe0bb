"""Image normalisation and capture quality checks shared by every capture source.

One photo or frame goes through the same steps wherever it comes from (phone photos, camera
snapshots, robot frames, sim renders):

``probe_image``
    Sniffs the format from the content (never the file name) and reads the header with small
    stdlib parsers (JPEG/PNG/WebP/BMP/TIFF; HEIF through the optional ``pillow-heif``): size,
    channels, bit depth and the EXIF orientation. Nothing is decoded, so a decompression bomb
    is refused (``too-many-pixels``) before it costs any memory, and truncated PNG/WebP/BMP/
    JPEG files are caught before the decoder sees them.
``normalise_image``
    Decodes with OpenCV, applies the EXIF orientation (all eight cases), converts CMYK,
    grayscale, palette, 16-bit, float and alpha images to 8-bit BGR (alpha is composited on
    white), resizes to ``max_side`` with ``INTER_AREA`` (JPEGs are decoded at 1/2, 1/4 or 1/8
    scale by libjpeg when that still leaves at least ``max_side``) and keeps the original bytes
    when none of that changed anything and the file is a JPEG or PNG; otherwise it re-encodes
    JPEG at quality 95.
``measure_quality`` / ``quality_flags``
    Sharpness, exposure, a 64-bit DCT perceptual hash and the shorter side, turned into the
    flag names stored in a row's ``quality_flags`` with ``QualityThresholds``.
    ``NearDuplicateIndex`` finds an earlier stored image of the same object within a Hamming
    distance.
``CaptureSink``
    What a capture source does with its results, in order: exact duplicates (same sample id)
    stored once, near-duplicate check, ``drop_flagged``, quarantine, per-object counts, the
    shard writer (created at the first row, so a run that stores nothing leaves no shard set),
    and the ``CaptureSummary``.

Errors about one image are ``ImageProblem`` with a short ``code`` (the first word of its
quarantine reason): ``empty``, ``not-image``, ``unsupported``, ``truncated``, ``corrupt``,
``too-many-pixels``, ``needs-extra``, ``unreadable``. cv2 and numpy are imported inside the
functions that use them.
"""

from __future__ import annotations

import re
import struct
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ovla_data.errors import OvlaError
from ovla_data.records import CapturedImage, QuarantineEntry, ShardSetManifest

if TYPE_CHECKING:
    import numpy as np

    from ovla_data.shards import ShardWriter

__all__ = [
    "DEFAULT_MAX_PIXELS",
    "IMAGE_EXTENSIONS",
    "HEIF_EXTENSIONS",
    "INFO_FLAGS",
    "QUALITY_FLAGS",
    "JPEG_QUALITY",
    "CaptureError",
    "CaptureSink",
    "CaptureSummary",
    "ImageHeader",
    "ImageProblem",
    "NearDuplicateIndex",
    "NormalisedImage",
    "ObjectCounts",
    "QualityMetrics",
    "QualityThresholds",
    "apply_orientation",
    "encode_jpeg",
    "flag_name",
    "hamming",
    "measure_quality",
    "normalise_image",
    "normalise_pixels",
    "opencv_in_this_process",
    "phash",
    "probe_image",
    "quality_flags",
    "sniff_format",
]

DEFAULT_MAX_PIXELS = 100_000_000
"""Images whose header claims more pixels than this (100 MP) are refused before decoding."""

JPEG_QUALITY = 95
"""Quality of re-encoded JPEGs (OpenCV/libjpeg-turbo scale)."""

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff"})
"""File name extensions (lower case) a folder scan picks up; HEIF ones are added below."""

HEIF_EXTENSIONS = frozenset({".heic", ".heif"})
"""Extensions decoded through the optional ``pillow-heif`` (``pip install 'ovla-data[heic]'``)."""

QUALITY_FLAGS = ("blurry", "underexposed", "overexposed", "near_duplicate", "too_small")
"""Flags of the quality checks; ``drop_flagged`` drops rows that carry any of them."""

INFO_FLAGS = ("extension_mismatch",)
"""Flags that only inform (the image is fine): never dropped by ``drop_flagged``."""

HEIC_EXTRA_HINT = "HEIC/HEIF photos need the optional pillow-heif: pip install 'ovla-data[heic]'"

_EXTENSION_FORMATS = {
    ".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png", ".webp": "webp", ".bmp": "bmp",
    ".tif": "tiff", ".tiff": "tiff", ".heic": "heif", ".heif": "heif",
}
_HEIF_BRANDS = {b"heic", b"heix", b"hevc", b"hevx", b"heim", b"heis", b"mif1", b"msf1"}


class CaptureError(OvlaError):
    """A capture run that cannot go on: nothing readable, a bad file under ``strict``..."""


class ImageProblem(OvlaError):
    """One image cannot be ingested; ``code`` is the first word of its quarantine reason."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail

    def __reduce__(self):
        return (type(self), (self.code, self.detail))


# ---- header probing -------------------------------------------------------------------------


@dataclass(frozen=True)
class ImageHeader:
    """What an image's header says, before decoding.

    ``width`` and ``height`` are as stored (before the orientation is applied); ``orientation``
    is the EXIF tag (1-8, 1 when absent or invalid); ``channels`` the colour components
    (JPEG: 1 gray, 3 YCbCr/RGB, 4 CMYK/YCCK); ``bit_depth`` per sample; ``palette`` and
    ``alpha`` what the header declares (PNG colour type and tRNS, WebP VP8X flag, ...).
    ``oriented_by_decoder`` is true where OpenCV applies the orientation itself (TIFF) or the
    format carries it as a transform (HEIF).
    """

    format: str
    width: int
    height: int
    orientation: int = 1
    channels: int = 3
    bit_depth: int = 8
    palette: bool = False
    alpha: bool = False
    oriented_by_decoder: bool = False

    @property
    def pixels(self) -> int:
        return self.width * self.height

    @property
    def oriented_size(self) -> tuple[int, int]:
        """(width, height) once the orientation is applied."""
        if self.orientation in (5, 6, 7, 8):
            return self.height, self.width
        return self.width, self.height


def sniff_format(data: bytes) -> str | None:
    """The image format from the first bytes, or None: jpeg, png, webp, bmp, tiff, heif.

    Examples:
        >>> sniff_format(b"\\x89PNG\\r\\n\\x1a\\n...")
        'png'
        >>> sniff_format(b"hello") is None
        True
    """
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[:2] == b"BM" and len(data) >= 26:
        return "bmp"
    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    if data[4:8] == b"ftyp":
        brands = {data[8:12]} | {data[i:i + 4] for i in range(16, min(len(data), 64), 4)}
        if brands & _HEIF_BRANDS:
            return "heif"
    return None


def _describe_unknown(data: bytes) -> str:
    if data[:6] in (b"GIF87a", b"GIF89a"):
        return "a GIF"
    if data[4:8] == b"ftyp":
        return f"an ISO media file (brand {data[8:12].decode('latin-1')!r})"
    if data[:4] == b"%PDF":
        return "a PDF"
    head = data[:512]
    if head and all(32 <= b < 127 or b in b"\t\r\n" for b in head):
        return "text"
    return "not a known image format"


def _tiff_tags(data: bytes, base: int, wanted: set[int]) -> dict[int, int]:
    """First values of ``wanted`` tags of IFD0 of the TIFF structure at ``data[base:]``."""
    order = data[base:base + 2]
    if order not in (b"II", b"MM"):
        return {}
    e = "<" if order == b"II" else ">"
    (magic,) = struct.unpack_from(e + "H", data, base + 2)
    if magic == 42:
        (ifd,) = struct.unpack_from(e + "I", data, base + 4)
        count_fmt, entry_size, head = "H", 12, 2
    elif magic == 43:  # BigTIFF
        (ifd,) = struct.unpack_from(e + "Q", data, base + 8)
        count_fmt, entry_size, head = "Q", 20, 8
    else:
        return {}
    start = base + ifd
    (n,) = struct.unpack_from(e + count_fmt, data, start)
    found: dict[int, int] = {}
    sizes = {1: 1, 3: 2, 4: 4, 16: 8}
    codes = {1: "B", 3: "H", 4: "I", 16: "Q"}
    for k in range(min(n, 4096)):
        pos = start + head + k * entry_size
        if pos + entry_size > len(data):
            break
        tag, typ = struct.unpack_from(e + "HH", data, pos)
        if tag not in wanted or typ not in sizes:
            continue
        if magic == 42:
            (count,) = struct.unpack_from(e + "I", data, pos + 4)
            value_pos, inline = pos + 8, 4
        else:
            (count,) = struct.unpack_from(e + "Q", data, pos + 4)
            value_pos, inline = pos + 12, 8
        if count < 1:
            continue
        if sizes[typ] * count > inline:  # the value lives at an offset
            (offset,) = struct.unpack_from(e + ("I" if magic == 42 else "Q"), data, value_pos)
            value_pos = base + offset
        if value_pos + sizes[typ] > len(data):
            continue
        (found[tag],) = struct.unpack_from(e + codes[typ], data, value_pos)
    return found


def _exif_orientation(exif: bytes) -> int:
    """The Orientation tag (274) of an EXIF/TIFF block, 1 when absent or out of range."""
    try:
        value = _tiff_tags(exif, 0, {274}).get(274, 1)
    except struct.error:
        return 1
    return value if 1 <= value <= 8 else 1


_JPEG_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


def _probe_jpeg(data: bytes) -> ImageHeader:
    pos, n = 2, len(data)
    orientation, size, channels, depth, scanned = 1, None, 3, 8, False
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            raise ImageProblem("corrupt", f"bad JPEG marker at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        if marker == 0xD9:
            break
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if pos + 2 + length > n:
            raise ImageProblem("truncated", "JPEG ends inside its header")
        segment = data[pos + 4:pos + 2 + length]
        if marker == 0xE1 and segment[:6] == b"Exif\x00\x00" and orientation == 1:
            orientation = _exif_orientation(segment[6:])
        elif 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and len(segment) >= 6:
            depth, height, width, channels = struct.unpack_from(">BHHB", segment)
            size = (width, height)
        elif marker == 0xDA:  # start of scan: the header is over
            if size is None:
                raise ImageProblem("corrupt", "JPEG has no frame header before its scan")
            scan_start = pos + 2 + length
            if data.rfind(b"\xff\xd9", scan_start) < 0:
                raise ImageProblem("truncated", "JPEG data ends before its end-of-image marker")
            scanned = True
            break
        pos += 2 + length
    if size is None or not scanned:
        raise ImageProblem("truncated", "JPEG ends inside its header")
    width, height = size
    if width == 0 or height == 0:
        raise ImageProblem("corrupt", f"JPEG header claims a size of {width}x{height}")
    return ImageHeader("jpeg", width, height, orientation, channels=channels, bit_depth=depth)


def _probe_png(data: bytes) -> ImageHeader:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ImageProblem("truncated", "PNG ends before its IHDR header")
    width, height, depth, color_type = struct.unpack_from(">IIBB", data, 16)
    orientation, transparency, pos, ended = 1, False, 8, False
    while pos + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        if kind == b"eXIf":
            orientation = _exif_orientation(data[pos + 8:pos + 8 + length])
        elif kind == b"tRNS":
            transparency = True
        elif kind == b"IEND":
            ended = True
            break
        pos += 12 + length
    if not ended or pos + 12 > len(data):
        raise ImageProblem("truncated", "PNG data ends before its IEND chunk")
    if width == 0 or height == 0:
        raise ImageProblem("corrupt", f"PNG header claims a size of {width}x{height}")
    channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(color_type, 3)
    return ImageHeader("png", width, height, orientation, channels=channels, bit_depth=depth,
                       palette=color_type == 3, alpha=color_type in (4, 6) or transparency)


def _probe_webp(data: bytes) -> ImageHeader:
    (riff_size,) = struct.unpack_from("<I", data, 4)
    if len(data) < riff_size + 8 or len(data) < 30:
        raise ImageProblem("truncated", f"WebP holds {len(data)} bytes, its header says "
                                        f"{riff_size + 8}")
    kind = data[12:16]
    orientation, alpha = 1, False
    if kind == b"VP8 ":
        if data[23:26] != b"\x9d\x01\x2a":
            raise ImageProblem("corrupt", "WebP VP8 frame has no start code")
        w, h = struct.unpack_from("<HH", data, 26)
        width, height = w & 0x3FFF, h & 0x3FFF
    elif kind == b"VP8L":
        if data[20] != 0x2F:
            raise ImageProblem("corrupt", "WebP lossless frame has no signature")
        (bits,) = struct.unpack_from("<I", data, 21)
        width, height = (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
        alpha = bool((bits >> 28) & 1)
    elif kind == b"VP8X":
        flags = data[20]
        alpha = bool(flags & 0x10)
        width = int.from_bytes(data[24:27], "little") + 1
        height = int.from_bytes(data[27:30], "little") + 1
        pos = 12
        while pos + 8 <= len(data):
            chunk, length = data[pos:pos + 4], struct.unpack_from("<I", data, pos + 4)[0]
            if chunk == b"EXIF":
                exif = data[pos + 8:pos + 8 + length]
                orientation = _exif_orientation(exif[6:] if exif[:6] == b"Exif\x00\x00"
                                                else exif)
            pos += 8 + length + (length & 1)
    else:
        raise ImageProblem("corrupt", f"unknown WebP chunk {kind!r}")
    return ImageHeader("webp", width, height, orientation, channels=4 if alpha else 3,
                       alpha=alpha)


def _probe_bmp(data: bytes) -> ImageHeader:
    (file_size,) = struct.unpack_from("<I", data, 2)
    (header_size,) = struct.unpack_from("<I", data, 14)
    if header_size == 12:
        width, height, _, bpp = struct.unpack_from("<HHHH", data, 18)
    elif len(data) >= 30:
        width, height, _, bpp = struct.unpack_from("<iiHH", data, 18)
    else:
        raise ImageProblem("truncated", "BMP ends inside its header")
    if file_size > len(data):
        raise ImageProblem("truncated", f"BMP holds {len(data)} bytes, its header says "
                                        f"{file_size}")
    width, height = abs(width), abs(height)
    if width == 0 or height == 0:
        raise ImageProblem("corrupt", f"BMP header claims a size of {width}x{height}")
    return ImageHeader("bmp", width, height, channels=4 if bpp == 32 else 3,
                       bit_depth=8, palette=bpp <= 8, alpha=bpp == 32)


def _probe_tiff(data: bytes) -> ImageHeader:
    try:
        tags = _tiff_tags(data, 0, {256, 257, 258, 274, 277})
    except struct.error:
        raise ImageProblem("truncated", "TIFF ends inside its first directory") from None
    if 256 not in tags or 257 not in tags:
        raise ImageProblem("corrupt", "TIFF's first directory has no image size")
    orientation = tags.get(274, 1)
    return ImageHeader("tiff", tags[256], tags[257], orientation if 1 <= orientation <= 8 else 1,
                       channels=tags.get(277, 1), bit_depth=tags.get(258, 8),
                       oriented_by_decoder=True)


def _open_heif(data: bytes):
    try:
        import pillow_heif
    except ImportError:
        raise ImageProblem("needs-extra", HEIC_EXTRA_HINT) from None
    import io

    try:
        return pillow_heif.open_heif(io.BytesIO(data), convert_hdr_to_8bit=True, bgr_mode=True)
    except (ValueError, EOFError, SyntaxError, RuntimeError) as err:
        raise ImageProblem("corrupt", f"HEIF cannot be read: {err}") from None


def _probe_heif(data: bytes) -> ImageHeader:
    heif = _open_heif(data)
    width, height = heif.size
    return ImageHeader("heif", width, height, channels=4 if heif.has_alpha else 3,
                       alpha=heif.has_alpha, oriented_by_decoder=True)


_PROBES = {"jpeg": _probe_jpeg, "png": _probe_png, "webp": _probe_webp, "bmp": _probe_bmp,
           "tiff": _probe_tiff, "heif": _probe_heif}


def probe_image(data: bytes) -> ImageHeader:
    """Read an image's header without decoding it; raise ``ImageProblem`` when it is bad.

    Examples:
        >>> probe_image(b"")
        Traceback (most recent call last):
        ...
        ovla_data.capture.images.ImageProblem: empty: file has 0 bytes
    """
    if not data:
        raise ImageProblem("empty", "file has 0 bytes")
    fmt = sniff_format(data)
    if fmt is None:
        raise ImageProblem("not-image", f"content is {_describe_unknown(data)}, not a JPEG, "
                                        "PNG, WebP, BMP, TIFF or HEIF image")
    try:
        return _PROBES[fmt](data)
    except struct.error:
        raise ImageProblem("truncated", f"{fmt.upper()} ends inside its header") from None


def extension_format(path: str | Path) -> str | None:
    """The format a file name's extension promises (``.JPG`` -> ``jpeg``), or None."""
    return _EXTENSION_FORMATS.get(Path(path).suffix.lower())


# ---- decoding and normalising ---------------------------------------------------------------


@dataclass
class NormalisedImage:
    """An image ready to store: encoded bytes, stored size and what was changed.

    ``pixels`` is the stored image as 8-bit BGR (for the quality checks; not stored);
    ``original_size`` is (width, height) after the orientation, before any resize;
    ``changes`` names what made a re-encode necessary (empty: the original bytes are kept).
    """

    data: bytes
    format: str
    width: int
    height: int
    original_size: tuple[int, int]
    header: ImageHeader
    changes: tuple[str, ...]
    pixels: np.ndarray = field(repr=False)

    @property
    def kept_original(self) -> bool:
        return not self.changes


def apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """Turn stored pixels upright for an EXIF orientation (1-8), as viewers display them.

    2 mirrors left-right, 3 turns 180°, 4 mirrors top-bottom, 5 transposes, 6 turns 90°
    clockwise, 7 transverses, 8 turns 90° counter-clockwise (PIL's ``exif_transpose``).
    """
    import cv2

    if orientation == 2:
        return cv2.flip(image, 1)
    if orientation == 3:
        return cv2.rotate(image, cv2.ROTATE_180)
    if orientation == 4:
        return cv2.flip(image, 0)
    if orientation == 5:
        return cv2.transpose(image)
    if orientation == 6:
        return cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE)
    if orientation == 7:
        return cv2.flip(cv2.transpose(image), -1)
    if orientation == 8:
        return cv2.rotate(image, cv2.ROTATE_90_COUNTERCLOCKWISE)
    return image


def _to_bgr8(image: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Any decoded array as 8-bit 3-channel BGR, and what was converted."""
    import cv2
    import numpy as np

    changes = []
    if image.dtype == np.uint16:
        image = cv2.convertScaleAbs(image, alpha=255 / 65535)
        changes.append("16-bit to 8-bit")
    elif image.dtype in (np.float32, np.float64):
        scale = 255.0 if float(np.nanmax(image)) <= 1.0 else 1.0
        image = np.clip(np.nan_to_num(image) * scale, 0, 255).round().astype(np.uint8)
        changes.append("float to 8-bit")
    elif image.dtype != np.uint8:
        raise ImageProblem("unsupported", f"pixels of type {image.dtype}")
    channels = 1 if image.ndim == 2 else image.shape[2]
    if channels == 1:
        image = cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2BGR)
        changes.append("grayscale to RGB")
    elif channels in (2, 4):
        if channels == 2:
            color = cv2.cvtColor(np.ascontiguousarray(image[..., 0]), cv2.COLOR_GRAY2BGR)
            changes.append("grayscale to RGB")
        else:
            color = image[..., :3]
        alpha = image[..., -1]
        if 0 < int(alpha.max()) and int(alpha.min()) < 255:  # all 0: an unused byte (BMP)
            a = alpha.astype(np.float32)[..., None] / 255.0
            color = (color.astype(np.float32) * a + 255.0 * (1.0 - a)).round().astype(np.uint8)
            changes.append("alpha composited on white")
        else:
            color = np.ascontiguousarray(color)
            changes.append("alpha channel dropped")
        image = color
    elif channels != 3:
        raise ImageProblem("unsupported", f"{channels} colour channels")
    return image, changes


def _target_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """(width, height) scaled so the longer side is at most ``max_side`` (never enlarged)."""
    if max_side is None or max(width, height) <= max_side:
        return width, height
    scale = max_side / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def _resize_to(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (image.shape[1], image.shape[0]) == size:
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


@contextmanager
def opencv_in_this_process() -> Iterator[None]:
    """Run OpenCV work here on one thread with its log silenced, then restore both.

    One thread: a caller's ``workers=1`` means one core. And OpenCV's thread pool, once
    started, deadlocks any ``fork``-started child that calls ``cv2.setNumThreads`` (pools of
    other stages may): no pool is started here, so none is left behind in the caller.
    """
    import cv2

    threads, level = cv2.getNumThreads(), cv2.utils.logging.getLogLevel()
    cv2.setNumThreads(1)
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.setNumThreads(threads)
        cv2.utils.logging.setLogLevel(level)


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """8-bit BGR pixels as JPEG bytes (libjpeg-turbo, 4:2:0 as OpenCV encodes by default)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any 8-bit BGR array
        raise ImageProblem("corrupt", "OpenCV could not encode the image as JPEG")
    return buf.tobytes()



def reduced_color_flag(longest: int, at_least: int) -> int:
    """The ``cv2.imdecode`` colour flag that decodes an image whose longest side is ``longest``
    pixels at 1/8, 1/4 or 1/2 scale (JPEG scales the DCT itself) while keeping at least
    ``at_least`` pixels on that side; ``IMREAD_COLOR`` when no reduction fits. BGR out."""
    import cv2

    for factor, reduced in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                            (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if longest // factor >= at_least:
            return reduced
    return cv2.IMREAD_COLOR


def _decode(data: bytes, header: ImageHeader, max_side: int | None) -> np.ndarray:
    import cv2
    import numpy as np

    if header.format == "heif":
        heif = _open_heif(data)
        try:
            return np.asarray(heif)
        except (ValueError, EOFError, SyntaxError, RuntimeError, OSError) as err:
            raise ImageProblem("corrupt", f"HEIF cannot be decoded: {err}") from None
    buf = np.frombuffer(data, np.uint8)
    if header.format == "jpeg":
        flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
        if max_side is not None:  # let libjpeg scale the DCT: 2-8x fewer pixels to decode
            flags = reduced_color_flag(max(header.width, header.height), max_side) \
                | cv2.IMREAD_IGNORE_ORIENTATION
    else:
        flags = cv2.IMREAD_UNCHANGED  # keeps depth and alpha, ignores PNG/WebP orientation
    try:
        image = cv2.imdecode(buf, flags)
    except cv2.error as err:
        raise ImageProblem("corrupt", f"cannot be decoded: {' '.join(str(err).split())}") from None
    if image is None or image.size == 0:
        raise ImageProblem("corrupt", f"{header.format.upper()} data cannot be decoded "
                                      "(damaged or truncated)")
    return image


def normalise_image(
    data: bytes,
    *,
    max_side: int | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    quality: int = JPEG_QUALITY,
    header: ImageHeader | None = None,
) -> NormalisedImage:
    """Decode, orient, convert to 8-bit BGR, resize; keep the original bytes if nothing changed.

    Raises ``ImageProblem`` for an empty, unknown, truncated or corrupt file, or one whose
    header claims more than ``max_pixels`` pixels (checked before decoding).
    """
    header = header or probe_image(data)
    if header.pixels > max_pixels:
        raise ImageProblem(
            "too-many-pixels",
            f"{header.width}x{header.height} = {header.pixels / 1e6:.1f} MP exceeds the limit "
            f"of {max_pixels / 1e6:g} MP (a decompression bomb?); raise --max-pixels to accept it",
        )
    image = _decode(data, header, max_side)
    changes: list[str] = []
    if header.format not in ("jpeg", "png"):
        changes.append(f"{header.format} to JPEG")
    if header.format == "jpeg" and header.channels == 4:
        changes.append("CMYK to RGB")
    elif header.format == "jpeg" and header.channels == 1:
        changes.append("grayscale to RGB")
    if header.bit_depth != 8 and header.format == "jpeg":
        changes.append(f"{header.bit_depth}-bit to 8-bit")
    if header.palette:
        changes.append("palette to RGB")
    image, converted = _to_bgr8(image)
    changes += [c for c in converted if c not in changes]
    if header.orientation != 1:
        changes.append(f"EXIF orientation {header.orientation} applied")
    if header.oriented_by_decoder:  # TIFF (OpenCV orients it) and HEIF (libheif does)
        original_size = (image.shape[1], image.shape[0])
        target = _target_size(*original_size, max_side)
        image = _resize_to(image, target)
    else:  # a JPEG may have been decoded at a reduced scale
        original_size = header.oriented_size
        target = _target_size(*original_size, max_side)
        # resize first, then turn: the same pixels (INTER_AREA is symmetric), fewer to move
        swap = header.orientation in (5, 6, 7, 8)
        image = _resize_to(image, (target[1], target[0]) if swap else target)
        image = apply_orientation(image, header.orientation)
    if target != original_size:
        changes.append(f"resized to {target[0]}x{target[1]}")
    if changes:
        data, fmt = encode_jpeg(image, quality), "jpeg"
    else:
        fmt = header.format
    return NormalisedImage(data=data, format=fmt, width=image.shape[1], height=image.shape[0],
                           original_size=original_size, header=header, changes=tuple(changes),
                           pixels=image)


def normalise_pixels(
    image: np.ndarray, *, max_side: int | None = None, quality: int = JPEG_QUALITY
) -> NormalisedImage:
    """A decoded frame (camera, video, render) as a stored JPEG: 8-bit BGR, resized, encoded."""
    image, converted = _to_bgr8(image)
    original_size = (image.shape[1], image.shape[0])
    image = _resize_to(image, _target_size(*original_size, max_side))
    header = ImageHeader("raw", *original_size)
    changes = tuple(converted) + ("encoded as JPEG",)
    return NormalisedImage(data=encode_jpeg(image, quality), format="jpeg",
                           width=image.shape[1], height=image.shape[0],
                           original_size=original_size, header=header, changes=changes,
                           pixels=image)


# ---- quality checks ------------------------------------------------------------------------


@dataclass(frozen=True)
class QualityThresholds:
    """When a quality check flags an image. Measured on the stored image shrunk so its longer
    side is at most ``analysis_side`` pixels, so the numbers mean the same at any resolution.

    ``blur``: the sharpness (variance of the Laplacian of the gray image, on its sharpest tile
    of a 4x4 grid, so a sharp object on a plain table is not called blurry) below which an
    image is ``blurry``. ``dark_mean`` / ``bright_mean``: mean luma (0-255) below / above which
    it is ``underexposed`` / ``overexposed``; so is an image with more than ``clipped_fraction``
    of its pixels crushed (luma <= 8) or blown (>= 247). ``near_duplicate``: Hamming distance
    (of 64 bits) at or under which an image is a ``near_duplicate`` of an earlier stored image
    of the same object. ``min_side``: the shorter side, in pixels of the original photo (before
    ``max_side``), under which it is ``too_small``.
    """

    blur: float = 50.0
    dark_mean: float = 40.0
    bright_mean: float = 215.0
    clipped_fraction: float = 0.5
    near_duplicate: int = 6
    min_side: int = 224
    analysis_side: int = 640


@dataclass(frozen=True)
class QualityMetrics:
    """What the checks measured: sharpness, mean luma, crushed/blown fractions, pHash, size."""

    sharpness: float
    mean_luma: float
    dark_fraction: float
    bright_fraction: float
    phash: int
    shorter_side: int


def phash(gray: np.ndarray) -> int:
    """64-bit DCT perceptual hash of a gray image (imagehash style).

    The image is shrunk to 32x32 (``INTER_AREA``), its 8x8 lowest DCT frequencies are compared
    with their median; bit ``i`` (row-major) is 1 where the coefficient is above it.
    """
    import cv2
    import numpy as np

    small = cv2.resize(gray, (32, 32), interpolation=cv2.INTER_AREA).astype(np.float32)
    low = cv2.dct(small)[:8, :8].ravel()
    bits = low > np.median(low)
    return int.from_bytes(np.packbits(bits).tobytes(), "big")


def hamming(a: int, b: int) -> int:
    """Number of differing bits of two hashes.

    Examples:
        >>> hamming(0b1011, 0b0001)
        2
    """
    return (a ^ b).bit_count()


def measure_quality(
    image: np.ndarray,
    *,
    original_size: tuple[int, int] | None = None,
    analysis_side: int = QualityThresholds.analysis_side,
) -> QualityMetrics:
    """Measure an 8-bit BGR image for ``quality_flags`` (``original_size``: for ``too_small``)."""
    import cv2
    import numpy as np

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h, w = gray.shape
    if max(h, w) > analysis_side:
        k = max(h, w) // analysis_side
        if k >= 2:  # integer factor first: OpenCV's fast INTER_AREA path (a 4x saving)
            gray = cv2.resize(gray[: h // k * k, : w // k * k], (w // k, h // k),
                              interpolation=cv2.INTER_AREA)
        scale = analysis_side / max(h, w)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        if (gray.shape[1], gray.shape[0]) != size:
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    lap = cv2.Laplacian(gray, cv2.CV_32F)
    gh, gw = lap.shape
    tiles = [lap[gh * i // 4:gh * (i + 1) // 4, gw * j // 4:gw * (j + 1) // 4]
             for i in range(4) for j in range(4)]
    sharpness = max(float(t.var()) for t in tiles if t.size) if gh >= 4 and gw >= 4 else float(
        lap.var())
    hist = np.bincount(gray.ravel(), minlength=256).astype(np.float64)
    total = hist.sum()
    mean = float((hist * np.arange(256)).sum() / total)
    width, height = original_size or (w, h)
    return QualityMetrics(
        sharpness=sharpness,
        mean_luma=mean,
        dark_fraction=float(hist[:9].sum() / total),
        bright_fraction=float(hist[247:].sum() / total),
        phash=phash(gray),
        shorter_side=min(width, height),
    )


def quality_flags(metrics: QualityMetrics, thresholds: QualityThresholds) -> list[str]:
    """The flags one image raises on its own (``near_duplicate`` needs the others: see
    ``NearDuplicateIndex``)."""
    flags = []
    if metrics.sharpness < thresholds.blur:
        flags.append("blurry")
    if (metrics.mean_luma < thresholds.dark_mean
            or metrics.dark_fraction > thresholds.clipped_fraction):
        flags.append("underexposed")
    if (metrics.mean_luma > thresholds.bright_mean
            or metrics.bright_fraction > thresholds.clipped_fraction):
        flags.append("overexposed")
    if metrics.shorter_side < thresholds.min_side:
        flags.append("too_small")
    return flags


def flag_name(flag: str) -> str:
    """The name of a flag without its detail (``near_duplicate:ab12...`` -> ``near_duplicate``)."""
    return flag.split(":", 1)[0]


class NearDuplicateIndex:
    """Perceptual hashes of the images stored so far, per object, to find near-duplicates."""

    def __init__(self, max_distance: int) -> None:
        self.max_distance = max_distance
        self._hashes: dict[str, list[int]] = {}
        self._ids: dict[str, list[str]] = {}

    def find(self, obj: str, value: int) -> str | None:
        """The sample id of the first stored image of ``obj`` within the distance, or None."""
        if self.max_distance < 0:
            return None
        hashes = self._hashes.get(obj)
        if not hashes:
            return None
        import numpy as np

        distances = np.bitwise_count(np.array(hashes, dtype=np.uint64) ^ np.uint64(value))
        hits = np.flatnonzero(distances <= self.max_distance)
        return self._ids[obj][int(hits[0])] if hits.size else None

    def add(self, obj: str, value: int, sample_id: str) -> None:
        self._hashes.setdefault(obj, []).append(value)
        self._ids.setdefault(obj, []).append(sample_id)


# ---- the sink: dedup, flags, quarantine, writer, summary ------------------------------------


@dataclass
class ObjectCounts:
    """What happened to one object's inputs in a capture run.

    ``inputs`` files or frames seen; ``kept`` rows written; ``flagged`` rows per flag name
    (counted whether or not ``drop_flagged`` then dropped them); ``dropped`` flagged rows not
    written; ``duplicates`` exact duplicates skipped; ``quarantined`` bad inputs.
    """

    inputs: int = 0
    kept: int = 0
    flagged: Counter = field(default_factory=Counter)
    dropped: int = 0
    duplicates: int = 0
    quarantined: int = 0


@dataclass
class CaptureSummary:
    """The result of a capture run: where it wrote, per-object counts, quarantine, notes."""

    out_dir: Path
    rows: int
    objects: dict[str, ObjectCounts]
    quarantine: list[QuarantineEntry]
    manifest: ShardSetManifest
    ignored: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def duplicates(self) -> int:
        return sum(c.duplicates for c in self.objects.values())

    @property
    def dropped(self) -> int:
        return sum(c.dropped for c in self.objects.values())

    @property
    def flagged(self) -> Counter:
        total: Counter = Counter()
        for counts in self.objects.values():
            total.update(counts.flagged)
        return total

    def quarantine_reasons(self) -> Counter:
        """Quarantined inputs per reason code (``truncated``, ``not-image``, ...)."""
        return Counter(entry.reason.split(":", 1)[0] for entry in self.quarantine)


class CaptureSink:
    """Takes a capture source's results in order and writes the rows that survive.

    ``offer`` one ``CapturedImage`` per readable input (with its pHash and its own flags),
    ``reject`` one ``ImageProblem`` per bad input; ``finish`` closes the shard set and returns
    the summary, or raises ``CaptureError`` (and leaves no shard set) when no row was stored.
    Use as a context manager so an exception removes what was written.
    """

    def __init__(
        self,
        out_dir: str | Path,
        *,
        thresholds: QualityThresholds,
        drop_flagged: bool = False,
        strict: bool = False,
        overwrite: bool = False,
        command: str | None = None,
        info: dict[str, Any] | None = None,
        writer_options: dict[str, Any] | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.thresholds = thresholds
        self.drop_flagged = drop_flagged
        self.strict = strict
        self.overwrite = overwrite
        self.command = command
        self.info = dict(info or {})
        self.writer_options = dict(writer_options or {})
        self.objects: dict[str, ObjectCounts] = {}
        self.quarantine: list[QuarantineEntry] = []
        self.notes: list[str] = []
        self.ignored = 0
        self._seen: set[str] = set()
        self._near = NearDuplicateIndex(thresholds.near_duplicate)
        self._writer: ShardWriter | None = None
        self._created_dir = not self.out_dir.exists()
        from ovla_data.shards import check_output

        check_output(self.out_dir, overwrite=overwrite)

    def __enter__(self) -> CaptureSink:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()

    def counts(self, obj: str) -> ObjectCounts:
        return self.objects.setdefault(obj, ObjectCounts())

    def reject(self, path: str, problem: ImageProblem | str, obj: str | None = None) -> None:
        """Quarantine one input (raises ``CaptureError`` under ``strict``)."""
        reason = str(problem)
        if obj is not None:
            counts = self.counts(obj)
            counts.inputs += 1
            counts.quarantined += 1
        self.quarantine.append(QuarantineEntry(path=path, reason=reason))
        if self.strict:
            raise CaptureError(f"{path}: {reason} (--strict stops at the first bad input)")

    def offer(self, row: CapturedImage, image_hash: int) -> bool:
        """Dedup, near-duplicate check and drop; write the row. True when it was written."""
        counts = self.counts(row.object)
        counts.inputs += 1
        if row.sample_id in self._seen:
            counts.duplicates += 1
            return False
        self._seen.add(row.sample_id)
        earlier = self._near.find(row.object, image_hash)
        if earlier is not None:
            row.quality_flags.append(f"near_duplicate:{earlier}")
        for flag in row.quality_flags:
            counts.flagged[flag_name(flag)] += 1
        if self.drop_flagged and any(flag_name(f) in QUALITY_FLAGS for f in row.quality_flags):
            counts.dropped += 1
            return False
        self._near.add(row.object, image_hash, row.sample_id)
        if self._writer is None:
            from ovla_data.shards import ShardWriter

            self._writer = ShardWriter(self.out_dir, CapturedImage, command=self.command,
                                       overwrite=self.overwrite, **self.writer_options)
        self._writer.write(row)
        counts.kept += 1
        return True

    def _why_empty(self) -> str:
        inputs = sum(c.inputs for c in self.objects.values())
        if self.quarantine:
            reasons = Counter(e.reason.split(":", 1)[0] for e in self.quarantine)
            listed = ", ".join(f"{n} {code}" for code, n in reasons.most_common())
            first = self.quarantine[0]
            return (f"all {len(self.quarantine)} inputs were quarantined ({listed}); first: "
                    f"{first.path}: {first.reason}")
        if self.dropped_all():
            return (f"all {inputs} readable images were flagged and --drop-flagged dropped them "
                    f"({', '.join(f'{n} {k}' for k, n in self._flag_totals().most_common())})")
        return "no input was captured"

    def _flag_totals(self) -> Counter:
        total: Counter = Counter()
        for c in self.objects.values():
            total.update(c.flagged)
        return total

    def dropped_all(self) -> bool:
        return any(c.dropped for c in self.objects.values()) and not any(
            c.kept for c in self.objects.values())

    def finish(self) -> CaptureSummary:
        """Write the manifest (with the quarantine and counts) and return the summary."""
        if self._writer is None:
            raise CaptureError(f"nothing written to {self.out_dir}: {self._why_empty()}")
        self.info["counts"] = {
            obj: {**asdict(c), "flagged": dict(sorted(c.flagged.items()))}
            for obj, c in sorted(self.objects.items())
        }
        self.info["thresholds"] = asdict(self.thresholds)
        if self.ignored:
            self.info["ignored_files"] = self.ignored
        if self.notes:
            self.info["notes"] = list(self.notes)
        self._writer.quarantine.extend(self.quarantine)
        self._writer.info.update(self.info)
        manifest = self._writer.close()
        assert manifest is not None
        return CaptureSummary(out_dir=self.out_dir, rows=manifest.num_rows, objects=self.objects,
                              quarantine=list(self.quarantine), manifest=manifest,
                              ignored=self.ignored, notes=list(self.notes))

    def abort(self) -> None:
        """Remove whatever this run wrote: no manifest, no part files, no new directory."""
        if self._writer is not None:
            self._writer.abort()
            from ovla_data.shards import prepare_output

            prepare_output(self.out_dir, overwrite=True)
            self._writer = None
        if self._created_dir and self.out_dir.is_dir():
            from ovla_data.shards import MARKERS_DIR

            markers = self.out_dir / MARKERS_DIR
            if markers.is_dir() and not any(markers.iterdir()):
                markers.rmdir()
            if not any(self.out_dir.iterdir()):
                self.out_dir.rmdir()


ProgressCallback = Callable[[int], None]
"""Called with the number of inputs just finished (the CLI passes a progress bar's advance)."""

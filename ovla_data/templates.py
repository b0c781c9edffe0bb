"""Grounding answers, questions and robot instructions, rendered from the data files in templates/.

The text formats are data (``templates/*.toml``, located by ``_resources.templates_dir()``),
loaded lazily and cached; this module renders them and parses rendered strings back. Boxes come
in as canonical float pixel xyxy on the original image (``ovla_data.boxes``) and each template
quantises them in its own coordinate system (the ``coords`` key of its file):

``norm1000`` (qwen2-vl, qwen3-vl, internvl)
    ``round(v / size * 1000)`` clamped to [0, 1000]; back: ``q / 1000 * size``.
``qwen25_resized_px`` (qwen2.5-vl)
    pixels on the image as ``smart_resize`` resizes it: ``round(v / size * resized)`` clamped to
    [0, resized], per axis; back: ``q / resized * size``. ``min_pixels``/``max_pixels`` choose the
    resize (defaults from the file: 3136 and 12845056, Qwen's); other templates ignore them.
``loc1024`` (paligemma)
    ``round(v / size * 1023)`` clamped to [0, 1023], as big_vision's ``tf.round(bbox * 1023)``;
    back: ``q / 1023 * size``.
``loc1000_floor`` (florence-2)
    ``floor(v * 1000 / size)`` clamped to [0, 999], Florence-2's ``BoxQuantizer('floor')``
    (upstream divides by ``size / 1000`` in float32; ``v * 1000 / size`` is the same number
    except within float error of a bin edge, where it is the exact one); back: the bin centre
    ``(q + 0.5) * size / 1000``, as Florence-2's dequantiser.

Every ``round`` is round-half-to-even on the float64 value (``np.rint``, the same as Python's
``round()`` used by Qwen's scripts, and TensorFlow's ``tf.round``).

Object names are checked (``check_object_name``) before they reach any template: special tokens
of any template, chat-template tokens ``<|...|>``, newlines and control characters are refused,
so a name cannot poison a training set or break parsing the answer back.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import random
import re
import tomllib
import unicodedata
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data import boxes as _boxes
from ovla_data._resources import templates_dir
from ovla_data.errors import (
    BoxError,
    InvalidObjectNameError,
    TemplateError,
    UnknownTemplateError,
)

__all__ = [
    "DEFAULT_TEMPLATE",
    "COORD_SYSTEMS",
    "GroundingTemplate",
    "InstructionMatch",
    "ParsedBox",
    "check_object_name",
    "get_template",
    "list_tasks",
    "list_templates",
    "parse_grounding",
    "parse_instruction",
    "quantize_boxes",
    "dequantize_boxes",
    "render_grounding",
    "render_instruction",
    "render_question",
    "smart_resize",
]

DEFAULT_TEMPLATE = "qwen2-vl"
"""The grounding format of the ObjectVLA paper."""

COORD_SYSTEMS = ("norm1000", "qwen25_resized_px", "loc1024", "loc1000_floor")
"""The coordinate systems a grounding template may declare (its ``coords`` key)."""

QWEN_MAX_RATIO = 200
"""smart_resize refuses images whose long side is more than 200 times the short side."""

_QUESTIONS_FILE = "questions.toml"
_INSTRUCTIONS_FILE = "instructions.toml"
_CHAT_TOKEN = re.compile(r"<\|.*?\|>")
_BOX_KEYS = ("x1", "y1", "x2", "y2")
_FENCE = re.compile(r"\A```(?:json)?\s*(?P<body>.*?)\s*```\Z", re.DOTALL)
_REFUSED_CATEGORIES = {
    "Cc": "control character",
    "Cf": "invisible format character",
    "Cs": "lone surrogate",
    "Zl": "line separator",
    "Zp": "paragraph separator",
}


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class GroundingTemplate:
    """One grounding format, as loaded from ``templates/<name>.toml``."""

    name: str
    description: str
    source: str
    coords: str
    layout: str  # "text" or "json"
    path: Path
    # layout "text"
    answer: str = ""
    box: str = ""
    box_separator: str = ""
    answer_regex: re.Pattern[str] | None = None
    box_regex: re.Pattern[str] | None = None
    # layout "json"
    box_key: str = "bbox_2d"
    label_key: str = "label"
    ensure_ascii: bool = False
    strip_code_fence: bool = True
    # coords "qwen25_resized_px"
    factor: int | None = None
    min_pixels: int | None = None
    max_pixels: int | None = None
    # what object names may never contain
    special_tokens: tuple[str, ...] = ()
    token_patterns: tuple[re.Pattern[str], ...] = ()


@dataclass(frozen=True)
class ParsedBox:
    """One box read back from a rendered answer.

    ``coords`` are the integers as written, in the template's own units, always in
    ``(x1, y1, x2, y2)`` order (also for y-first formats such as PaliGemma); ``xyxy`` is the box
    mapped back to float pixels on the original image (exact up to the quantisation step).
    """

    object: str
    coords: tuple[int, int, int, int]
    xyxy: tuple[float, float, float, float]


@dataclass(frozen=True)
class InstructionMatch:
    """A robot instruction recognised by ``parse_instruction``: its task name and object."""

    task: str
    object: str


# --------------------------------------------------------------------------- loading


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise TemplateError(f"{path}: not valid TOML: {exc}") from None


def _require(data: Mapping[str, Any], key: str, kind: type, where: str) -> Any:
    if key not in data:
        raise TemplateError(f"{where}: missing key {key!r}")
    value = data[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise TemplateError(f"{where}: {key!r} must be {kind.__name__}, got {value!r}")
    return value


def _no_unknown_keys(data: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise TemplateError(f"{where}: unknown keys {unknown}; allowed: {sorted(allowed)}")


def _compile(pattern: str, groups: set[str], where: str) -> re.Pattern[str]:
    try:
        rx = re.compile(pattern)
    except re.error as exc:
        raise TemplateError(f"{where}: bad regex {pattern!r}: {exc}") from None
    missing = groups - set(rx.groupindex)
    if missing:
        raise TemplateError(f"{where}: regex {pattern!r} lacks groups {sorted(missing)}")
    return rx


def _load_grounding(path: Path, data: dict[str, Any]) -> GroundingTemplate:
    where = str(path)
    _no_unknown_keys(
        data,
        {"kind", "name", "description", "source", "coords", "layout"}
        | {"text", "parse", "json", "resize", "tokens"},
        where,
    )
    name = _require(data, "name", str, where)
    if name != path.stem:
        raise TemplateError(f"{where}: name {name!r} differs from the file name {path.stem!r}")
    coords = _require(data, "coords", str, where)
    if coords not in COORD_SYSTEMS:
        raise TemplateError(f"{where}: coords {coords!r} is not one of {list(COORD_SYSTEMS)}")
    layout = _require(data, "layout", str, where)
    fields: dict[str, Any] = {
        "name": name,
        "description": _require(data, "description", str, where),
        "source": _require(data, "source", str, where),
        "coords": coords,
        "layout": layout,
        "path": path,
    }
    if layout == "text":
        text = _require(data, "text", dict, where)
        parse = _require(data, "parse", dict, where)
        _no_unknown_keys(text, {"answer", "box", "box_separator"}, f"{where} [text]")
        _no_unknown_keys(parse, {"answer", "box"}, f"{where} [parse]")
        answer = _require(text, "answer", str, f"{where} [text]")
        box = _require(text, "box", str, f"{where} [text]")
        answer_rx = _compile(_require(parse, "answer", str, where), {"boxes"}, f"{where} [parse]")
        box_rx = _compile(_require(parse, "box", str, where), set(_BOX_KEYS), f"{where} [parse]")
        if ("object" in answer_rx.groupindex) == ("object" in box_rx.groupindex):
            raise TemplateError(
                f"{where} [parse]: exactly one of the answer and box regexes needs an object group"
            )
        fields.update(
            answer=answer,
            box=box,
            box_separator=_require(text, "box_separator", str, f"{where} [text]"),
            answer_regex=answer_rx,
            box_regex=box_rx,
        )
    elif layout == "json":
        js = _require(data, "json", dict, where)
        w = f"{where} [json]"
        _no_unknown_keys(js, {"box_key", "label_key", "ensure_ascii", "strip_code_fence"}, w)
        fields.update(
            box_key=_require(js, "box_key", str, w),
            label_key=_require(js, "label_key", str, w),
            ensure_ascii=_require(js, "ensure_ascii", bool, w),
            strip_code_fence=_require(js, "strip_code_fence", bool, w),
        )
    else:
        raise TemplateError(f"{where}: layout {layout!r} is not 'text' or 'json'")
    if coords == "qwen25_resized_px":
        rs = _require(data, "resize", dict, where)
        w = f"{where} [resize]"
        _no_unknown_keys(rs, {"factor", "min_pixels", "max_pixels"}, w)
        fields.update(
            factor=_require(rs, "factor", int, w),
            min_pixels=_require(rs, "min_pixels", int, w),
            max_pixels=_require(rs, "max_pixels", int, w),
        )
    tokens = data.get("tokens", {})
    _no_unknown_keys(tokens, {"literal", "patterns"}, f"{where} [tokens]")
    fields["special_tokens"] = tuple(tokens.get("literal", ()))
    fields["token_patterns"] = tuple(
        _compile(p, set(), f"{where} [tokens]") for p in tokens.get("patterns", ())
    )
    return GroundingTemplate(**fields)


@functools.cache
def _grounding_templates() -> dict[str, GroundingTemplate]:
    found: dict[str, GroundingTemplate] = {}
    for path in sorted(templates_dir().glob("*.toml")):
        data = _read_toml(path)
        if data.get("kind") == "grounding":
            found[path.stem] = _load_grounding(path, data)
    return found


def list_templates() -> list[str]:
    """Names of the grounding templates that ship with ovla-data, sorted."""
    return sorted(_grounding_templates())


def get_template(name: str) -> GroundingTemplate:
    """The grounding template called ``name`` (loaded once, then cached).

    Raises ``UnknownTemplateError`` naming the available templates.
    """
    templates = _grounding_templates()
    try:
        return templates[name]
    except (KeyError, TypeError):
        raise UnknownTemplateError(
            f"unknown grounding template {name!r}; available: {', '.join(sorted(templates))}"
        ) from None


def _resolve(template: str | GroundingTemplate) -> GroundingTemplate:
    return template if isinstance(template, GroundingTemplate) else get_template(template)


# --------------------------------------------------------------------------- object names


@functools.cache
def _name_rules() -> tuple[tuple[tuple[str, str], ...], tuple[tuple[re.Pattern[str], str], ...]]:
    literal: dict[str, str] = {}
    patterns: list[tuple[re.Pattern[str], str]] = [(_CHAT_TOKEN, "chat template")]
    for tpl in _grounding_templates().values():
        for token in tpl.special_tokens:
            literal.setdefault(token, tpl.name)
        patterns.extend((rx, tpl.name) for rx in tpl.token_patterns)
    return tuple(literal.items()), tuple(patterns)


def check_object_name(name: str) -> str:
    """Return ``name`` without surrounding whitespace, or raise ``InvalidObjectNameError``.

    Refused (one-line message with ``repr(name)`` and the offending part): a non-string, an empty
    or whitespace-only name; a newline, tab or other control character (Unicode category Cc),
    an invisible format character (Cf: zero-width space and joiners, bidi overrides, BOM), a
    lone surrogate (Cs) or a line/paragraph separator (Zl, Zp); any special token declared by
    any template file (``[tokens] literal`` and ``patterns``: ``<ref>``, ``<box>``, ``<image>``,
    ``<loc0042>``, ``<loc_42>``, ...), and anything shaped like a chat-template token ``<|...|>``.
    Leading and trailing spaces are stripped rather than refused. Other punctuation, ``"``
    and ``<`` included, is allowed: every template renders and parses it back unchanged.
    """
    if not isinstance(name, str):
        raise InvalidObjectNameError(f"object name must be a string, got {name!r}")
    for ch in name:
        category = unicodedata.category(ch)
        if category in _REFUSED_CATEGORIES:
            what = "a newline" if ch in "\n\r" else f"a {_REFUSED_CATEGORIES[category]}"
            raise InvalidObjectNameError(
                f"object name {name!r} contains {what} (U+{ord(ch):04X}); names must be one line"
                " of visible text"
            )
    stripped = name.strip()
    if not stripped:
        raise InvalidObjectNameError(f"object name {name!r} is empty")
    literal, patterns = _name_rules()
    for token, owner in literal:
        if token in stripped:
            raise InvalidObjectNameError(
                f"object name {name!r} contains the special token {token!r} ({owner}); remove it"
            )
    for rx, owner in patterns:
        found = rx.search(stripped)
        if found:
            raise InvalidObjectNameError(
                f"object name {name!r} contains the special token {found.group(0)!r} ({owner});"
                " remove it"
            )
    return stripped


# --------------------------------------------------------------------------- coordinates


def smart_resize(
    height: int,
    width: int,
    factor: int = 28,
    min_pixels: int = 3136,
    max_pixels: int = 12845056,
) -> tuple[int, int]:
    """The ``(height, width)`` Qwen2-VL/2.5-VL resize an image to, as ``qwen_vl_utils`` does.

    Both sides become multiples of ``factor`` with ``min_pixels <= h * w <= max_pixels`` and the
    aspect ratio kept as closely as possible. This is the published algorithm
    (``qwen_vl_utils.vision_process.smart_resize`` of the Qwen2.5-VL release, also
    ``transformers``' ``Qwen2VLImageProcessor``), float for float: sides are first rounded to the
    nearest multiple (at least ``factor``); if the area is too large both are scaled by
    ``beta = sqrt(h * w / max_pixels)`` and floored to a multiple (at least ``factor``, the
    Qwen2.5-VL fix of the Qwen2-VL code, which could return 0); if too small, scaled by
    ``sqrt(min_pixels / (h * w))`` and ceiled. An aspect ratio above 200 raises
    ``TemplateError`` (Qwen raises ``ValueError``).

    Examples:
        >>> smart_resize(480, 640)
        (476, 644)
        >>> smart_resize(3024, 4032)
        (3024, 4032)
    """
    for label, value in (("height", height), ("width", width)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            raise BoxError(f"image {label} must be a positive integer, got {value!r}")
    if max(height, width) / min(height, width) > QWEN_MAX_RATIO:
        raise TemplateError(
            f"a {width}x{height} image is too thin for Qwen's smart_resize: aspect ratio "
            f"{max(height, width) / min(height, width):.1f} > {QWEN_MAX_RATIO}"
        )
    if min_pixels > max_pixels:
        raise TemplateError(f"min_pixels {min_pixels} is larger than max_pixels {max_pixels}")
    h_bar = max(factor, round(height / factor) * factor)
    w_bar = max(factor, round(width / factor) * factor)
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return int(h_bar), int(w_bar)


def _check_image_size(width: Any, height: Any) -> tuple[int, int]:
    for label, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            raise BoxError(f"image {label} must be a positive integer, got {value!r}")
    return int(width), int(height)


def _scales(
    tpl: GroundingTemplate, width: int, height: int, min_pixels: int | None, max_pixels: int | None
) -> np.ndarray:
    """Per-axis scale ``s`` of the template's units (``q ~ v / size * s``), as (x, y, x, y)."""
    if tpl.coords == "qwen25_resized_px":
        assert tpl.factor is not None and tpl.min_pixels is not None and tpl.max_pixels is not None
        h_bar, w_bar = smart_resize(
            height,
            width,
            factor=tpl.factor,
            min_pixels=tpl.min_pixels if min_pixels is None else min_pixels,
            max_pixels=tpl.max_pixels if max_pixels is None else max_pixels,
        )
        return np.array([w_bar, h_bar, w_bar, h_bar], dtype=np.float64)
    scale = {"norm1000": 1000.0, "loc1024": 1023.0, "loc1000_floor": 1000.0}[tpl.coords]
    return np.full(4, scale)


def _limits(tpl: GroundingTemplate, scales: np.ndarray) -> np.ndarray:
    """Largest value each coordinate may take in the template's units, as (x, y, x, y)."""
    return scales - 1 if tpl.coords == "loc1000_floor" else scales


def quantize_boxes(
    template: str | GroundingTemplate,
    xyxy: Any,
    width: int,
    height: int,
    *,
    min_pixels: int | None = None,
    max_pixels: int | None = None,
) -> np.ndarray:
    """Pixel xyxy ``(4,)`` or ``(N, 4)`` to the template's integer units (int64, same shape).

    No validation beyond finiteness (``render_grounding`` validates); see the module docstring
    for each coordinate system.
    """
    tpl = _resolve(template)
    width, height = _check_image_size(width, height)
    arr = np.asarray(xyxy, dtype=np.float64)
    if tpl.coords == "norm1000":
        return _boxes.xyxy_to_norm1000(arr, width, height)
    if not np.all(np.isfinite(arr)):
        raise BoxError(f"cannot quantise a box that is not finite: {arr.tolist()}")
    sizes = np.array([width, height, width, height], dtype=np.float64)
    scales = _scales(tpl, width, height, min_pixels, max_pixels)
    if tpl.coords == "loc1000_floor":
        q = np.floor(arr * scales / sizes)
    else:
        q = np.rint(arr / sizes * scales)
    return np.clip(q, 0, _limits(tpl, scales)).astype(np.int64)


def dequantize_boxes(
    template: str | GroundingTemplate,
    coords: Any,
    width: int,
    height: int,
    *,
    min_pixels: int | None = None,
    max_pixels: int | None = None,
) -> np.ndarray:
    """The template's integer units back to float pixel xyxy on the original image."""
    tpl = _resolve(template)
    width, height = _check_image_size(width, height)
    q = np.asarray(coords, dtype=np.float64)
    if tpl.coords == "norm1000":
        return _boxes.norm1000_to_xyxy(q, width, height)
    sizes = np.array([width, height, width, height], dtype=np.float64)
    scales = _scales(tpl, width, height, min_pixels, max_pixels)
    if tpl.coords == "loc1000_floor":
        q = q + 0.5
    return q / scales * sizes


# --------------------------------------------------------------------------- grounding


def render_grounding(
    template: str | GroundingTemplate,
    object_name: str,
    boxes: Any,
    width: int,
    height: int,
    *,
    min_pixels: int | None = None,
    max_pixels: int | None = None,
) -> str:
    """The answer string that grounds ``object_name`` at ``boxes`` in the template's format.

    ``boxes`` are float pixel xyxy on the original ``width`` x ``height`` image, one ``(4,)`` or
    several ``(N, 4)`` (all of the same object). Invalid boxes raise ``BoxError`` (they are
    refused, not clipped) and bad names ``InvalidObjectNameError`` (see ``check_object_name``).

    Examples:
        >>> render_grounding("qwen2-vl", "apple", [64, 48, 320, 240], 640, 480)
        '<|object_ref_start|>apple<|object_ref_end|><|box_start|>(100,100),(500,500)<|box_end|>'
    """
    tpl = _resolve(template)
    name = check_object_name(object_name)
    width, height = _check_image_size(width, height)
    arr = np.atleast_2d(_boxes.check_xyxy(boxes, width, height))
    if len(arr) == 0:
        raise BoxError("render_grounding needs at least one box, got none")
    q = quantize_boxes(tpl, arr, width, height, min_pixels=min_pixels, max_pixels=max_pixels)
    rows = [dict(zip(_BOX_KEYS, map(int, row), strict=True)) for row in q.tolist()]
    if tpl.layout == "json":
        items = [{tpl.box_key: [r[k] for k in _BOX_KEYS], tpl.label_key: name} for r in rows]
        return json.dumps(items, ensure_ascii=tpl.ensure_ascii)
    joined = tpl.box_separator.join(tpl.box.format(object=name, **r) for r in rows)
    return tpl.answer.format(object=name, boxes=joined)


def _parse_text(tpl: GroundingTemplate, text: str) -> list[tuple[str, list[int]]]:
    assert tpl.answer_regex is not None and tpl.box_regex is not None
    m = tpl.answer_regex.fullmatch(text)
    if m is None:
        raise TemplateError(f"not a {tpl.name} answer: {text!r}")
    shared = m.groupdict().get("object")
    body = m.group("boxes")
    out: list[tuple[str, list[int]]] = []
    pos = 0
    while True:
        b = tpl.box_regex.match(body, pos)
        if b is None:
            raise TemplateError(f"not a {tpl.name} box at {body[pos : pos + 40]!r} in {text!r}")
        obj = shared if shared is not None else b.group("object")
        out.append((obj, [int(b.group(k)) for k in _BOX_KEYS]))
        pos = b.end()
        if pos == len(body):
            return out
        if tpl.box_separator and body.startswith(tpl.box_separator, pos):
            pos += len(tpl.box_separator)
        elif tpl.box_separator:
            raise TemplateError(
                f"expected {tpl.box_separator!r} between {tpl.name} boxes at "
                f"{body[pos : pos + 40]!r} in {text!r}"
            )


def _parse_json(tpl: GroundingTemplate, text: str) -> list[tuple[str, list[int]]]:
    if tpl.strip_code_fence:
        fence = _FENCE.match(text)
        if fence:
            text = fence.group("body")
    try:
        items = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TemplateError(f"not a {tpl.name} answer (invalid JSON: {exc}): {text!r}") from None
    if not isinstance(items, list) or not items:
        raise TemplateError(f"a {tpl.name} answer is a non-empty JSON list: {text!r}")
    out: list[tuple[str, list[int]]] = []
    for item in items:
        if not isinstance(item, dict) or tpl.box_key not in item or tpl.label_key not in item:
            raise TemplateError(
                f"each {tpl.name} item needs {tpl.box_key!r} and {tpl.label_key!r}: {item!r}"
            )
        coords, label = item[tpl.box_key], item[tpl.label_key]
        if (
            not isinstance(coords, list)
            or len(coords) != 4
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in coords)
        ):
            raise TemplateError(f"{tpl.box_key} must be 4 integers, got {coords!r} in {text!r}")
        if not isinstance(label, str):
            raise TemplateError(f"{tpl.label_key} must be a string, got {label!r} in {text!r}")
        out.append((label, list(coords)))
    return out


def parse_grounding(
    template: str | GroundingTemplate,
    text: str,
    width: int,
    height: int,
    *,
    min_pixels: int | None = None,
    max_pixels: int | None = None,
) -> list[ParsedBox]:
    """Read the boxes back from an answer rendered in the template's format.

    Surrounding whitespace is ignored (and, for JSON formats, a ```` ```json ```` fence). Give the
    same ``width``, ``height`` (and ``min_pixels``/``max_pixels``) used to render. Raises
    ``TemplateError`` with a one-line message on malformed text, on coordinates outside the
    template's range, on inverted boxes (``x1 > x2`` or ``y1 > y2``), which no valid box
    renders to, and on object names that ``check_object_name`` refuses (returned stripped).

    Examples:
        >>> text = render_grounding("paligemma", "cup", [10, 20, 110, 220], 640, 480)
        >>> text
        '<loc0043><loc0016><loc0469><loc0176> cup'
        >>> parse_grounding("paligemma", text, 640, 480)[0].coords
        (16, 43, 176, 469)
    """
    tpl = _resolve(template)
    width, height = _check_image_size(width, height)
    if not isinstance(text, str):
        raise TemplateError(f"expected the answer text as a string, got {text!r}")
    stripped = text.strip()
    found = _parse_json(tpl, stripped) if tpl.layout == "json" else _parse_text(tpl, stripped)
    scales = _scales(tpl, width, height, min_pixels, max_pixels)
    limits = _limits(tpl, scales).astype(np.int64).tolist()
    out: list[ParsedBox] = []
    for obj, q in found:
        for value, limit, key in zip(q, limits, _BOX_KEYS, strict=True):
            if not 0 <= value <= limit:
                raise TemplateError(
                    f"{tpl.name} coordinate {key}={value} is outside [0, {limit}] in {text!r}"
                )
        if q[0] > q[2] or q[1] > q[3]:
            raise TemplateError(f"{tpl.name} box {q} has x1 > x2 or y1 > y2 in {text!r}")
        try:
            obj = check_object_name(obj)
        except InvalidObjectNameError as exc:
            raise TemplateError(f"{tpl.name} answer {text!r} names a bad object: {exc}") from None
        px = dequantize_boxes(tpl, q, width, height, min_pixels=min_pixels, max_pixels=max_pixels)
        x1, y1, x2, y2 = (float(v) for v in px)
        out.append(ParsedBox(object=obj, coords=(q[0], q[1], q[2], q[3]), xyxy=(x1, y1, x2, y2)))
    return out


# --------------------------------------------------------------------------- questions


@functools.cache
def _questions() -> tuple[str, tuple[str, ...]]:
    path = templates_dir() / _QUESTIONS_FILE
    data = _read_toml(path)
    _no_unknown_keys(data, {"kind", "default", "pool"}, str(path))
    default = _require(data, "default", str, str(path))
    pool = tuple(_require(data, "pool", list, str(path)))
    for q in (default, *pool):
        if not isinstance(q, str) or q.count("{object}") != 1:
            raise TemplateError(f"{path}: each question needs exactly one {{object}}: {q!r}")
    return default, pool


def _seed_int(seed: int | str | None) -> int | None:
    if seed is None or (isinstance(seed, int) and not isinstance(seed, bool)):
        return seed
    if isinstance(seed, str):
        return int.from_bytes(hashlib.sha256(seed.encode("utf-8")).digest()[:8], "big")
    raise TypeError(f"seed must be an int, a str or None, got {seed!r}")


def render_question(
    object_name: str, *, seed: int | str | None = None, paraphrase: bool = False
) -> str:
    """The question of an image-text grounding pair about ``object_name``.

    By default the ObjectVLA paper's question, ``Detecting the bounding box of {object}.``.
    With ``paraphrase=True`` one question of the pool in ``templates/questions.toml`` (which
    includes the default), drawn with ``random.Random(seed)``: an int seed is used as is, a str
    seed (e.g. the sample id) is hashed with SHA-256, so the same seed gives the same question
    on every machine and run; ``seed=None`` draws from system randomness (not reproducible).

    Examples:
        >>> render_question("apple")
        'Detecting the bounding box of apple.'
    """
    name = check_object_name(object_name)
    default, pool = _questions()
    if not paraphrase:
        return default.replace("{object}", name)
    rng = random.Random(_seed_int(seed))
    return rng.choice(pool).replace("{object}", name)


# --------------------------------------------------------------------------- instructions


@functools.cache
def _tasks() -> dict[str, tuple[str, re.Pattern[str]]]:
    path = templates_dir() / _INSTRUCTIONS_FILE
    data = _read_toml(path)
    _no_unknown_keys(data, {"kind", "tasks"}, str(path))
    tasks: dict[str, tuple[str, re.Pattern[str]]] = {}
    for task, pattern in _require(data, "tasks", dict, str(path)).items():
        if not isinstance(pattern, str) or pattern.count("{object}") != 1:
            raise TemplateError(f"{path}: task {task!r} needs exactly one {{object}}: {pattern!r}")
        before, after = pattern.split("{object}")

        def words(s: str) -> str:
            return r"\s+".join(re.escape(w) for w in s.split(" "))

        rx = re.compile(
            rf"{words(before)}(?P<object>.+?){words(after)}[.!]?", re.IGNORECASE | re.DOTALL
        )
        tasks[task] = (pattern, rx)
    return tasks


def list_tasks() -> list[str]:
    """Names of the robot tasks in ``templates/instructions.toml``, sorted."""
    return sorted(_tasks())


def render_instruction(task: str, object_name: str) -> str:
    """The robot instruction for ``task`` (e.g. ``"pick-from-bin"``) on ``object_name``.

    Examples:
        >>> render_instruction("pick-from-bin", "brown toy cat")
        'pick the brown toy cat from the bin'
    """
    tasks = _tasks()
    if task not in tasks:
        raise UnknownTemplateError(
            f"unknown robot task {task!r}; available: {', '.join(sorted(tasks))}"
        )
    return tasks[task][0].replace("{object}", check_object_name(object_name))


def parse_instruction(text: str) -> InstructionMatch | None:
    """Which task and object an instruction names, or None when no task's pattern matches.

    Matching ignores case and surrounding whitespace, treats runs of whitespace between the
    pattern's words as one space, and allows one trailing ``.`` or ``!`` (so a name that itself
    ends in one loses it when it ends the instruction, as in "move to the Co."). The article is the
    pattern's own ("the"): "pick a cup from the bin" does not match. The object is returned as
    written (stripped); one that ``check_object_name`` refuses makes the text not match. When
    several tasks match, the one with the longest fixed text wins.

    Examples:
        >>> parse_instruction("  Pick the Brown Toy Cat from the bin. ")
        InstructionMatch(task='pick-from-bin', object='Brown Toy Cat')
    """
    if not isinstance(text, str):
        return None
    stripped = text.strip()
    tasks = sorted(_tasks().items(), key=lambda kv: -len(kv[1][0]))
    for task, (_, rx) in tasks:
        m = rx.fullmatch(stripped)
        if m is None:
            continue
        try:
            return InstructionMatch(task=task, object=check_object_name(m.group("object")))
        except InvalidObjectNameError:
            return None
    return None

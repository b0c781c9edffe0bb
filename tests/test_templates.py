"""Tests for ovla_data.templates: grounding formats, smart_resize, names, questions, tasks."""

from __future__ import annotations

import doctest
import math
import re
import subprocess
import sys
from contextlib import nullcontext as does_not_raise
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ovla_data import templates
from ovla_data.errors import (
    BoxError,
    InvalidObjectNameError,
    TemplateError,
    UnknownTemplateError,
)
from ovla_data.templates import (
    DEFAULT_TEMPLATE,
    GroundingTemplate,
    InstructionMatch,
    check_object_name,
    get_template,
    list_tasks,
    list_templates,
    parse_grounding,
    parse_instruction,
    render_grounding,
    render_instruction,
    render_question,
    smart_resize,
)

ALL_TEMPLATES = ["florence-2", "internvl", "paligemma", "qwen2-vl", "qwen2.5-vl", "qwen3-vl"]
APPLE = [64, 48, 320, 240]
SMALL = [32, 24, 96, 72]


def test_docstring_examples_run() -> None:
    result = doctest.testmod(templates)
    assert result.attempted >= 8
    assert result.failed == 0


def test_import_pulls_only_stdlib_and_numpy() -> None:
    code = (
        "import sys, ovla_data.templates, ovla_data.boxes\n"
        "heavy = {'torch', 'cv2', 'trimesh', 'typer', 'pydantic', 'pyarrow', 'transformers'}\n"
        "print(sorted(heavy & {m.split('.')[0] for m in sys.modules}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------- registry


def test_list_templates() -> None:
    assert list_templates() == ALL_TEMPLATES
    assert DEFAULT_TEMPLATE == "qwen2-vl"
    assert DEFAULT_TEMPLATE in list_templates()


@pytest.mark.parametrize("name", ALL_TEMPLATES)
def test_get_template_is_cached_and_declares_coords(name) -> None:
    tpl = get_template(name)
    assert isinstance(tpl, GroundingTemplate)
    assert tpl is get_template(name)
    assert tpl.name == name
    assert tpl.coords in templates.COORD_SYSTEMS
    assert tpl.layout in ("text", "json")
    assert tpl.source and tpl.description


@pytest.mark.parametrize("name", ["qwen2_vl", "Qwen2-VL", "", "gpt-4o", None])
def test_unknown_template_lists_the_available_ones(name) -> None:
    with pytest.raises(UnknownTemplateError, match="available: florence-2, internvl, paligemma"):
        get_template(name)
    with pytest.raises(UnknownTemplateError):
        render_grounding(name, "apple", APPLE, 640, 480)


# --------------------------------------------------------------------------- golden strings

GOLDEN_SINGLE = {
    "qwen2-vl": (
        "<|object_ref_start|>apple<|object_ref_end|><|box_start|>(100,100),(500,500)<|box_end|>"
    ),
    "qwen2.5-vl": '[{"bbox_2d": [64, 48, 322, 238], "label": "apple"}]',
    "qwen3-vl": '[{"bbox_2d": [100, 100, 500, 500], "label": "apple"}]',
    "internvl": "<ref>apple</ref><box>[[100, 100, 500, 500]]</box>",
    # 240 / 480 * 1023 = 511.5 exactly: round half to even gives 512
    "paligemma": "<loc0102><loc0102><loc0512><loc0512> apple",
    "florence-2": "apple<loc_100><loc_100><loc_500><loc_500>",
}

GOLDEN_MULTI = {
    "qwen2-vl": (
        "<|object_ref_start|>apple<|object_ref_end|>"
        "<|box_start|>(100,100),(500,500)<|box_end|><|box_start|>(50,50),(150,150)<|box_end|>"
    ),
    "qwen2.5-vl": (
        '[{"bbox_2d": [64, 48, 322, 238], "label": "apple"}, '
        '{"bbox_2d": [32, 24, 97, 71], "label": "apple"}]'
    ),
    "qwen3-vl": (
        '[{"bbox_2d": [100, 100, 500, 500], "label": "apple"}, '
        '{"bbox_2d": [50, 50, 150, 150], "label": "apple"}]'
    ),
    "internvl": "<ref>apple</ref><box>[[100, 100, 500, 500], [50, 50, 150, 150]]</box>",
    "paligemma": (
        "<loc0102><loc0102><loc0512><loc0512> apple ; <loc0051><loc0051><loc0153><loc0153> apple"
    ),
    "florence-2": (
        "apple<loc_100><loc_100><loc_500><loc_500>apple<loc_50><loc_50><loc_150><loc_150>"
    ),
}


@pytest.mark.parametrize("name", ALL_TEMPLATES)
def test_golden_single_box(name) -> None:
    text = render_grounding(name, "apple", APPLE, 640, 480)
    assert text == GOLDEN_SINGLE[name]
    assert render_grounding(get_template(name), "apple", np.array([APPLE]), 640, 480) == text


@pytest.mark.parametrize("name", ALL_TEMPLATES)
def test_golden_multi_box(name) -> None:
    assert render_grounding(name, "apple", [APPLE, SMALL], 640, 480) == GOLDEN_MULTI[name]


@pytest.mark.parametrize("name", ALL_TEMPLATES)
def test_golden_parse_back(name) -> None:
    parsed = parse_grounding(name, GOLDEN_MULTI[name], 640, 480)
    assert [p.object for p in parsed] == ["apple", "apple"]
    for p, box in zip(parsed, [APPLE, SMALL], strict=True):
        assert all(isinstance(v, int) for v in p.coords)
        np.testing.assert_allclose(p.xyxy, box, atol=640 / 1000)


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("qwen2-vl", "<|object_ref_start|>cup<|object_ref_end|><|box_start|>(0,0),(1000,1000)"),
        ("qwen2.5-vl", '[{"bbox_2d": [0, 0, 644, 476], "label": "cup"}]'),
        ("paligemma", "<loc0000><loc0000><loc1023><loc1023> cup"),
        ("florence-2", "cup<loc_0><loc_0><loc_999><loc_999>"),  # Florence clamps to 999
    ],
)
def test_golden_whole_image(name, expected) -> None:
    assert render_grounding(name, "cup", [0, 0, 640, 480], 640, 480).startswith(expected)


def test_paligemma_coords_are_reported_x_first() -> None:
    (p,) = parse_grounding("paligemma", "<loc0010><loc0020><loc0030><loc0040> cup", 1023, 1023)
    assert p.coords == (20, 10, 40, 30)
    assert p.xyxy == (20.0, 10.0, 40.0, 30.0)


def test_json_keeps_unicode_and_escapes_quotes() -> None:
    text = render_grounding("qwen3-vl", '玩具猫 "big"', APPLE, 640, 480)
    assert text == '[{"bbox_2d": [100, 100, 500, 500], "label": "玩具猫 \\"big\\""}]'
    assert parse_grounding("qwen3-vl", text, 640, 480)[0].object == '玩具猫 "big"'


def test_qwen25_uses_min_and_max_pixels() -> None:
    # smart_resize(480, 640, max_pixels=100352) == (252, 364)
    text = render_grounding("qwen2.5-vl", "apple", APPLE, 640, 480, max_pixels=100352)
    assert text == '[{"bbox_2d": [36, 25, 182, 126], "label": "apple"}]'
    (p,) = parse_grounding("qwen2.5-vl", text, 640, 480, max_pixels=100352)
    assert p.coords == (36, 25, 182, 126)
    np.testing.assert_allclose(p.xyxy, APPLE, atol=640 / 364)
    # templates whose coordinates do not depend on the resize ignore the arguments
    unaffected = render_grounding("qwen2-vl", "apple", APPLE, 640, 480, max_pixels=100352)
    assert unaffected == GOLDEN_SINGLE["qwen2-vl"]


@pytest.mark.parametrize(
    ("boxes", "width", "height", "expectation"),
    [
        (APPLE, 640, 480, does_not_raise()),
        ([0, 0, 640.0004, 480], 640, 480, does_not_raise()),  # edge tolerance
        ([0, 0, 641, 480], 640, 480, pytest.raises(BoxError, match="outside the 640x480 image")),
        ([10, 0, 5, 10], 640, 480, pytest.raises(BoxError, match="x1 > x2")),
        ([5, 5, 5, 10], 640, 480, pytest.raises(BoxError, match="zero area")),
        ([float("nan"), 0, 5, 10], 640, 480, pytest.raises(BoxError, match="not finite")),
        (np.zeros((0, 4)), 640, 480, pytest.raises(BoxError, match="at least one box")),
        ([1, 2, 3], 640, 480, pytest.raises(BoxError, match="shape")),
        (APPLE, 640.0, 480, pytest.raises(BoxError, match="width must be a positive integer")),
        (APPLE, 640, 0, pytest.raises(BoxError, match="height must be a positive integer")),
        (APPLE, True, 480, pytest.raises(BoxError, match="width")),
    ],
)
@pytest.mark.parametrize("name", ALL_TEMPLATES)
def test_render_refuses_bad_boxes(name, boxes, width, height, expectation) -> None:
    with expectation:
        render_grounding(name, "apple", boxes, width, height)


@pytest.mark.parametrize("name", ALL_TEMPLATES)
def test_render_checks_the_object_name(name) -> None:
    with pytest.raises(InvalidObjectNameError):
        render_grounding(name, "a<|box_end|>b", APPLE, 640, 480)
    assert render_grounding(name, "  apple ", APPLE, 640, 480) == GOLDEN_SINGLE[name]


# --------------------------------------------------------------------------- round trips


def _expected_coords(name: str, px: list[float], width: int, height: int) -> list[int]:
    """The quantisation each template documents, written out independently per coordinate."""
    coords = get_template(name).coords
    h_bar, w_bar = smart_resize(height, width)
    out = []
    for v, size, resized in zip(px, (width, height) * 2, (w_bar, h_bar) * 2, strict=True):
        if coords == "norm1000":
            out.append(min(1000, max(0, round(v / size * 1000))))
        elif coords == "qwen25_resized_px":
            out.append(min(resized, max(0, round(v / size * resized))))
        elif coords == "loc1024":
            out.append(min(1023, max(0, round(v / size * 1023))))
        elif coords == "loc1000_floor":
            out.append(min(999, max(0, math.floor(v * 1000 / size))))
        else:  # pragma: no cover
            raise AssertionError(coords)
    return out


def _step(name: str, width: int, height: int) -> np.ndarray:
    """One quantisation step in pixels, per coordinate."""
    coords = get_template(name).coords
    if coords == "qwen25_resized_px":
        h_bar, w_bar = smart_resize(height, width)
        scale = np.array([w_bar, h_bar, w_bar, h_bar], dtype=float)
    else:
        scale = np.full(4, 1023.0 if coords == "loc1024" else 1000.0)
    return np.array([width, height, width, height]) / scale


names = st.text(
    alphabet=st.sampled_from(list("abcXYZ 019-_'\".,;:()[]{}<>|/\\&") + ["猫", "é", "ß"]),
    min_size=1,
    max_size=20,
)
image_side = st.integers(32, 4000)
unit = st.floats(0, 1, allow_nan=False)


@pytest.mark.parametrize("name", ALL_TEMPLATES)
@settings(max_examples=150, deadline=None)
@given(
    width=image_side,
    height=image_side,
    fractions=st.lists(st.tuples(unit, unit, unit, unit), min_size=1, max_size=3),
    object_name=names,
)
def test_render_parse_round_trip(name, width, height, fractions, object_name) -> None:
    try:
        clean = check_object_name(object_name)
    except InvalidObjectNameError:
        assume(False)
    rows = []
    for fx1, fy1, fx2, fy2 in fractions:
        x1, x2 = sorted((fx1 * width, fx2 * width))
        y1, y2 = sorted((fy1 * height, fy2 * height))
        assume(x1 < x2 and y1 < y2)
        rows.append([x1, y1, x2, y2])
    text = render_grounding(name, object_name, rows, width, height)
    parsed = parse_grounding(name, text, width, height)
    assert len(parsed) == len(rows)
    step = _step(name, width, height)
    for p, px in zip(parsed, rows, strict=True):
        assert p.object == clean
        assert list(p.coords) == _expected_coords(name, px, width, height)
        # back within one quantisation step (in fact within half of one)
        assert np.all(np.abs(np.array(p.xyxy) - px) <= step / 2 + 1e-9)


# --------------------------------------------------------------------------- parse errors

MALFORMED = [
    ("qwen2-vl", ""),
    ("qwen2-vl", "apple"),
    ("qwen2-vl", "<|object_ref_start|>apple<|object_ref_end|>"),
    ("qwen2-vl", "<|object_ref_start|>apple<|object_ref_end|><|box_start|>(1,2),(3)<|box_end|>"),
    ("qwen2-vl", "<|object_ref_start|>a<|object_ref_end|><|box_start|>(1, 2),(3, 4)<|box_end|>"),
    ("qwen2-vl", "<|object_ref_start|>a<|object_ref_end|><|box_start|>(1,2),(3,1001)<|box_end|>"),
    ("qwen2-vl", "<|object_ref_start|>a<|object_ref_end|><|box_start|>(9,2),(3,4)<|box_end|>"),
    ("qwen2-vl", "<|object_ref_start|>a<|object_ref_end|><|box_start|>(1,2),(3,4)<|box_end|>x"),
    ("qwen2.5-vl", "not json"),
    ("qwen2.5-vl", "[]"),
    ("qwen2.5-vl", '{"bbox_2d": [1, 2, 3, 4], "label": "a"}'),
    ("qwen2.5-vl", '[{"bbox_2d": [1, 2, 3], "label": "a"}]'),
    ("qwen2.5-vl", '[{"bbox_2d": [1.5, 2, 3, 4], "label": "a"}]'),
    ("qwen2.5-vl", '[{"bbox_2d": [true, 2, 3, 4], "label": "a"}]'),
    ("qwen2.5-vl", '[{"bbox": [1, 2, 3, 4], "label": "a"}]'),
    ("qwen2.5-vl", '[{"bbox_2d": [1, 2, 3, 4], "label": 7}]'),
    ("qwen2.5-vl", '[{"bbox_2d": [0, 0, 645, 10], "label": "a"}]'),  # resized width is 644
    ("qwen3-vl", '[{"bbox_2d": [0, 0, 1001, 10], "label": "a"}]'),
    ("qwen3-vl", '["a"]'),
    ("internvl", "<ref>a</ref><box>[[1, 2, 3, 4]</box>"),
    ("internvl", "<ref>a</ref><box>[[1, 2, 3, 4][5, 6, 7, 8]]</box>"),
    ("internvl", "<ref>a</ref>[[1, 2, 3, 4]]"),
    ("paligemma", "<loc0001><loc0002><loc0003> a"),
    ("paligemma", "<loc0001><loc0002><loc0003><loc1024> a"),
    ("paligemma", "<loc0001><loc0002><loc0003><loc0004>a"),
    ("paligemma", "<loc0001><loc0002><loc0003><loc0004> a ;<loc0001><loc0002><loc0003><loc0004> a"),
    ("paligemma", "x ; y"),
    ("paligemma", "<loc0001><loc0002><loc0003><loc0004>  "),
    ("qwen2-vl", "<|object_ref_start|>a<ref><|object_ref_end|><|box_start|>(1,2),(3,4)<|box_end|>"),
    ("qwen3-vl", '[{"bbox_2d": [1, 2, 3, 4], "label": "cup\\n"}]'),
    ("florence-2", "apple"),
    ("florence-2", "<loc_1><loc_2><loc_3><loc_4>"),
    ("florence-2", "apple<loc_1><loc_2><loc_3><loc_1000>"),
    ("florence-2", "apple<loc_1><loc_2><loc_3><loc_4>trailing"),
]


@pytest.mark.parametrize(("name", "text"), MALFORMED)
def test_malformed_answers_raise_one_line_errors(name, text) -> None:
    with pytest.raises(TemplateError) as raised:
        parse_grounding(name, text, 640, 480)
    assert "\n" not in str(raised.value)


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("qwen2-vl", "\n " + GOLDEN_SINGLE["qwen2-vl"] + "\n"),
        ("qwen2.5-vl", "```json\n" + GOLDEN_SINGLE["qwen2.5-vl"] + "\n```"),
        ("qwen2.5-vl", '[\n\t{"bbox_2d": [64, 48, 322, 238], "label": "apple"}\n]'),
        ("qwen3-vl", "```\n" + GOLDEN_SINGLE["qwen3-vl"] + "\n```\n"),
    ],
)
def test_parse_tolerates_whitespace_and_code_fences(name, text) -> None:
    (p,) = parse_grounding(name, text, 640, 480)
    assert p.object == "apple"


def test_parse_needs_a_string() -> None:
    with pytest.raises(TemplateError, match="string"):
        parse_grounding("qwen2-vl", None, 640, 480)  # type: ignore[arg-type]


def test_florence_and_paligemma_read_different_objects_per_box() -> None:
    text = "cup<loc_1><loc_2><loc_3><loc_4>a<b<loc_5><loc_6><loc_7><loc_8>"
    assert [p.object for p in parse_grounding("florence-2", text, 100, 100)] == ["cup", "a<b"]
    text = (
        "<loc0001><loc0002><loc0003><loc0004> salt ; pepper ; "
        "<loc0005><loc0006><loc0007><loc0008> b"
    )
    objects = [p.object for p in parse_grounding("paligemma", text, 100, 100)]
    assert objects == ["salt ; pepper", "b"]


# --------------------------------------------------------------------------- smart_resize


@pytest.mark.parametrize(
    ("height", "width", "kwargs", "expected"),
    [
        # phones: 3024 and 4032 are multiples of 28; 12192768 px <= 12845056
        (3024, 4032, {}, (3024, 4032)),
        (4032, 3024, {}, (4032, 3024)),
        (3000, 4000, {}, (2996, 4004)),  # 107.14 -> 107, 142.86 -> 143
        (4000, 3000, {}, (4004, 2996)),
        # robot cameras
        (480, 640, {}, (476, 644)),  # 17.14 -> 17, 22.86 -> 23
        (720, 1280, {}, (728, 1288)),  # 25.71 -> 26, 45.71 -> 46
        (1080, 1920, {}, (1092, 1932)),  # 38.57 -> 39, 68.57 -> 69
        # too small: scaled up by sqrt(min_pixels / area), then ceiled
        (1, 1, {}, (56, 56)),  # beta = 56
        (27, 27, {}, (56, 56)),  # 27 * (56/27) / 28 == 2.0
        (10, 10, {}, (56, 56)),  # beta = 5.6
        (28, 28, {}, (56, 56)),
        (56, 56, {}, (56, 56)),  # exactly min_pixels
        (20, 60, {}, (56, 112)),  # ceil(1.155) = 2, ceil(3.464) = 4
        # thin but allowed: aspect ratio exactly 200
        (28, 5600, {}, (28, 5600)),
        (1, 200, {}, (28, 196)),  # height max(28, 0); 200 / 28 = 7.14 -> 7
        # too large: scaled down by sqrt(area / max_pixels), then floored
        (8000, 6000, {}, (4116, 3080)),  # 147.80 -> 147, 110.85 -> 110
        (480, 640, {"max_pixels": 100352}, (252, 364)),  # 9.80 -> 9, 13.06 -> 13
        (100, 20000, {"max_pixels": 100000}, (28, 4452)),  # floor gives 0: clamped to factor
        (480, 640, {"min_pixels": 1003520}, (868, 1176)),  # ceil(30.98), ceil(41.31)
        (480, 640, {"factor": 14}, (476, 644)),  # 34.29 -> 34, 45.71 -> 46
    ],
)
def test_smart_resize_golden(height, width, kwargs, expected) -> None:
    h, w = smart_resize(height, width, **kwargs)
    assert (h, w) == expected
    factor = kwargs.get("factor", 28)
    assert h % factor == 0 and w % factor == 0
    assert isinstance(h, int) and isinstance(w, int)


@pytest.mark.parametrize(
    ("height", "width", "kwargs", "expectation"),
    [
        (13, 7000, {}, pytest.raises(TemplateError, match=r"aspect ratio 538\.5 > 200")),
        (3000, 9, {}, pytest.raises(TemplateError, match=r"aspect ratio 333\.3 > 200")),
        (10, 2001, {}, pytest.raises(TemplateError, match="too thin")),
        (10, 2000, {}, does_not_raise()),
        (0, 10, {}, pytest.raises(BoxError, match="height must be a positive integer")),
        (10, 10.0, {}, pytest.raises(BoxError, match="width must be a positive integer")),
        (480, 640, {"min_pixels": 10, "max_pixels": 5}, pytest.raises(TemplateError)),
    ],
)
def test_smart_resize_errors(height, width, kwargs, expectation) -> None:
    with expectation:
        smart_resize(height, width, **kwargs)


def test_qwen25_refuses_too_thin_images() -> None:
    with pytest.raises(TemplateError, match="too thin"):
        render_grounding("qwen2.5-vl", "cable", [0, 0, 10, 1], 7000, 13)
    # relative formats do not care
    assert render_grounding("qwen2-vl", "cable", [0, 0, 10, 1], 7000, 13)


# --------------------------------------------------------------------------- object names


@pytest.mark.parametrize(
    ("name", "expectation"),
    [
        ("brown toy cat", does_not_raise("brown toy cat")),
        ("Pikachu", does_not_raise("Pikachu")),
        ("玩具猫", does_not_raise("玩具猫")),
        ("café au lait cup", does_not_raise("café au lait cup")),
        ('12" ruler', does_not_raise('12" ruler')),
        ("a<b", does_not_raise("a<b")),
        ("salt & pepper; shaker", does_not_raise("salt & pepper; shaker")),
        ("{object}", does_not_raise("{object}")),
        ("R2-D2", does_not_raise("R2-D2")),
        ("  cup  ", does_not_raise("cup")),  # surrounding spaces are stripped
        ("", pytest.raises(InvalidObjectNameError, match="is empty")),
        ("   ", pytest.raises(InvalidObjectNameError, match="is empty")),
        ("a<|box_end|>b", pytest.raises(InvalidObjectNameError, match=r"'<\|box_end\|>'")),
        ("<|im_start|>", pytest.raises(InvalidObjectNameError, match="special token")),
        ("x<|made_up|>y", pytest.raises(InvalidObjectNameError, match="chat template")),
        ("cup\n", pytest.raises(InvalidObjectNameError, match=r"'cup\\n'.*newline")),
        ("cup\r", pytest.raises(InvalidObjectNameError, match="newline")),
        ("cup\x00", pytest.raises(InvalidObjectNameError, match=r"control character \(U\+0000\)")),
        ("tab\there", pytest.raises(InvalidObjectNameError, match="U\\+0009")),
        ("zero\u200bwidth", pytest.raises(InvalidObjectNameError, match="format character")),
        ("bidi\u202eevil", pytest.raises(InvalidObjectNameError, match="U\\+202E")),
        ("line\u2028break", pytest.raises(InvalidObjectNameError, match="line separator")),
        ("<ref>cup", pytest.raises(InvalidObjectNameError, match=r"'<ref>' \(internvl\)")),
        ("cup</ref>", pytest.raises(InvalidObjectNameError, match="'</ref>'")),
        ("a <box> b", pytest.raises(InvalidObjectNameError, match="'<box>'")),
        ("cup</box>", pytest.raises(InvalidObjectNameError, match="'</box>'")),
        ("<image> cup", pytest.raises(InvalidObjectNameError, match="'<image>'")),
        ("<loc0042> cup", pytest.raises(InvalidObjectNameError, match=r"'<loc0042>' \(paligemma")),
        ("cup<loc_7>", pytest.raises(InvalidObjectNameError, match=r"'<loc_7>' \(florence-2\)")),
        ("<seg012>", pytest.raises(InvalidObjectNameError, match="'<seg012>'")),
        ("<s>cup", pytest.raises(InvalidObjectNameError, match="'<s>'")),
        ("<think>", pytest.raises(InvalidObjectNameError, match="'<think>'")),
        (None, pytest.raises(InvalidObjectNameError, match="must be a string")),
        (42, pytest.raises(InvalidObjectNameError, match="must be a string")),
    ],
)
def test_check_object_name(name, expectation) -> None:
    with expectation as result:
        out = check_object_name(name)
    if isinstance(expectation, does_not_raise):
        assert out == result
    else:
        message = str(result.value)
        assert "\n" not in message
        if isinstance(name, str) and name.strip():
            assert repr(name) in message


def test_every_declared_token_is_refused() -> None:
    for tpl_name in list_templates():
        for token in get_template(tpl_name).special_tokens:
            with pytest.raises(InvalidObjectNameError):
                check_object_name(f"red {token} cup")


# --------------------------------------------------------------------------- questions


def test_default_question_is_the_papers() -> None:
    assert render_question("apple") == "Detecting the bounding box of apple."
    assert render_question("toy cat", seed=3) == "Detecting the bounding box of toy cat."


def test_paraphrase_is_deterministic_per_seed() -> None:
    pool = {render_question("cup", seed=s, paraphrase=True) for s in range(300)}
    assert len(pool) >= 8
    assert "Detecting the bounding box of cup." in pool
    for seed in (0, 1, 12345, "sample-000017", "ep3/frame12"):
        first = render_question("cup", seed=seed, paraphrase=True)
        assert all(render_question("cup", seed=seed, paraphrase=True) == first for _ in range(3))
    # string seeds are hashed with SHA-256, not the per-process salted hash()
    assert render_question("cup", seed="sample-1", paraphrase=True) == (
        "Detect the bounding box of cup."
    )


def test_string_seed_is_stable_across_processes() -> None:
    code = (
        "from ovla_data.templates import render_question\n"
        "print(render_question('cup', seed='sample-000017', paraphrase=True))\n"
    )
    outs = {
        subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={"PYTHONHASHSEED": str(hs), "PATH": ""},
        ).stdout
        for hs in (1, 2)
    }
    assert len(outs) == 1
    assert outs == {render_question("cup", seed="sample-000017", paraphrase=True) + "\n"}


def test_question_seed_types_and_names() -> None:
    from ovla_data.templates import _questions

    pool = {q.replace("{object}", "cup") for q in _questions()[1]}
    assert all(render_question("cup", paraphrase=True) in pool for _ in range(20))
    with pytest.raises(TypeError, match="seed"):
        render_question("cup", seed=1.5, paraphrase=True)  # type: ignore[arg-type]
    with pytest.raises(InvalidObjectNameError):
        render_question("cup\n")


def test_question_pool_shape() -> None:
    default, pool = templates._questions()
    assert default in pool
    assert 8 <= len(pool) <= 15
    assert len(set(pool)) == len(pool)


# --------------------------------------------------------------------------- instructions


def test_list_tasks() -> None:
    assert list_tasks() == ["move-to", "pick-from-bin", "push-forward", "rotate-ccw"]


@pytest.mark.parametrize(
    ("task", "expected"),
    [
        ("move-to", "move to the brown toy cat"),
        ("pick-from-bin", "pick the brown toy cat from the bin"),
        ("push-forward", "push the brown toy cat forward"),
        ("rotate-ccw", "rotate the brown toy cat counterclockwise"),
    ],
)
def test_render_instruction(task, expected) -> None:
    assert render_instruction(task, "brown toy cat") == expected
    assert parse_instruction(expected) == InstructionMatch(task=task, object="brown toy cat")


@given(task=st.sampled_from(["move-to", "pick-from-bin", "push-forward", "rotate-ccw"]), name=names)
def test_instruction_round_trip(task, name) -> None:
    try:
        clean = check_object_name(name)
    except InvalidObjectNameError:
        assume(False)
    text = render_instruction(task, name)
    match = parse_instruction(text)
    assert match is not None
    if match.task == task:
        # a trailing "." or "!" ends the sentence, so a name ending in one loses it there
        # (unless nothing else is left of it)
        loses_end = text.endswith(clean) and clean[-1] in ".!" and clean[:-1].strip()
        expected = clean[:-1].rstrip() if loses_end else clean
        assert match.object == expected
    else:  # a name may itself spell another task's words ("x from the bin")
        assert render_instruction(match.task, match.object) == text


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("Move to the apple.", InstructionMatch("move-to", "apple")),
        ("  PUSH   the Red Cup   forward  ", InstructionMatch("push-forward", "Red Cup")),
        ("rotate the 玩具猫 counterclockwise!", InstructionMatch("rotate-ccw", "玩具猫")),
        ("pick the cup from the bin", InstructionMatch("pick-from-bin", "cup")),
        ("move to the cup from the bin", InstructionMatch("move-to", "cup from the bin")),
        ("pick a cup from the bin", None),  # the article is the pattern's own
        ("fly to the moon", None),
        ("", None),
        ("move to the ", None),
        ("move to the cup\x00", None),
        ("move to the <ref>cup", None),
        ("move to the cup. ", InstructionMatch("move-to", "cup")),
        (None, None),
    ],
)
def test_parse_instruction(text, expected) -> None:
    assert parse_instruction(text) == expected


def test_render_instruction_errors() -> None:
    with pytest.raises(UnknownTemplateError, match="available: move-to, pick-from-bin"):
        render_instruction("fly", "cup")
    with pytest.raises(InvalidObjectNameError):
        render_instruction("move-to", "cup\n")


# --------------------------------------------------------------------------- template files


@pytest.fixture
def template_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Point the loader at an empty folder (with fresh caches before and after)."""
    caches = (templates._grounding_templates, templates._name_rules, templates._questions)
    for cache in caches:
        cache.cache_clear()
    monkeypatch.setattr(templates, "templates_dir", lambda: tmp_path)
    yield tmp_path
    for cache in caches:
        cache.cache_clear()


TOY = """
kind = "grounding"
name = "toy"
description = "a toy format"
source = "tests"
coords = "norm1000"
layout = "text"
[text]
answer = "{object}: {boxes}"
box = "{x1} {y1} {x2} {y2}"
box_separator = " | "
[parse]
answer = '(?P<object>.+?): (?P<boxes>.+)'
box = '(?P<x1>\\d+) (?P<y1>\\d+) (?P<x2>\\d+) (?P<y2>\\d+)'
[tokens]
literal = ["<toy>"]
patterns = []
"""


def test_a_new_template_is_only_a_data_file(template_folder: Path) -> None:
    (template_folder / "toy.toml").write_text(TOY)
    assert list_templates() == ["toy"]
    text = render_grounding("toy", "apple", [APPLE, SMALL], 640, 480)
    assert text == "apple: 100 100 500 500 | 50 50 150 150"
    assert [p.coords for p in parse_grounding("toy", text, 640, 480)] == [
        (100, 100, 500, 500),
        (50, 50, 150, 150),
    ]
    with pytest.raises(InvalidObjectNameError, match="'<toy>' \\(toy\\)"):
        check_object_name("a <toy> b")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (('name = "toy"', 'name = "other"'), "differs from the file name"),
        (('coords = "norm1000"', 'coords = "percent"'), "coords 'percent' is not one of"),
        (('layout = "text"', 'layout = "xml"'), "layout 'xml'"),
        (('source = "tests"', 'source = "tests"\ncolour = "red"'), r"unknown keys \['colour'\]"),
        (("(?P<y2>\\d+)'", "(?P<y3>\\d+)'"), r"lacks groups \['y2'\]"),
        (("(?P<object>.+?): ", "(.+?): "), "exactly one of the answer and box regexes"),
        (("(?P<boxes>.+)'", "(?P<boxes>.+'"), "bad regex"),
        (('description = "a toy format"', "description = 3"), "'description' must be str"),
        (('kind = "grounding"', 'kind = "grounding"\n[[['), "not valid TOML"),
    ],
)
def test_broken_template_files_raise(template_folder: Path, edit, message) -> None:
    old, new = edit
    assert old in TOY
    (template_folder / "toy.toml").write_text(TOY.replace(old, new))
    with pytest.raises(TemplateError, match=message):
        list_templates()


def test_shipped_template_files_are_all_loaded() -> None:
    folder = Path(get_template(DEFAULT_TEMPLATE).path).parent
    grounding = {p.stem for p in folder.glob("*.toml")} - {"questions", "instructions"}
    assert grounding == set(ALL_TEMPLATES)
    assert (folder / "__init__.py").exists()
    assert re.fullmatch(r"[a-z0-9.\-]+", "".join(ALL_TEMPLATES))

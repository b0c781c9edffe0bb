"""Tests for ovla_data.boxes: converters, clipping, IoU, validation, quantisation, masks."""

from __future__ import annotations

import doctest
from contextlib import nullcontext as does_not_raise

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ovla_data import boxes
from ovla_data.boxes import (
    EDGE_TOLERANCE_PX,
    box_iou,
    check_xyxy,
    clip_xyxy,
    cxcywh_to_xyxy,
    mask_to_xyxy,
    norm1000_to_xyxy,
    validate_xyxy,
    xywh_to_xyxy,
    xyxy_area,
    xyxy_problems,
    xyxy_to_cxcywh,
    xyxy_to_norm1000,
    xyxy_to_xywh,
)
from ovla_data.errors import BoxError


def test_docstring_examples_run() -> None:
    result = doctest.testmod(boxes)
    assert result.attempted > 10
    assert result.failed == 0


# --------------------------------------------------------------------------- converters


@pytest.mark.parametrize(
    ("fn", "given_box", "expected"),
    [
        (xyxy_to_xywh, [10, 20, 50, 80], [10, 20, 40, 60]),
        (xywh_to_xyxy, [10, 20, 40, 60], [10, 20, 50, 80]),
        (xyxy_to_cxcywh, [10, 20, 50, 80], [30, 50, 40, 60]),
        (cxcywh_to_xyxy, [30, 50, 40, 60], [10, 20, 50, 80]),
        (xyxy_to_xywh, [0.5, 0.25, 1.5, 1.0], [0.5, 0.25, 1.0, 0.75]),
        (xyxy_to_cxcywh, [0, 0, 1, 1], [0.5, 0.5, 1, 1]),
    ],
)
def test_converters_single_box(fn, given_box, expected) -> None:
    out = fn(given_box)
    assert out.shape == (4,)
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, expected)


@pytest.mark.parametrize("fn", [xyxy_to_xywh, xywh_to_xyxy, xyxy_to_cxcywh, cxcywh_to_xyxy])
@pytest.mark.parametrize("n", [0, 1, 3])
def test_converters_keep_batch_shape(fn, n) -> None:
    out = fn(np.ones((n, 4), dtype=np.int32))
    assert out.shape == (n, 4)
    assert out.dtype == np.float64


def test_converters_do_not_modify_input() -> None:
    src = np.array([[1.0, 2.0, 3.0, 4.0]])
    xyxy_to_xywh(src)
    clip_xyxy(src, 2, 2)
    np.testing.assert_array_equal(src, [[1.0, 2.0, 3.0, 4.0]])


@pytest.mark.parametrize(
    ("value", "expectation"),
    [
        ([1, 2, 3, 4], does_not_raise()),
        ((1.0, 2.0, 3.0, 4.0), does_not_raise()),
        (np.zeros((2, 4)), does_not_raise()),
        (np.zeros((0, 4)), does_not_raise()),
        ([1, 2, 3], pytest.raises(BoxError, match=r"shape \(4,\) or \(N, 4\), got shape \(3,\)")),
        (np.zeros((2, 5)), pytest.raises(BoxError, match=r"got shape \(2, 5\)")),
        (np.zeros((1, 1, 4)), pytest.raises(BoxError, match="got shape")),
        (5.0, pytest.raises(BoxError, match="got shape")),
        (["a", "b", "c", "d"], pytest.raises(BoxError, match="expected numbers")),
    ],
)
def test_box_shapes(value, expectation) -> None:
    with expectation:
        xyxy_to_xywh(value)


@given(
    st.lists(
        st.tuples(*[st.floats(-1e4, 1e4, allow_nan=False) for _ in range(4)]),
        min_size=1,
        max_size=8,
    )
)
def test_xywh_and_cxcywh_round_trip(rows) -> None:
    arr = np.array(rows)
    np.testing.assert_allclose(xywh_to_xyxy(xyxy_to_xywh(arr)), arr, atol=1e-8)
    np.testing.assert_allclose(cxcywh_to_xyxy(xyxy_to_cxcywh(arr)), arr, atol=1e-8)


# --------------------------------------------------------------------------- clip and area


@pytest.mark.parametrize(
    ("given_box", "expected"),
    [
        ([-5, 10, 700, 500], [0, 10, 640, 480]),
        ([10, 10, 20, 20], [10, 10, 20, 20]),
        ([700, 500, 800, 600], [640, 480, 640, 480]),
        ([-10, -10, -1, -1], [0, 0, 0, 0]),
    ],
)
def test_clip_xyxy(given_box, expected) -> None:
    np.testing.assert_array_equal(clip_xyxy(given_box, 640, 480), expected)


@pytest.mark.parametrize(
    ("width", "height", "expectation"),
    [
        (640, 480, does_not_raise()),
        (0.5, 2.0, does_not_raise()),
        (0, 480, pytest.raises(BoxError, match="width must be a positive number, got 0")),
        (640, -1, pytest.raises(BoxError, match="height must be a positive number, got -1")),
        (float("nan"), 480, pytest.raises(BoxError, match="width")),
        ("640", 480, pytest.raises(BoxError, match="width")),
    ],
)
def test_image_size_checked(width, height, expectation) -> None:
    with expectation:
        clip_xyxy([0, 0, 1, 1], width, height)


@pytest.mark.parametrize(
    ("given_box", "expected"),
    [
        ([10, 20, 50, 80], 2400.0),
        ([0, 0, 0, 10], 0.0),
        ([5, 5, 4, 9], 0.0),  # inverted: area 0, not negative
        ([0, 0, 0.5, 0.5], 0.25),
    ],
)
def test_xyxy_area(given_box, expected) -> None:
    assert float(xyxy_area(given_box)) == expected


def test_xyxy_area_batch_shape() -> None:
    assert xyxy_area(np.zeros((3, 4))).shape == (3,)


# --------------------------------------------------------------------------- IoU


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        ([0, 0, 2, 2], [0, 0, 2, 2], 1.0),
        ([0, 0, 2, 2], [1, 0, 3, 2], 1 / 3),
        ([0, 0, 2, 2], [1, 1, 3, 3], 1 / 7),
        ([0, 0, 2, 2], [2, 0, 4, 2], 0.0),  # touching edges
        ([0, 0, 2, 2], [5, 5, 6, 6], 0.0),
        ([0, 0, 4, 4], [1, 1, 2, 2], 1 / 16),  # containment
        ([1, 1, 1, 1], [1, 1, 1, 1], 0.0),  # two zero-area boxes: 0, not NaN
        ([0, 0, 0, 5], [0, 0, 2, 2], 0.0),
    ],
)
def test_box_iou_pairs(a, b, expected) -> None:
    out = box_iou(a, b)
    assert out.shape == (1, 1)
    assert not np.isnan(out).any()
    assert out[0, 0] == pytest.approx(expected)


def test_box_iou_matrix_shape_and_symmetry() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, size=(5, 2))
    a = np.hstack([xy, xy + rng.uniform(1, 50, size=(5, 2))])
    b = a[:3] + 7.0
    out = box_iou(a, b)
    assert out.shape == (5, 3)
    np.testing.assert_allclose(out, box_iou(b, a).T)
    np.testing.assert_allclose(np.diag(box_iou(a, a)), 1.0)
    assert box_iou(np.zeros((0, 4)), a).shape == (0, 5)


# --------------------------------------------------------------------------- validation

W, H = 640, 480


@pytest.mark.parametrize(
    ("given_box", "problem"),
    [
        ([0, 0, 640, 480], None),
        ([10.5, 20.25, 30.75, 40.125], None),
        ([0, 0, 640 + EDGE_TOLERANCE_PX / 2, 480], None),  # float error at the edge
        ([-EDGE_TOLERANCE_PX / 2, 0, 10, 10], None),
        ([0, 0, 640.01, 480], "outside the 640x480 image"),
        ([0, -0.5, 10, 10], "outside the 640x480 image"),
        ([600, 400, 700, 500], "outside the 640x480 image"),
        ([float("nan"), 0, 10, 10], "not finite"),
        ([0, 0, float("inf"), 10], "not finite"),
        ([20, 0, 10, 10], "x1 > x2"),
        ([0, 20, 10, 10], "y1 > y2"),
        ([5, 0, 5, 10], "zero area (x1 == x2)"),
        ([0, 5, 10, 5], "zero area (y1 == y2)"),
        ([700, 0, 600, 10], "x1 > x2"),  # the first failing check names the reason
    ],
)
def test_xyxy_problems_table(given_box, problem) -> None:
    assert xyxy_problems(given_box, W, H) == [problem]
    assert validate_xyxy(given_box, W, H).tolist() == [problem is None]


def test_validate_batch_and_tolerance_argument() -> None:
    batch = [[0, 0, 10, 10], [0, 0, 640.5, 10], [3, 3, 3, 3]]
    assert validate_xyxy(batch, W, H).tolist() == [True, False, False]
    assert validate_xyxy(batch, W, H, tolerance=1.0).tolist() == [True, True, False]
    assert validate_xyxy(np.zeros((0, 4)), W, H).shape == (0,)


@pytest.mark.parametrize(
    ("value", "expectation"),
    [
        ([64, 48, 320, 240], does_not_raise()),
        ([[0, 0, 640, 480], [1, 1, 2, 2]], does_not_raise()),
        (
            [5, 5, 5, 9],
            pytest.raises(
                BoxError,
                match=r"^box 0 of 1 \[5\.0, 5\.0, 5\.0, 9\.0\] on the 640x480 image: zero area",
            ),
        ),
        (
            [[0, 0, 1, 1], [0, 0, 700, 10], [9, 0, 1, 1]],
            pytest.raises(
                BoxError, match=r"box 1 of 3 \[0\.0, 0\.0, 700\.0, 10\.0\].*outside.*2 bad boxes"
            ),
        ),
        ([float("nan"), 0, 1, 1], pytest.raises(BoxError, match=r"\[nan, 0\.0.*not finite")),
    ],
)
def test_check_xyxy(value, expectation) -> None:
    with expectation as raised:
        out = check_xyxy(value, W, H)
    if raised is None:
        np.testing.assert_array_equal(out, value)
        assert out.dtype == np.float64
    else:
        assert "\n" not in str(raised.value)


# --------------------------------------------------------------------------- norm1000


@pytest.mark.parametrize(
    ("given_box", "width", "height", "expected"),
    [
        ([64, 48, 320, 240], 640, 480, [100, 100, 500, 500]),  # 64 / 640 * 1000 == 100 exactly
        ([0, 0, 640, 480], 640, 480, [0, 0, 1000, 1000]),
        ([-3, -1, 700, 481], 640, 480, [0, 0, 1000, 1000]),  # clamped to [0, 1000]
        ([0.32, 0.96, 1.6, 2.4], 640, 480, [0, 2, 2, 5]),  # ties: 0.5->0, 1.5->2, 2.5->2, 5.0
        ([1, 3, 5, 7], 2000, 2000, [0, 2, 2, 4]),  # 0.5->0, 1.5->2, 2.5->2, 3.5->4
        ([0.33, 0, 0.31, 0], 640, 480, [1, 0, 0, 0]),  # 0.515625->1, 0.484375->0
    ],
)
def test_xyxy_to_norm1000_table(given_box, width, height, expected) -> None:
    out = xyxy_to_norm1000(given_box, width, height)
    assert out.dtype == np.int64
    assert out.tolist() == expected


def test_norm1000_matches_python_round_half_even() -> None:
    assert round(0.5) == 0 and round(1.5) == 2 and round(2.5) == 2
    assert xyxy_to_norm1000([0.32, 0, 0.96, 0], 640, 480).tolist()[::2] == [
        round(0.32 / 640 * 1000),
        round(0.96 / 640 * 1000),
    ]


def test_norm1000_refuses_nan() -> None:
    with pytest.raises(BoxError, match="not finite"):
        xyxy_to_norm1000([float("nan"), 0, 1, 1], 640, 480)


sizes = st.integers(1, 8000)
unit = st.floats(0, 1, allow_nan=False)


@given(sizes, sizes, st.lists(st.tuples(unit, unit, unit, unit), min_size=1, max_size=5))
def test_norm1000_round_trip_within_half_a_step(width, height, rows) -> None:
    px = np.array(rows) * np.array([width, height, width, height])
    q = xyxy_to_norm1000(px, width, height)
    sides = (width, height) * 2
    expected = [
        [min(1000, max(0, round(v / s * 1000))) for v, s in zip(r, sides, strict=True)]
        for r in px.tolist()
    ]
    assert q.tolist() == expected
    back = norm1000_to_xyxy(q, width, height)
    step = np.array([width, height, width, height]) / 1000
    assert np.all(np.abs(back - px) <= step / 2 + 1e-9)


def test_norm1000_to_xyxy_single_and_batch() -> None:
    assert norm1000_to_xyxy([100, 100, 500, 500], 640, 480).tolist() == [64, 48, 320, 240]
    assert norm1000_to_xyxy(np.zeros((2, 4), dtype=int), 640, 480).shape == (2, 4)


# --------------------------------------------------------------------------- masks


def _mask(h: int, w: int, *cells: tuple[int, int]) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    for r, c in cells:
        m[r, c] = True
    return m


@pytest.mark.parametrize(
    ("mask", "expected"),
    [
        (_mask(8, 8, (5, 3)), [3, 5, 4, 6]),  # one pixel at column 3, row 5
        (_mask(8, 8, (0, 0)), [0, 0, 1, 1]),
        (_mask(8, 8, (7, 7)), [7, 7, 8, 8]),
        (_mask(4, 6, (1, 1), (2, 4)), [1, 1, 5, 3]),
        (np.ones((3, 5), dtype=bool), [0, 0, 5, 3]),
        (np.array([[0, 2], [0, 0]]), [1, 0, 2, 1]),  # any non-zero counts
        (np.zeros((4, 4), dtype=bool), None),
        (np.zeros((0, 0), dtype=bool), None),
    ],
)
def test_mask_to_xyxy(mask, expected) -> None:
    out = mask_to_xyxy(mask)
    if expected is None:
        assert out is None
    else:
        assert out is not None and out.dtype == np.float64
        assert out.tolist() == expected


@pytest.mark.parametrize("shape", [(4,), (2, 2, 2)])
def test_mask_to_xyxy_needs_2d(shape) -> None:
    with pytest.raises(BoxError, match="2-D"):
        mask_to_xyxy(np.ones(shape, dtype=bool))


@given(st.integers(1, 30), st.integers(1, 30), st.data())
def test_mask_of_a_rectangle_gives_its_box(h, w, data) -> None:
    r1 = data.draw(st.integers(0, h - 1))
    r2 = data.draw(st.integers(r1 + 1, h))
    c1 = data.draw(st.integers(0, w - 1))
    c2 = data.draw(st.integers(c1 + 1, w))
    m = np.zeros((h, w), dtype=bool)
    m[r1:r2, c1:c2] = True
    out = mask_to_xyxy(m)
    assert out is not None
    assert out.tolist() == [c1, r1, c2, r2]
    assert validate_xyxy(out, w, h).all()

"""Pure, vectorised box math on numpy arrays.

The canonical form of a box in ovla-data is **float pixel xyxy on the original image**:
``(x1, y1, x2, y2)`` with ``x1 < x2`` and ``y1 < y2``, in pixel-edge coordinates (the image spans
``[0, width] x [0, height]``; the pixel at column ``c``, row ``r`` covers ``[c, c+1] x [r, r+1]``).
Every other form is converted from it by a function named ``<from>_to_<to>``:

- ``xywh``: top-left corner plus size ``(x1, y1, w, h)`` (COCO's convention), pixels.
- ``cxcywh``: centre plus size ``(cx, cy, w, h)`` (YOLO's convention, here in pixels).
- ``norm1000``: integers ``round(v / size * 1000)`` clamped to ``[0, 1000]`` (Qwen2-VL).

Every function takes one box ``(4,)`` or a batch ``(N, 4)`` as any array-like and returns float64
(or int64 for quantised forms) with the same leading shape, except the validators and ``box_iou``,
which always answer per box of a batch. Nothing here reads files, prints or keeps state.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ovla_data.errors import BoxError

__all__ = [
    "EDGE_TOLERANCE_PX",
    "box_iou",
    "check_xyxy",
    "clip_xyxy",
    "cxcywh_to_xyxy",
    "mask_to_xyxy",
    "norm1000_to_xyxy",
    "validate_xyxy",
    "xywh_to_xyxy",
    "xyxy_area",
    "xyxy_problems",
    "xyxy_to_cxcywh",
    "xyxy_to_norm1000",
    "xyxy_to_xywh",
]

EDGE_TOLERANCE_PX = 1e-3
"""How far (in pixels) a coordinate may lie outside ``[0, size]`` and still count as inside.

A thousandth of a pixel is geometrically nothing, and it absorbs the float32 rounding of boxes
that detectors and simulators compute near the image edge (float32's spacing is 4.9e-4 px between
4096 and 8192), so ``640.00006`` on a 640-pixel-wide image is accepted rather than refused.
"""


def _as_boxes(xyxy: Any, what: str = "box") -> tuple[np.ndarray, bool]:
    """``(N, 4)`` float64 view of the input, and whether the input was a single ``(4,)`` box."""
    try:
        arr = np.asarray(xyxy, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BoxError(f"expected numbers for a {what}, got {xyxy!r}: {exc}") from None
    if arr.ndim == 1 and arr.shape[0] == 4:
        return arr.reshape(1, 4), True
    if arr.ndim == 2 and arr.shape[1] == 4:
        return arr, False
    raise BoxError(f"expected a {what} of shape (4,) or (N, 4), got shape {arr.shape}")


def _restore(arr: np.ndarray, single: bool) -> np.ndarray:
    return arr[0] if single else arr


def _check_size(width: Any, height: Any) -> tuple[float, float]:
    for label, value in (("width", width), ("height", height)):
        try:
            ok = bool(np.isfinite(value)) and value > 0
        except TypeError:
            ok = False
        if not ok:
            raise BoxError(f"image {label} must be a positive number, got {value!r}")
    return float(width), float(height)


def xyxy_to_xywh(xyxy: Any) -> np.ndarray:
    """Corners ``(x1, y1, x2, y2)`` to top-left plus size ``(x1, y1, w, h)``, all in pixels.

    Examples:
        >>> xyxy_to_xywh([10, 20, 50, 80]).tolist()
        [10.0, 20.0, 40.0, 60.0]
        >>> xyxy_to_xywh([[0, 0, 1, 1], [2, 2, 4, 5]]).tolist()
        [[0.0, 0.0, 1.0, 1.0], [2.0, 2.0, 2.0, 3.0]]
    """
    arr, single = _as_boxes(xyxy)
    out = arr.copy()
    out[:, 2:] = arr[:, 2:] - arr[:, :2]
    return _restore(out, single)


def xywh_to_xyxy(xywh: Any) -> np.ndarray:
    """Top-left plus size ``(x1, y1, w, h)`` to corners ``(x1, y1, x2, y2)``, all in pixels.

    Examples:
        >>> xywh_to_xyxy([10, 20, 40, 60]).tolist()
        [10.0, 20.0, 50.0, 80.0]
    """
    arr, single = _as_boxes(xywh)
    out = arr.copy()
    out[:, 2:] = arr[:, :2] + arr[:, 2:]
    return _restore(out, single)


def xyxy_to_cxcywh(xyxy: Any) -> np.ndarray:
    """Corners ``(x1, y1, x2, y2)`` to centre plus size ``(cx, cy, w, h)``, all in pixels.

    Examples:
        >>> xyxy_to_cxcywh([10, 20, 50, 80]).tolist()
        [30.0, 50.0, 40.0, 60.0]
    """
    arr, single = _as_boxes(xyxy)
    out = np.empty_like(arr)
    out[:, :2] = (arr[:, :2] + arr[:, 2:]) / 2.0
    out[:, 2:] = arr[:, 2:] - arr[:, :2]
    return _restore(out, single)


def cxcywh_to_xyxy(cxcywh: Any) -> np.ndarray:
    """Centre plus size ``(cx, cy, w, h)`` to corners ``(x1, y1, x2, y2)``, all in pixels.

    Examples:
        >>> cxcywh_to_xyxy([30, 50, 40, 60]).tolist()
        [10.0, 20.0, 50.0, 80.0]
    """
    arr, single = _as_boxes(cxcywh)
    out = np.empty_like(arr)
    half = arr[:, 2:] / 2.0
    out[:, :2] = arr[:, :2] - half
    out[:, 2:] = arr[:, :2] + half
    return _restore(out, single)


def clip_xyxy(xyxy: Any, width: float, height: float) -> np.ndarray:
    """Clip pixel xyxy boxes to the image ``[0, width] x [0, height]``.

    x coordinates are clipped to ``[0, width]`` and y to ``[0, height]``; NaN stays NaN. A box
    wholly outside the image becomes a zero-area box on its edge (see ``xyxy_problems``).

    Examples:
        >>> clip_xyxy([-5, 10, 700, 500], 640, 480).tolist()
        [0.0, 10.0, 640.0, 480.0]
    """
    arr, single = _as_boxes(xyxy)
    w, h = _check_size(width, height)
    out = arr.copy()
    out[:, 0::2] = np.clip(arr[:, 0::2], 0.0, w)
    out[:, 1::2] = np.clip(arr[:, 1::2], 0.0, h)
    return _restore(out, single)


def xyxy_area(xyxy: Any) -> np.ndarray:
    """Area in square pixels of xyxy boxes; an inverted box (x2 < x1 or y2 < y1) has area 0.

    Returns a float64 scalar array for one box, shape ``(N,)`` for a batch.

    Examples:
        >>> float(xyxy_area([10, 20, 50, 80]))
        2400.0
        >>> xyxy_area([[0, 0, 2, 3], [5, 5, 4, 9]]).tolist()
        [6.0, 0.0]
    """
    arr, single = _as_boxes(xyxy)
    wh = np.maximum(arr[:, 2:] - arr[:, :2], 0.0)
    area = wh[:, 0] * wh[:, 1]
    return area[0] if single else area


def box_iou(a: Any, b: Any) -> np.ndarray:
    """Intersection over union of every box in ``a`` with every box in ``b``: shape ``(N, M)``.

    Both inputs are pixel xyxy, ``(4,)`` (one box, N or M = 1) or ``(K, 4)``. A pair whose union
    has zero area (two zero-area boxes) has IoU 0, never NaN.

    Examples:
        >>> box_iou([0, 0, 2, 2], [[1, 0, 3, 2], [0, 0, 2, 2], [5, 5, 6, 6]]).tolist()
        [[0.3333333333333333, 1.0, 0.0]]
    """
    aa, _ = _as_boxes(a)
    bb, _ = _as_boxes(b)
    lt = np.maximum(aa[:, None, :2], bb[None, :, :2])
    rb = np.minimum(aa[:, None, 2:], bb[None, :, 2:])
    wh = np.maximum(rb - lt, 0.0)
    inter = wh[..., 0] * wh[..., 1]
    union = xyxy_area(aa)[:, None] + xyxy_area(bb)[None, :] - inter
    out = np.zeros_like(inter)
    np.divide(inter, union, out=out, where=union > 0)
    return out


def xyxy_problems(
    xyxy: Any, width: float, height: float, *, tolerance: float = EDGE_TOLERANCE_PX
) -> list[str | None]:
    """A short reason per box why it is not a valid pixel xyxy box on the image, or None.

    The checks, in order (the first that fails names the reason): ``"not finite"``,
    ``"x1 > x2"``, ``"y1 > y2"``, ``"zero area (x1 == x2)"``, ``"zero area (y1 == y2)"``,
    ``"outside the 640x480 image"``. A coordinate up to ``tolerance`` pixels outside
    ``[0, size]`` counts as inside (``EDGE_TOLERANCE_PX``, 1e-3 px, by default). A single
    ``(4,)`` box gives a list of one.

    Examples:
        >>> xyxy_problems([[0, 0, 640, 480], [5, 5, 5, 9], [0, 0, 641, 10]], 640, 480)
        [None, 'zero area (x1 == x2)', 'outside the 640x480 image']
    """
    arr, _ = _as_boxes(xyxy)
    w, h = _check_size(width, height)
    x1, y1, x2, y2 = arr.T
    with np.errstate(invalid="ignore"):
        checks = [
            (~np.isfinite(arr).all(axis=1), "not finite"),
            (x1 > x2, "x1 > x2"),
            (y1 > y2, "y1 > y2"),
            (x1 == x2, "zero area (x1 == x2)"),
            (y1 == y2, "zero area (y1 == y2)"),
            (
                (np.minimum(x1, y1) < -tolerance) | (x2 > w + tolerance) | (y2 > h + tolerance),
                f"outside the {w:g}x{h:g} image",
            ),
        ]
    out: list[str | None] = [None] * len(arr)
    for failed, reason in reversed(checks):  # earlier checks overwrite later ones
        for i in np.flatnonzero(failed):
            out[i] = reason
    return out


def validate_xyxy(
    xyxy: Any, width: float, height: float, *, tolerance: float = EDGE_TOLERANCE_PX
) -> np.ndarray:
    """Boolean mask ``(N,)``: which boxes are valid pixel xyxy boxes on the image.

    Valid means finite, ``x1 < x2``, ``y1 < y2`` and inside ``[0, width] x [0, height]`` within
    ``tolerance`` pixels; ``xyxy_problems`` says why a box is not. A single box gives shape (1,).

    Examples:
        >>> validate_xyxy([[0, 0, 10, 10], [10, 0, 0, 10]], 640, 480).tolist()
        [True, False]
    """
    return np.array([p is None for p in xyxy_problems(xyxy, width, height, tolerance=tolerance)])


def check_xyxy(
    xyxy: Any, width: float, height: float, *, tolerance: float = EDGE_TOLERANCE_PX
) -> np.ndarray:
    """Return the boxes as float64 pixel xyxy (same shape), or raise ``BoxError`` on a bad one.

    The message is one line naming the first bad box, its values and the reason, e.g.
    ``box 1 of 2 [5.0, 5.0, 5.0, 9.0] on the 640x480 image: zero area (x1 == x2)``.

    Examples:
        >>> check_xyxy([64, 48, 320, 240], 640, 480).tolist()
        [64.0, 48.0, 320.0, 240.0]
    """
    arr, single = _as_boxes(xyxy)
    problems = xyxy_problems(arr, width, height, tolerance=tolerance)
    bad = [i for i, p in enumerate(problems) if p is not None]
    if bad:
        i = bad[0]
        w, h = _check_size(width, height)
        more = f" ({len(bad)} bad boxes in all)" if len(bad) > 1 else ""
        raise BoxError(
            f"box {i} of {len(problems)} {arr[i].tolist()} on the {w:g}x{h:g} image: "
            f"{problems[i]}{more}"
        )
    return _restore(arr.copy(), single)


def _sizes(width: float, height: float) -> np.ndarray:
    w, h = _check_size(width, height)
    return np.array([w, h, w, h])


def xyxy_to_norm1000(xyxy: Any, width: float, height: float) -> np.ndarray:
    """Pixel xyxy to Qwen2-VL's relative integers: ``round(v / size * 1000)`` in ``[0, 1000]``.

    x coordinates are divided by ``width``, y by ``height``. Rounding is ``np.rint``: round half
    to even, the same as Python's ``round()`` that Qwen2-VL's data scripts use, computed on the
    same float64 value ``v / size * 1000``. Results are clamped to ``[0, 1000]`` and returned as
    int64. Non-finite input raises ``BoxError``.

    Examples:
        >>> xyxy_to_norm1000([64, 48, 320, 240], 640, 480).tolist()
        [100, 100, 500, 500]
        >>> xyxy_to_norm1000([0.4, 0, 0.32, 480], 640, 480).tolist()  # 0.625 -> 1, 0.5 -> 0
        [1, 0, 0, 1000]
    """
    arr, single = _as_boxes(xyxy)
    if not np.all(np.isfinite(arr)):
        raise BoxError(f"cannot quantise a box that is not finite: {arr.tolist()}")
    q = np.clip(np.rint(arr / _sizes(width, height) * 1000.0), 0, 1000).astype(np.int64)
    return _restore(q, single)


def norm1000_to_xyxy(q: Any, width: float, height: float) -> np.ndarray:
    """Qwen2-VL's relative integers (0-1000) back to float pixel xyxy: ``q / 1000 * size``.

    The inverse of ``xyxy_to_norm1000`` up to its quantisation: within ``size / 2000`` pixels.

    Examples:
        >>> norm1000_to_xyxy([100, 100, 500, 500], 640, 480).tolist()
        [64.0, 48.0, 320.0, 240.0]
    """
    arr, single = _as_boxes(q, what="norm1000 box")
    return _restore(arr / 1000.0 * _sizes(width, height), single)


def mask_to_xyxy(mask: Any) -> np.ndarray | None:
    """Bounding box of a 2-D mask's true (non-zero) pixels, in pixel-edge xyxy; None if empty.

    A mask of shape ``(height, width)``; the box encloses whole pixels, so one pixel at column 3,
    row 5 gives ``(3, 5, 4, 6)``.

    Examples:
        >>> m = np.zeros((8, 8), dtype=bool); m[5, 3] = True
        >>> mask_to_xyxy(m).tolist()
        [3.0, 5.0, 4.0, 6.0]
        >>> mask_to_xyxy(np.zeros((4, 4), dtype=bool)) is None
        True
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise BoxError(f"expected a 2-D (height, width) mask, got shape {m.shape}")
    m = m.astype(bool, copy=False)
    cols = np.flatnonzero(m.any(axis=0))
    if cols.size == 0:
        return None
    rows = np.flatnonzero(m.any(axis=1))
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float64)

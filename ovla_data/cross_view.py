"""Do two cameras' boxes of one robot step show the same object?

A robot step is seen by several cameras at the same instant, so a box in one camera constrains
the box in another: with calibration (intrinsics and pose, OpenCV convention, metres), the
other box's centre must lie near the epipolar curve of this box's centre (the viewing ray
projected into the other camera), checked both ways. Without calibration only presence can be
compared: one camera confidently boxing the target while the other finds nothing.

Boxes are pixel xyxy on each camera's own image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

RAY_DEPTHS_M = np.geomspace(0.02, 10.0, 96)


@dataclass(frozen=True)
class Calibration:
    """One camera at one instant: ``intrinsics`` (fx, fy, cx, cy) in pixels, OpenCV ``K``, and
    ``world_from_camera`` a rigid 4x4 pose in metres (camera looks along +z, y down)."""

    intrinsics: tuple[float, float, float, float]
    world_from_camera: np.ndarray

    @classmethod
    def from_lists(cls, intrinsics: Sequence[float], world_from_camera: Sequence[float]
                   ) -> Calibration | None:
        """From the flat lists stored in rows (row-major 4x4); None when incomplete."""
        if len(intrinsics) != 4 or len(world_from_camera) != 16:
            return None
        pose = np.asarray(world_from_camera, dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(pose)) or not np.all(np.isfinite(intrinsics)):
            return None
        return cls(tuple(float(v) for v in intrinsics), pose)

    def ray(self, u: float, v: float, depths: np.ndarray = RAY_DEPTHS_M) -> np.ndarray:
        """World points (N x 3) along the viewing ray through pixel (u, v) at ``depths`` (m)."""
        fx, fy, cx, cy = self.intrinsics
        local = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        points = depths[:, None] * local[None, :]
        return points @ self.world_from_camera[:3, :3].T + self.world_from_camera[:3, 3]

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (M x 2) of the world ``points`` in front of the camera (others dropped)."""
        fx, fy, cx, cy = self.intrinsics
        cam = (points - self.world_from_camera[:3, 3]) @ self.world_from_camera[:3, :3]
        cam = cam[cam[:, 2] > 1e-6]
        return np.stack([fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy], 1)


def _centre(box: np.ndarray) -> tuple[float, float]:
    return float(box[0] + box[2]) / 2, float(box[1] + box[3]) / 2


def _distance_to_polyline(point: np.ndarray, line: np.ndarray) -> float:
    if len(line) == 0:
        return float("inf")
    if len(line) == 1:
        return float(np.linalg.norm(point - line[0]))
    a, b = line[:-1], line[1:]
    ab = b - a
    length2 = np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(((point - a) * ab).sum(1) / length2, 0.0, 1.0)
    nearest = a + t[:, None] * ab
    return float(np.sqrt(((nearest - point) ** 2).sum(1)).min())


def ray_enters(box_a: np.ndarray, calib_a: Calibration, calib_b: Calibration, width: int,
               height: int) -> bool:
    """Whether the viewing ray through A's box centre passes through B's image (width x height
    pixels) at some depth: if not, B cannot be expected to see what A boxed."""
    line = calib_b.project(calib_a.ray(*_centre(box_a)))
    inside = (line[:, 0] >= 0) & (line[:, 0] < width) & (line[:, 1] >= 0) & (line[:, 1] < height)
    return bool(inside.any())


def epipolar_error(box_a: np.ndarray, calib_a: Calibration, box_b: np.ndarray,
                   calib_b: Calibration) -> float:
    """How far (in box diagonals of B) B's centre lies from the ray through A's centre."""
    line = calib_b.project(calib_a.ray(*_centre(box_a)))
    diagonal = max(float(np.hypot(box_b[2] - box_b[0], box_b[3] - box_b[1])), 1.0)
    return _distance_to_polyline(np.array(_centre(box_b)), line) / diagonal


def views_disagree(box_a: np.ndarray | None, box_b: np.ndarray | None,
                   calib_a: Calibration | None = None, calib_b: Calibration | None = None,
                   *, tolerance: float = 0.25) -> bool:
    """True when one view boxes the target and the other does not, or, with both cameras
    calibrated, when either box's centre lies more than ``tolerance`` of its diagonal from the
    other's epipolar curve. Two empty views agree."""
    if (box_a is None) != (box_b is None):
        return True
    if box_a is None or box_b is None or calib_a is None or calib_b is None:
        return False
    return max(epipolar_error(box_a, calib_a, box_b, calib_b),
               epipolar_error(box_b, calib_b, box_a, calib_a)) > tolerance

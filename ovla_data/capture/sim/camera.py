"""Virtual pinhole cameras for the simulated capture rig.

Conventions, the same as OpenCV's so that intrinsics carry over to real robot cameras unchanged:
the camera frame has x to the right of the image, y down and z forward (the optical axis); pixel
coordinates are continuous with pixel column ``c`` spanning ``[c, c + 1)``, so the centre of the
top-left pixel is ``(0.5, 0.5)``. Intrinsics are in pixels, poses in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ovla_data.errors import OvlaError


class CameraError(OvlaError):
    """A camera whose intrinsics or pose cannot describe a real pinhole camera."""


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The 4×4 ``world_from_camera`` pose of a camera at ``eye`` looking at ``target`` (metres).

    The camera's z axis points from ``eye`` to ``target`` and its y axis (image down) points away
    from ``up``, so a world z-up scene appears upright.

    Examples:
        >>> pose = look_at((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        >>> pose[:3, 2].tolist()  # optical axis
        [-1.0, 0.0, 0.0]
    """
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    forward = np.asarray(target, dtype=np.float64).reshape(3) - eye
    norm = np.linalg.norm(forward)
    if not norm > 1e-12:
        raise CameraError(f"look_at: eye and target are the same point {eye.tolist()}")
    forward /= norm
    right = np.cross(forward, np.asarray(up, dtype=np.float64).reshape(3))
    norm = np.linalg.norm(right)
    if not norm > 1e-9:
        raise CameraError(f"look_at: up {list(up)} is parallel to the view direction")
    right /= norm
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


@lru_cache(maxsize=32)
def _camera_frame_directions(
    fx: float, fy: float, cx: float, cy: float, width: int, height: int, supersample: int
) -> np.ndarray:
    """Ray directions in the camera frame with z = 1, row-major over the supersampled grid."""
    k = supersample
    offsets = (np.arange(k, dtype=np.float64) + 0.5) / k
    cols = (np.arange(width, dtype=np.float64)[:, None] + offsets).ravel()
    rows = (np.arange(height, dtype=np.float64)[:, None] + offsets).ravel()
    dirs = np.empty((rows.size, cols.size, 3), dtype=np.float64)
    dirs[..., 0] = ((cols - cx) / fx)[None, :]
    dirs[..., 1] = ((rows - cy) / fy)[:, None]
    dirs[..., 2] = 1.0
    dirs = dirs.reshape(-1, 3)
    dirs.flags.writeable = False
    return dirs


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """An ideal pinhole camera (no distortion) with its pose in the world.

    ``fx, fy, cx, cy`` are in pixels (OpenCV ``K``), ``width`` and ``height`` in pixels, and
    ``world_from_camera`` is a rigid 4×4 transform in metres whose columns are the camera's
    x (right), y (down) and z (forward) axes and its centre, in world coordinates.
    Cameras are immutable, so their world-frame rays are computed once and cached.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_from_camera: np.ndarray
    _rays: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise CameraError(f"camera {name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        if not (self.fx > 0 and self.fy > 0):
            raise CameraError(f"camera focal lengths must be > 0 pixels, got {self.fx}, {self.fy}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise CameraError(f"camera {name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        pose = np.array(self.world_from_camera, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise CameraError(f"world_from_camera must be a finite 4x4 matrix, got {pose.shape}")
        rotation = pose[:3, :3]
        if (
            not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
            or np.linalg.det(rotation) < 0
            or not np.allclose(pose[3], (0, 0, 0, 1))
        ):
            raise CameraError("world_from_camera must be rigid (a rotation and a translation)")
        pose.flags.writeable = False
        object.__setattr__(self, "world_from_camera", pose)

    @classmethod
    def from_fov(
        cls, width: int, height: int, hfov_deg: float, world_from_camera: np.ndarray
    ) -> PinholeCamera:
        """A camera with square pixels, the principal point at the image centre and the given
        horizontal field of view in degrees."""
        if not 0 < hfov_deg < 180:
            raise CameraError(f"horizontal field of view must be in (0, 180) degrees: {hfov_deg}")
        f = width / 2.0 / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(f, f, width / 2.0, height / 2.0, width, height, world_from_camera)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name of the intrinsic matrix
        """The 3×3 intrinsic matrix in pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def position(self) -> np.ndarray:
        """The camera centre in world coordinates (metres)."""
        return self.world_from_camera[:3, 3].copy()

    @property
    def camera_from_world(self) -> np.ndarray:
        """The inverse of ``world_from_camera``."""
        rotation = self.world_from_camera[:3, :3]
        inverse = np.eye(4)
        inverse[:3, :3] = rotation.T
        inverse[:3, 3] = -rotation.T @ self.world_from_camera[:3, 3]
        return inverse

    def project(self, points_world) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N×3, metres) to pixels.

        Returns ``(uv, z)``: ``uv`` is N×2 continuous pixel coordinates (x right, y down) and
        ``z`` the depth along the optical axis in metres. Points with ``z <= 0`` are behind the
        camera and get ``uv = nan``.
        """
        points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        cam = (points - self.world_from_camera[:3, 3]) @ self.world_from_camera[:3, :3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack(
                [self.fx * cam[:, 0] / z + self.cx, self.fy * cam[:, 1] / z + self.cy], axis=1
            )
        uv[z <= 0] = np.nan
        return uv, z

    def ray_directions(self, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """World-frame rays through the centres of the (supersampled) pixels, cached.

        Returns ``(origins, directions)``, both float32 N×3 and read-only, with
        ``N = height * k * width * k`` rays in row-major order of the k×k supersampled image
        (sub-pixel ``(i, j)`` of pixel ``(r, c)`` is at ``(c + (j + .5) / k, r + (i + .5) / k)``).
        Directions are not unit vectors: their camera-frame z component is 1, so a hit at ray
        parameter ``t`` lies at depth ``z = t`` metres. ``origins`` is the camera centre
        broadcast to N rows (no memory).
        """
        if isinstance(supersample, bool) or int(supersample) != supersample or supersample < 1:
            raise CameraError(f"supersample must be a positive integer, got {supersample!r}")
        k = int(supersample)
        cached = self._rays.get(k)
        if cached is None:
            local = _camera_frame_directions(
                self.fx, self.fy, self.cx, self.cy, self.width, self.height, k
            )
            directions = (local @ self.world_from_camera[:3, :3].T).astype(np.float32)
            directions.flags.writeable = False
            origin = self.world_from_camera[:3, 3].astype(np.float32)
            origins = np.broadcast_to(origin, directions.shape)
            cached = (origins, directions)
            self._rays[k] = cached
        return cached

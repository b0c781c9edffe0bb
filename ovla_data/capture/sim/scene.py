"""Seeded variety for the rig: cameras with jitter, lights, tables, resting poses, placements.

Every draw takes a ``numpy.random.Generator`` seeded from (seed, what, index, attempt), so a
capture depends only on its own numbers, never on the order workers run in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path

import numpy as np

from ovla_data.capture.sim.camera import PinholeCamera, look_at
from ovla_data.capture.sim.meshes import (
    MeshAsset,
    MeshPart,
    checker_texture,
    load_mesh,
    make_table_part,
    noise_texture,
    wood_texture,
)
from ovla_data.capture.sim.render import Light
from ovla_data.capture.sim.rig import CameraSpec, LightingSpec, ObjectSpec, RigError, TableSpec

BACKGROUND_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


@lru_cache(maxsize=64)
def _load_cached(path: str, size_m: float, up_axis: str, color: tuple | None,
                 flat: bool | None) -> MeshAsset:
    asset = load_mesh(path, target_size_m=size_m, up_axis=up_axis, flat_shading=flat)
    if color is not None:
        textured = any(part.texture is not None for part in asset.parts)
        if not textured:
            asset = asset.without_textures(color=color)
    return asset


def load_assets(specs: Sequence[ObjectSpec]) -> list[MeshAsset]:
    """Load (once per process) every object's mesh at its size, z-up, resting on z = 0."""
    return [
        _load_cached(str(spec.mesh), float(spec.size_m), spec.up_axis,
                     tuple(spec.color) if spec.color is not None else None, spec.flat_shading)
        for spec in specs
    ]


def sample_camera(spec: CameraSpec, rng: np.random.Generator, *,
                  size: tuple[int, int] | None = None, jitter: bool = True) -> PinholeCamera:
    """The camera of ``spec`` with its pose and intrinsics jittered (``size`` rescales pixels)."""
    fx, fy, cx, cy, width, height = spec.intrinsics(*(size or (None, None)))
    eye = np.asarray(spec.eye, dtype=np.float64)
    target = np.asarray(spec.target, dtype=np.float64)
    if jitter:
        eye = eye + rng.uniform(-1, 1, 3) * spec.jitter_eye_m
        target = target + rng.uniform(-1, 1, 3) * spec.jitter_target_m
        scale = 1.0 + rng.uniform(-1, 1) * spec.jitter_focal
        fx, fy = fx * scale, fy * scale
        shift = rng.uniform(-1, 1, 2) * spec.jitter_principal_px * width / spec.width
        cx, cy = cx + shift[0], cy + shift[1]
    pose = look_at(eye, target, up=spec.up)
    return PinholeCamera(fx, fy, cx, cy, width, height, pose)


def sample_light(spec: LightingSpec, rng: np.random.Generator) -> Light:
    return Light.from_angles(
        float(rng.uniform(*spec.azimuth_deg)),
        float(rng.uniform(*spec.elevation_deg)),
        intensity=float(rng.uniform(*spec.intensity)),
        ambient=float(rng.uniform(*spec.ambient)),
    )


@lru_cache(maxsize=32)
def _background_texture(path: str) -> np.ndarray:
    import cv2

    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise RigError(f"background image cannot be read: {path}")
    scale = 512 / max(image.shape[:2])
    if scale < 1:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image[:, :, ::-1])


def list_backgrounds(directory: str | Path | None) -> list[str]:
    """Image files of a ``--backgrounds`` folder, sorted (an empty folder is an error)."""
    if directory is None:
        return []
    folder = Path(directory)
    if not folder.is_dir():
        raise RigError(f"backgrounds folder not found: {folder}")
    files = sorted(str(p) for p in folder.rglob("*") if p.suffix.lower() in BACKGROUND_EXTENSIONS)
    if not files:
        raise RigError(f"no images ({', '.join(BACKGROUND_EXTENSIONS)}) in {folder}")
    return files


def sample_table(spec: TableSpec, rng: np.random.Generator,
                 backgrounds: Sequence[str] = ()) -> MeshPart:
    """A table top with a drawn surface: a background image, wood, checker, noise or plain."""
    if backgrounds:
        texture = _background_texture(backgrounds[int(rng.integers(len(backgrounds)))])
        return make_table_part(spec.size_m, texture, tile_m=float(rng.uniform(0.4, 1.2)))
    kind = spec.textures[int(rng.integers(len(spec.textures)))]
    base = rng.integers(60, 230, 3)
    if kind == "wood":
        texture = wood_texture(rng, size_px=256, base_color=tuple(int(v) for v in base))
        tile = float(rng.uniform(0.5, 1.2))
    elif kind == "checker":
        dark = (base * rng.uniform(0.3, 0.7)).astype(int)
        texture = checker_texture(256, int(rng.integers(4, 12)),
                                  (tuple(int(v) for v in base), tuple(int(v) for v in dark)))
        tile = float(rng.uniform(0.3, 0.9))
    elif kind == "noise":
        texture = noise_texture(rng, 256, tuple(int(v) for v in base), float(rng.uniform(15, 45)))
        tile = float(rng.uniform(0.3, 0.8))
    else:
        texture = np.broadcast_to(base.astype(np.uint8), (8, 8, 3)).copy()
        tile = 1.0
    return make_table_part(spec.size_m, texture, tile_m=tile)


def rest_rotation(asset: MeshAsset, rng: np.random.Generator, lying_probability: float
                  ) -> np.ndarray:
    """A 4x4 resting pose about the object's origin: upright, or lying on its side, then
    lifted so its lowest point touches z = 0."""
    pose = np.eye(4)
    if rng.random() < lying_probability:
        axis = int(rng.integers(2))
        c, s = 0.0, 1.0
        if axis == 0:
            pose[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
        else:
            pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    vertices = np.concatenate([part.vertices for part in asset.parts]) @ pose[:3, :3].T
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    pose[:3, 3] = [-centre[0], -centre[1], -vertices[:, 2].min()]
    return pose


def yaw_matrix(yaw: float, x: float, y: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = [x, y, 0.0]
    return pose


def footprint_radius(asset: MeshAsset, rest: np.ndarray) -> float:
    vertices = np.concatenate([part.vertices for part in asset.parts]) @ rest[:3, :3].T
    vertices = vertices + rest[:3, 3]
    return float(np.hypot(vertices[:, 0], vertices[:, 1]).max())


def place_objects(assets: Sequence[MeshAsset], rng: np.random.Generator,
                  area_m: tuple[float, float], lying_probability: float,
                  *, first_at_centre: bool = False, tries: int = 60) -> list[np.ndarray | None]:
    """World poses (4x4) for each asset on the table without overlaps, in order; an asset that
    finds no free spot in ``tries`` draws gets None (it is left out of the scene)."""
    placed: list[tuple[float, float, float]] = []
    poses: list[np.ndarray | None] = []
    half = np.asarray(area_m, dtype=np.float64) / 2
    for k, asset in enumerate(assets):
        rest = rest_rotation(asset, rng, lying_probability)
        radius = footprint_radius(asset, rest)
        pose = None
        for attempt in range(tries):
            if k == 0 and first_at_centre and attempt == 0:
                x, y = rng.uniform(-0.3, 0.3, 2) * half
            else:
                x, y = rng.uniform(-1, 1, 2) * half
            if all(math.hypot(x - px, y - py) > radius + pr + 0.01 for px, py, pr in placed):
                pose = yaw_matrix(float(rng.uniform(0, 2 * math.pi)), x, y) @ rest
                placed.append((x, y, radius))
                break
        poses.append(pose)
    return poses


def mask_png(mask: np.ndarray) -> bytes:
    """A boolean mask as a 1-bit PNG (what ``SimTruth.mask_png`` stores)."""
    import cv2

    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255, [cv2.IMWRITE_PNG_BILEVEL, 1])
    if not ok:
        raise RigError("mask could not be encoded as PNG")
    return buf.tobytes()


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RigError("render could not be encoded as JPEG")
    return buf.tobytes()


def flat(matrix: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(matrix, dtype=np.float64).reshape(-1)]

"""Ray-cast renderer of the simulated rig: RGB, instance ids, depth and exact boxes.

Rays are cast with Embree (``embreex``), one Embree geometry per object part, so a hit's geometry
id names the object. The Embree scene is built once per :class:`RenderScene` and reused for every
camera; each camera caches its rays. Only the rays inside the objects' projected bounds go
through Embree: elsewhere a ray can only meet the (planar) table, which is intersected in
closed form. Shading is vectorised numpy over the hits, in chunks that stay in cache:
barycentric-interpolated normals (or face normals), bilinear texture lookup from a mip level
chosen per object and view, Lambert plus ambient light and optional hard shadows. Everything is
single-threaded and deterministic: the same scene, camera and light give byte-identical images.

Ids: objects carry their own ``instance_id`` (>= 0); the table is :data:`TABLE_ID` and rays that
hit nothing are :data:`BACKGROUND_ID`. Boxes are float pixel ``xyxy`` with pixel column ``c``
spanning ``[c, c + 1)``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ovla_data.errors import MissingDependencyError, OvlaError

from .camera import PinholeCamera
from .meshes import MeshAsset, MeshPart

BACKGROUND_ID = -1
TABLE_ID = -2
EMBREE_MISSING_MESSAGE = (
    "the sim renderer needs Embree: pip install embreex (trimesh's pure-Python ray fallback "
    "takes about half an hour per 640x480 frame)"
)
_SHADOW_OFFSET_M = 1e-4
_NEAR_M = 1e-3
_CHUNK = 32768
_WINDOW_VERTEX_LIMIT = 20_000


class SceneError(OvlaError):
    """A scene that cannot be rendered as described (bad poses, duplicate ids, unknown ids)."""


def _embree():
    """The embreex modules, or the install command when they are missing (never a slow
    fallback: trimesh's pure-Python ray casting is ~1000x slower)."""
    try:
        from embreex import mesh_construction, rtcore_scene
    except ImportError:
        raise MissingDependencyError(EMBREE_MISSING_MESSAGE) from None
    return rtcore_scene, mesh_construction


@dataclass(frozen=True)
class Light:
    """A directional light (the sun model: parallel rays, no fall-off).

    ``direction`` points FROM the scene TOWARD the light, in world coordinates; it is normalised
    here. A pixel's brightness factor is ``ambient + intensity * max(0, n · direction)`` (times
    0 for the direct term when shadowed), applied to the albedo in 0..255 and clipped.
    """

    direction: tuple[float, float, float] = (0.3, -0.4, 0.866)
    intensity: float = 0.75
    ambient: float = 0.3

    def __post_init__(self) -> None:
        direction = np.asarray(self.direction, dtype=np.float64).reshape(-1)
        norm = float(np.linalg.norm(direction)) if direction.size == 3 else 0.0
        if not (math.isfinite(norm) and norm > 0):
            raise SceneError(f"light direction must be a non-zero 3-vector, got {self.direction}")
        object.__setattr__(self, "direction", tuple(float(x) for x in direction / norm))
        for name in ("intensity", "ambient"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0):
                raise SceneError(f"light {name} must be a finite number >= 0, got {value}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_angles(
        cls, azimuth_deg: float, elevation_deg: float, intensity: float = 0.75, ambient: float = 0.3
    ) -> Light:
        """A light at ``elevation_deg`` above the table plane and ``azimuth_deg`` about +z
        (0 = along +x, counter-clockwise)."""
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        direction = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
        return cls(direction, intensity, ambient)


@dataclass
class SceneInstance:
    """One object placed in the world: ``world_from_object`` is a 4×4 affine transform in metres
    (rotation, translation, optionally uniform scale) and ``instance_id`` an integer >= 0 that
    the id map and the boxes use."""

    asset: MeshAsset
    world_from_object: np.ndarray
    instance_id: int

    def __post_init__(self) -> None:
        if not isinstance(self.asset, MeshAsset):
            raise SceneError(f"asset must be a MeshAsset, got {type(self.asset).__name__}")
        pose = np.array(self.world_from_object, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise SceneError(f"world_from_object must be a finite 4x4 matrix, got {pose.shape}")
        if not np.allclose(pose[3], (0, 0, 0, 1)) or abs(np.linalg.det(pose[:3, :3])) < 1e-12:
            raise SceneError("world_from_object must be an invertible affine transform")
        self.world_from_object = pose
        value = self.instance_id
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise SceneError(f"instance_id must be an integer >= 0, got {value!r}")
        self.instance_id = int(value)


@dataclass(frozen=True, eq=False)
class RenderResult:
    """One rendered view: ``rgb`` H×W×3 uint8; ``instance_ids`` H×W int32 (object ids,
    :data:`TABLE_ID`, :data:`BACKGROUND_ID`); ``depth`` H×W float32, the camera-frame z in metres
    of the surface seen at each pixel centre, 0 where nothing is hit (depth-camera convention).
    Ids and depth are sampled at pixel centres whatever the supersampling."""

    rgb: np.ndarray
    instance_ids: np.ndarray
    depth: np.ndarray


class _Geometry:
    """Per-face data of one Embree geometry in the world frame, float32, channel-first
    (``(channels, F)``) so that the per-hit gathers and arithmetic stay contiguous."""

    def __init__(self, part: MeshPart, world_from_object: np.ndarray, instance_id: int):
        linear, shift = world_from_object[:3, :3], world_from_object[:3, 3]
        mirror = np.linalg.det(linear) < 0
        faces = part.faces[:, ::-1] if mirror else part.faces
        vertices = part.vertices @ linear.T + shift
        self.instance_id = instance_id
        self.vertices64 = vertices
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)

        tri = vertices[faces]
        face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(face_normal, axis=1, keepdims=True)
        double_area = length[:, 0]
        face_normal = np.divide(
            face_normal, length, out=np.zeros_like(face_normal), where=length > 0
        )
        offset = np.einsum("ij,ij->i", face_normal, tri[:, 0])
        self.plane = np.ascontiguousarray(np.vstack([face_normal.T, offset]), dtype=np.float32)

        self.flat = part.flat
        self.corner_normals = None
        if not part.flat:
            normals = part.vertex_normals @ np.linalg.inv(linear)
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
            self.corner_normals = _corners(normals, faces)

        self.corner_uv = None
        self.texture = None
        self.corner_colors = None
        if part.texture is not None:
            self.corner_uv = _corners(part.uv, faces)
            self.texture = part.texture
            self._mips: dict[int, tuple[np.ndarray, tuple[int, int]]] = {}
            self._images: dict[int, np.ndarray] = {}
            self.n_levels = int(math.log2(max(1, min(part.texture.shape[:2])))) + 1
            uv_area = np.abs(_cross_2d(part.uv[faces]))
            texels = uv_area * (part.texture.shape[0] * part.texture.shape[1])
            self.texel_density = np.divide(
                texels, double_area, out=np.zeros_like(texels), where=double_area > 0
            ).astype(np.float32)
            self.base = part.base_color.astype(np.float32) / 255.0
        elif part.vertex_colors is not None:
            self.corner_colors = _corners(part.vertex_colors.astype(np.float64), faces)
        if part.texture is None:
            self.base = part.base_color.astype(np.float32)

    def mip(self, level: int) -> tuple[np.ndarray, tuple[int, int]]:
        """Mip level ``level`` of the texture (2×2 box filter per level), packed for
        :func:`_bilinear`; built from the nearest finer level on first use and cached."""
        cached = self._mips.get(level)
        if cached is None:
            finer = max((lv for lv in self._images if lv < level), default=0)
            image = self._images.get(finer, self.texture)
            for current in range(finer + 1, level + 1):
                h, w = max(1, image.shape[0] // 2), max(1, image.shape[1] // 2)
                blocks = image[: 2 * h, : 2 * w].astype(np.uint16)
                blocks = blocks[0::2] + blocks[1::2] if image.shape[0] > 1 else blocks * 2
                blocks = blocks[:, 0::2] + blocks[:, 1::2] if image.shape[1] > 1 else blocks * 2
                image = ((blocks + 2) // 4).astype(np.uint8)
                self._images[current] = image
            cached = self._mips[level] = _pack_texture(image)
        return cached

    def mip_level(self, prim, tfar, directions, focal_px: float) -> int:
        """The mip level whose texels are about one pixel wide for the sampled hits: the
        median texel footprint ``texel_density * pixel_area`` with the pixel's area on the
        surface ``(t / f)² |d| / cos θ`` (rays have camera-frame z = 1)."""
        normals = np.take(self.plane[:3], prim, axis=1)
        length = np.sqrt(np.einsum("ij,ij->i", directions, directions))
        cosine = np.abs(np.einsum("ji,ij->i", normals, directions)) / length
        area = (tfar / focal_px) ** 2 * length / np.maximum(cosine, 0.2)
        footprint = float(np.median(self.texel_density[prim] * area))
        if not footprint > 1.0:
            return 0
        return min(self.n_levels - 1, int(math.floor(0.5 * math.log2(footprint) + 0.5)))


def _cross_2d(triangles: np.ndarray) -> np.ndarray:
    """Twice the signed area of each 2D triangle (F×3×2)."""
    a = triangles[:, 1] - triangles[:, 0]
    b = triangles[:, 2] - triangles[:, 0]
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def _corners(per_vertex: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3*C, F) float32: rows ``[corner0 channels, corner1 channels, corner2 channels]``."""
    gathered = per_vertex[faces]
    return np.ascontiguousarray(gathered.reshape(len(faces), -1).T, dtype=np.float32)


def _pack_texture(texture: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """RGBX-packed uint32 texels with a one-texel wrapped border on every side, flattened, so
    that a repeating bilinear lookup reads four texels without any integer modulo."""
    height, width = texture.shape[:2]
    rows = np.r_[height - 1, 0:height, 0]
    cols = np.r_[width - 1, 0:width, 0]
    padded = np.zeros((height + 2, width + 2, 4), dtype=np.uint8)
    padded[..., :3] = texture[rows][:, cols]
    return padded.view(np.uint32).reshape(-1), (width, height)


def _bilinear(texture, u: np.ndarray, v: np.ndarray) -> list[np.ndarray]:
    """Bilinearly filtered, repeating lookup in a packed texture ``(texels, (width, height))``
    at UVs (OpenGL: v = 0 is the bottom row); returns the R, G, B channels as float32 in
    0..255. ``u`` and ``v`` are overwritten."""
    texels, (width, height) = texture
    stride = width + 2
    x = u
    x -= np.floor(u)
    x *= np.float32(width)
    x -= np.float32(0.5)
    y = np.floor(v)
    y -= v
    y += np.float32(1.0)
    y *= np.float32(height)
    y -= np.float32(0.5)
    x0 = np.floor(x)
    y0 = np.floor(y)
    x -= x0
    y -= y0
    index = y0.astype(np.int32)
    index *= stride
    index += x0.astype(np.int32)
    index += stride + 1
    corners = [np.take(texels, index)]
    index += 1
    corners.append(np.take(texels, index))
    index += stride - 1
    corners.append(np.take(texels, index))
    index += 1
    corners.append(np.take(texels, index))
    bytes_ = [corner.view(np.uint8) for corner in corners]
    channels = []
    for c in range(3):
        a, b, p, q = (b_[c::4].astype(np.float32) for b_ in bytes_)
        b -= a
        b *= x
        b += a
        q -= p
        q *= x
        q += p
        q -= b
        q *= y
        q += b
        channels.append(q)
    return channels


class _Timer:
    """Adds the seconds spent in named stages to a caller's dict (or does nothing)."""

    def __init__(self, timings: dict | None):
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
            self.last = now


@dataclass
class _Segment:
    """Hits of one pass on one geometry: ray indices into the (supersampled) grid, triangle
    ids, Embree barycentrics (hit = (1-u-v)·v0 + u·v1 + v·v2) and ray parameters."""

    geometry: int
    rays: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    tfar: np.ndarray


@dataclass
class _Trace:
    """A full pass: per-ray geometry index (-1 = miss) and ray parameter, plus the hits
    grouped by geometry."""

    geom: np.ndarray
    tfar: np.ndarray
    segments: list[_Segment]


class _PlanarTable:
    """A table made of a few triangles in one horizontal plane, intersected in closed form:
    away from the objects a ray can only hit the table, and numpy does that several times
    faster than Embree's per-ray traversal. Results follow Embree's conventions."""

    def __init__(self, geometry: _Geometry, index: int):
        vertices = geometry.vertices64
        self.index = index
        self.height = float(vertices[0, 2])
        tri = vertices[geometry.faces][:, :, :2]
        edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]], axis=2)
        self.origin = tri[:, 0].astype(np.float32)
        self.inverse = np.linalg.inv(edges).astype(np.float32)

    @staticmethod
    def fits(geometry: _Geometry) -> bool:
        vertices = geometry.vertices64
        if len(geometry.faces) > 16 or np.ptp(vertices[:, 2]) > 1e-9:
            return False
        area = _cross_2d(vertices[geometry.faces][:, :, :2])
        return bool(np.all(np.abs(area) > 1e-12))

    def intersect(self, eye: np.ndarray, directions: np.ndarray):
        """Hits of rays from ``eye`` (float32 N×3 directions): ``(rays, prim, u, v, t)`` with
        ``rays`` the indices of the rays that hit, in increasing order within each triangle."""
        eye = np.asarray(eye, dtype=np.float32)
        dz = directions[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (np.float32(self.height) - eye[2]) / dz
        candidates = np.flatnonzero((t > 0) & np.isfinite(t))
        t_c = t[candidates]
        px = np.take(directions[:, 0], candidates)
        px *= t_c
        px += eye[0]
        py = np.take(directions[:, 1], candidates)
        py *= t_c
        py += eye[1]
        found = []
        for index, ((x0, y0), inverse) in enumerate(zip(self.origin, self.inverse, strict=True)):
            if candidates.size == 0:
                break
            dx = px - x0
            dy = py - y0
            bu = inverse[0, 0] * dx
            bu += inverse[0, 1] * dy
            bv = inverse[1, 0] * dx
            bv += inverse[1, 1] * dy
            inside = bu >= 0
            inside &= bv >= 0
            bu_bv = bu + bv
            inside &= bu_bv <= 1
            hit = np.flatnonzero(inside)
            if hit.size:
                found.append((candidates[hit], index, bu[hit], bv[hit]))
                rest = np.flatnonzero(~inside)
                candidates, px, py = candidates[rest], px[rest], py[rest]
        if not found:
            empty_f = np.zeros(0, np.float32)
            return np.zeros(0, np.int64), np.zeros(0, np.int32), empty_f, empty_f, empty_f
        rays = np.concatenate([item[0] for item in found])
        prim = np.concatenate([np.full(len(item[0]), item[1], np.int32) for item in found])
        u = np.concatenate([item[2] for item in found])
        v = np.concatenate([item[3] for item in found])
        return rays, prim, u, v, t[rays]


class RenderScene:
    """Objects on an optional table, with the Embree acceleration structure built once.

    ``instances`` are the placed objects (unique ``instance_id`` >= 0); ``table`` is a
    :class:`MeshPart` already in world coordinates (see ``make_table_part``: the plane z = 0)
    or ``None``. Raises ``MissingDependencyError`` when embreex is not installed. A scene is
    not thread-safe; use one per process (that is how the rig parallelises).
    """

    def __init__(self, instances: Sequence[SceneInstance], table: MeshPart | None = None):
        rtcore_scene, mesh_construction = _embree()
        self._rtcore_scene, self._mesh_construction = rtcore_scene, mesh_construction
        self.instances = tuple(instances)
        for instance in self.instances:
            if not isinstance(instance, SceneInstance):
                raise SceneError(f"instances must be SceneInstance, got {type(instance).__name__}")
        ids = [instance.instance_id for instance in self.instances]
        if len(set(ids)) != len(ids):
            raise SceneError(f"instance ids must be unique, got {sorted(ids)}")
        if table is not None and not isinstance(table, MeshPart):
            raise SceneError(f"table must be a MeshPart or None, got {type(table).__name__}")
        self.table = table

        self._geometries: list[_Geometry] = []
        self._by_instance: dict[int, list[_Geometry]] = {}
        for instance in self.instances:
            for part in instance.asset.parts:
                geometry = _Geometry(part, instance.world_from_object, instance.instance_id)
                self._geometries.append(geometry)
                self._by_instance.setdefault(instance.instance_id, []).append(geometry)
        self._planar_table = None
        if table is not None:
            geometry = _Geometry(table, np.eye(4), TABLE_ID)
            self._geometries.append(geometry)
            if _PlanarTable.fits(geometry):
                self._planar_table = _PlanarTable(geometry, len(self._geometries) - 1)
        self._id_lookup = np.array(
            [BACKGROUND_ID] + [g.instance_id for g in self._geometries], dtype=np.int32
        )
        self._scene = self._build(self._geometries)
        self._alone: dict[int, object] = {}
        self._blocker_boxes = self._make_blocker_boxes()
        self._window_points = [_window_points(self._by_instance[i]) for i in ids]

    @property
    def instance_ids(self) -> tuple[int, ...]:
        return tuple(instance.instance_id for instance in self.instances)

    def _make_blocker_boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Bounding boxes (float32, padded 1 µm) of each object and of the table, for the
        shadow-ray filter; beyond 8 objects their boxes merge into one."""
        groups = [self._by_instance[i] for i in self.instance_ids]
        if len(groups) > 8:
            groups = [[g for group in groups for g in group]]
        if self.table is not None:
            groups.append([self._geometries[-1]])
        boxes = []
        for group in groups:
            vertices = np.concatenate([g.vertices for g in group])
            pad = np.float32(1e-6)
            boxes.append((vertices.min(axis=0) - pad, vertices.max(axis=0) + pad))
        return boxes

    def _build(self, geometries: Sequence[_Geometry]):
        scene = self._rtcore_scene.EmbreeScene()
        for geometry in geometries:
            self._mesh_construction.TriangleMesh(scene, geometry.vertices, geometry.faces)
        if geometries:
            probe = np.zeros((1, 3), dtype=np.float32)
            scene.run(probe, probe + np.float32(1.0))
        return scene

    def _object_window(self, camera: PinholeCamera, k: int):
        """``(inside, outside)``: flat indices of the supersampled rays inside and outside the
        union of the objects' projected bounds (padded one sub-pixel), or ``None`` when the
        whole image must go through Embree (no planar table, an object reaching behind the
        camera, or the window covering most of the image)."""
        if self._planar_table is None:
            return None
        height, width = camera.height * k, camera.width * k
        window = np.zeros((height, width), dtype=bool)
        for points in self._window_points:
            uv, z = camera.project(points)
            if not (z > _NEAR_M).all():
                return None
            low = np.floor(uv.min(axis=0) * k).astype(int) - 1
            high = np.ceil(uv.max(axis=0) * k).astype(int) + 1
            c0, r0 = max(low[0], 0), max(low[1], 0)
            c1, r1 = min(high[0], width), min(high[1], height)
            if c1 > c0 and r1 > r0:
                window[r0:r1, c0:c1] = True
        window = window.reshape(-1)
        inside = np.flatnonzero(window)
        if inside.size > 0.6 * window.size:
            return None
        return inside, np.flatnonzero(~window)

    def _trace(self, camera: PinholeCamera, k: int, timer: _Timer) -> _Trace:
        """Cast the camera's k×k-supersampled rays: through Embree inside the objects'
        window, in closed form against a planar table elsewhere."""
        origins, directions = camera.ray_directions(k)
        timer.lap("rays")
        n = len(directions)
        if not self._geometries:
            return _Trace(np.full(n, -1, np.int32), np.zeros(n, np.float32), [])
        window = self._object_window(camera, k)
        if window is None:
            hits = self._scene.run(origins, directions, output=1)
            rays_of = None
        else:
            inside, outside = window
            subset = np.take(directions, inside, axis=0)
            hits = self._scene.run(origins[: len(subset)], subset, output=1)
            rays_of = inside
        geom_sub = hits["geomID"]
        segments = []
        for index in range(len(self._geometries)):
            selected = np.flatnonzero(geom_sub == index)
            if selected.size:
                rays = selected if rays_of is None else rays_of[selected]
                segments.append(
                    _Segment(
                        index,
                        rays,
                        hits["primID"][selected],
                        hits["u"][selected],
                        hits["v"][selected],
                        hits["tfar"][selected],
                    )
                )
        if rays_of is None:
            geom, tfar = geom_sub, hits["tfar"]
        else:
            geom = np.full(n, -1, dtype=np.int32)
            tfar = np.zeros(n, dtype=np.float32)
            geom[inside] = geom_sub
            tfar[inside] = hits["tfar"]
            eye = camera.world_from_camera[:3, 3].astype(np.float32)
            table = self._planar_table
            pieces = [(outside[:0], *table.intersect(eye, directions[:0])[1:])]
            for start in range(0, outside.size, 2 * _CHUNK):
                chunk = outside[start : start + 2 * _CHUNK]
                found, *rest = table.intersect(eye, np.take(directions, chunk, axis=0))
                pieces.append((chunk[found], *rest))
            rays, prim, u, v, t = (np.concatenate(column) for column in zip(*pieces, strict=True))
            geom[rays] = table.index
            tfar[rays] = t
            if rays.size:
                segments.append(_Segment(table.index, rays, prim, u, v, t))
        timer.lap("cast")
        return _Trace(geom, tfar, segments)

    def render(
        self,
        camera: PinholeCamera,
        light: Light | None = None,
        *,
        shadows: bool = False,
        supersample: int = 1,
        background=(0, 0, 0),
        timings: dict | None = None,
    ) -> RenderResult:
        """Render one view.

        ``supersample`` k casts k×k rays per pixel and box-filters the colour (anti-aliasing;
        costs about k² of the time; an even k costs one more cast for the pixel-centre id and
        depth maps, so prefer 3 to 2). ``shadows`` casts a second ray toward the light from
        each lit hit that could be shadowed. ``background`` is the RGB (0..255) of rays that
        hit nothing. ``timings``, when given, receives the seconds spent per stage (``rays``,
        ``cast``, ``shading``, ``texture``, ``shadows``, ``resolve``), added to its values.
        """
        light = Light() if light is None else light
        if not isinstance(camera, PinholeCamera):
            raise SceneError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
        if not isinstance(light, Light):
            raise SceneError(f"light must be a Light, got {type(light).__name__}")
        background = np.asarray(background, dtype=np.float64).reshape(-1)
        if background.size != 3 or not (background.min() >= 0 and background.max() <= 255):
            raise SceneError(f"background must be three values in 0..255, got {background}")
        k = supersample
        _, directions = camera.ray_directions(k)
        timer = _Timer(timings)
        trace = self._trace(camera, k, timer)

        eye = camera.world_from_camera[:3, 3].astype(np.float32)
        light_dir = np.asarray(light.direction, dtype=np.float32)
        channels = [np.full(len(trace.geom), np.float32(c)) for c in background]
        focal = math.sqrt(camera.fx * camera.fy) * k
        for segment in trace.segments:
            geometry = self._geometries[segment.geometry]
            texture = None
            if geometry.texture is not None:
                step = max(1, segment.rays.size // 512)
                level = geometry.mip_level(
                    segment.prim[::step],
                    segment.tfar[::step],
                    np.take(directions, segment.rays[::step], axis=0),
                    focal,
                )
                texture = geometry.mip(level)
                timer.lap("texture")
            for start in range(0, segment.rays.size, _CHUNK):
                chunk = slice(start, start + _CHUNK)
                rays = segment.rays[chunk]
                albedo, direct, normals = self._shade(
                    geometry,
                    segment.prim[chunk],
                    segment.u[chunk],
                    segment.v[chunk],
                    eye,
                    light_dir,
                    timer,
                    texture,
                )
                if shadows:
                    tfar = segment.tfar[chunk]
                    self._shadow(rays, tfar, direct, normals, eye, directions, light_dir)
                    timer.lap("shadows")
                direct *= np.float32(light.intensity)
                direct += np.float32(light.ambient)
                for channel, value in zip(channels, albedo, strict=True):
                    channel[rays] = value * direct
                timer.lap("shading")

        rgb = _resolve_rgb(channels, camera.height, camera.width, k)
        if k % 2 == 1:
            centre = slice(k // 2, None, k)
            geom = trace.geom.reshape(camera.height * k, camera.width * k)[centre, centre]
            tfar = trace.tfar.reshape(camera.height * k, camera.width * k)[centre, centre]
        else:
            centre_trace = self._trace(camera, 1, _Timer(None))
            geom = centre_trace.geom.reshape(camera.height, camera.width)
            tfar = centre_trace.tfar.reshape(camera.height, camera.width)
        ids = self._id_lookup[geom + 1]
        depth = np.where(geom >= 0, tfar, np.float32(0.0)).astype(np.float32)
        timer.lap("resolve")
        return RenderResult(rgb=rgb, instance_ids=np.ascontiguousarray(ids), depth=depth)

    def _shade(self, geometry, prim, b1, b2, eye, light_dir, timer, texture):
        """For hits on one geometry: (albedo R, G, B in 0..255 as arrays or scalars,
        clamped n·l, (3, n) unit geometric normals facing the camera)."""
        b0 = np.float32(1.0) - b1 - b2
        plane = np.take(geometry.plane, prim, axis=1)
        facing = plane[0] * eye[0] + plane[1] * eye[1] + plane[2] * eye[2] >= plane[3]
        sign = np.where(facing, np.float32(1.0), np.float32(-1.0))
        normals = plane[:3]
        normals *= sign
        if geometry.flat:
            direct = normals[0] * light_dir[0] + normals[1] * light_dir[1]
            direct += normals[2] * light_dir[2]
        else:
            n = np.take(geometry.corner_normals, prim, axis=1)
            nx = b0 * n[0] + b1 * n[3] + b2 * n[6]
            ny = b0 * n[1] + b1 * n[4] + b2 * n[7]
            nz = b0 * n[2] + b1 * n[5] + b2 * n[8]
            length = np.sqrt(nx * nx + ny * ny + nz * nz)
            np.maximum(length, np.float32(1e-12), out=length)
            direct = nx * light_dir[0] + ny * light_dir[1] + nz * light_dir[2]
            direct *= sign
            direct /= length
        np.maximum(direct, np.float32(0.0), out=direct)
        timer.lap("shading")

        if texture is not None:
            t = np.take(geometry.corner_uv, prim, axis=1)
            u = b0 * t[0] + b1 * t[2] + b2 * t[4]
            v = b0 * t[1] + b1 * t[3] + b2 * t[5]
            albedo = _bilinear(texture, u, v)
            if (geometry.base != 1.0).any():
                for channel, base in zip(albedo, geometry.base, strict=True):
                    channel *= base
            timer.lap("texture")
        elif geometry.corner_colors is not None:
            c = np.take(geometry.corner_colors, prim, axis=1)
            albedo = [b0 * c[i] + b1 * c[3 + i] + b2 * c[6 + i] for i in range(3)]
        else:
            albedo = list(geometry.base)
        return albedo, direct, normals

    def _shadow(self, rays, tfar, direct, normals, eye, directions, light_dir) -> None:
        """Zero the direct light of the hits whose ray toward the light is blocked.

        Only hits with n·l > 0 whose light ray crosses some object's (or the table's) bounding
        box are cast; the ray starts 0.1 mm off the surface along the geometric normal on the
        camera's side, which avoids self-shadowing acne.
        """
        lit = np.flatnonzero(direct > 0)
        if lit.size == 0:
            return
        t = tfar[lit]
        d = np.take(directions, rays[lit], axis=0)
        offset = np.float32(_SHADOW_OFFSET_M)
        points = [eye[i] + d[:, i] * t + normals[i, lit] * offset for i in range(3)]
        maybe = self._may_block(points, light_dir)
        if not maybe.any():
            return
        lit = lit[maybe]
        origins = np.stack([p[maybe] for p in points], axis=1)
        blocked = self._scene.run(origins, light_dir.reshape(1, 3).copy(), query="OCCLUDED")
        direct[lit[blocked != -1]] = 0.0

    def _may_block(self, points, light_dir) -> np.ndarray:
        """Whether the ray from each point (x, y, z arrays) toward the light enters any
        blocker bounding box (slab test): a conservative filter before casting shadow rays."""
        hit = np.zeros(len(points[0]), dtype=bool)
        for low, high in self._blocker_boxes:
            near = np.zeros(len(points[0]), dtype=np.float32)
            far = np.full(len(points[0]), np.float32(np.inf))
            inside = np.ones(len(points[0]), dtype=bool)
            for axis in range(3):
                p, step = points[axis], float(light_dir[axis])
                if abs(step) < 1e-12:
                    inside &= (p >= low[axis]) & (p <= high[axis])
                    continue
                t_low = (low[axis] - p) * np.float32(1.0 / step)
                t_high = (high[axis] - p) * np.float32(1.0 / step)
                if step < 0:
                    t_low, t_high = t_high, t_low
                np.maximum(near, t_low, out=near)
                np.minimum(far, t_high, out=far)
            hit |= inside & (far >= near)
        return hit

    def render_ids(self, camera: PinholeCamera, only_instance: int | None = None) -> np.ndarray:
        """The H×W int32 id map at pixel centres, without shading.

        With ``only_instance=k`` the scene holds object ``k`` alone (nothing occludes it; no
        table): pixels that see it are ``k``, all others :data:`BACKGROUND_ID`. Only rays inside
        its amodal box are cast, against a per-object Embree scene built once and cached.
        """
        if only_instance is None:
            geom = self._trace(camera, 1, _Timer(None)).geom
            return self._id_lookup[geom + 1].reshape(camera.height, camera.width)
        geometries = self._instance_geometries(only_instance)
        ids = np.full((camera.height, camera.width), BACKGROUND_ID, dtype=np.int32)
        box = self.amodal_box(camera, only_instance)
        if box is None:
            return ids
        c0, r0 = int(math.floor(box[0])), int(math.floor(box[1]))
        c1, r1 = int(math.ceil(box[2])), int(math.ceil(box[3]))
        scene = self._alone.get(only_instance)
        if scene is None:
            scene = self._alone[only_instance] = self._build(geometries)
        origins, directions = camera.ray_directions(1)
        window = directions.reshape(camera.height, camera.width, 3)[r0:r1, c0:c1]
        window = np.ascontiguousarray(window.reshape(-1, 3))
        prim = scene.run(origins[: len(window)], window)
        ids[r0:r1, c0:c1] = np.where(prim >= 0, only_instance, BACKGROUND_ID).reshape(
            r1 - r0, c1 - c0
        )
        return ids

    def _instance_geometries(self, instance_id: int) -> list[_Geometry]:
        geometries = self._by_instance.get(instance_id)
        if geometries is None:
            known = list(self.instance_ids)
            raise SceneError(f"no instance {instance_id!r} in this scene, which has {known}")
        return geometries

    def amodal_box(self, camera: PinholeCamera, instance_id: int) -> np.ndarray | None:
        """The amodal box: the extent of ALL of the object's surface (occluded or not) in the
        image, as float pixel xyxy clipped to the image, or ``None`` when no part of it lies in
        front of the camera inside the image.

        It projects every mesh vertex; where the mesh crosses the camera's near plane
        (1 mm), edge crossings on that plane are projected too, so the box stays exact for
        objects partly behind the camera.
        """
        points = []
        for geometry in self._instance_geometries(instance_id):
            uv, z = camera.project(geometry.vertices64)
            front = z > _NEAR_M
            if front.all():
                points.append(uv)
                continue
            if not front.any():
                continue
            points.append(uv[front])
            start = geometry.faces.reshape(-1).astype(np.int64)
            end = geometry.faces[:, [1, 2, 0]].reshape(-1).astype(np.int64)
            crossing = front[start] != front[end]
            a, b = start[crossing], end[crossing]
            t = (_NEAR_M - z[a]) / (z[b] - z[a])
            va, vb = geometry.vertices64[a], geometry.vertices64[b]
            on_plane = va + (vb - va) * t[:, None]
            points.append(camera.project(on_plane)[0])
        if not points:
            return None
        uv = np.concatenate(points)
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) == 0:
            return None
        low = np.clip(uv.min(axis=0), 0, (camera.width, camera.height))
        high = np.clip(uv.max(axis=0), 0, (camera.width, camera.height))
        if high[0] <= low[0] or high[1] <= low[1]:
            return None
        return np.array([low[0], low[1], high[0], high[1]], dtype=np.float64)

    @staticmethod
    def modal_box(instance_ids: np.ndarray, instance_id: int) -> np.ndarray | None:
        """The modal (visible) box: the pixel-edge extent of the object's pixels in the id map,
        float xyxy (a single pixel at column c, row r is ``[c, r, c + 1, r + 1]``), or ``None``
        when no pixel shows it."""
        mask = np.asarray(instance_ids) == instance_id
        cols = np.flatnonzero(mask.any(axis=0))
        if cols.size == 0:
            return None
        rows = np.flatnonzero(mask.any(axis=1))
        return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float64)

    def visibility(
        self, camera: PinholeCamera, instance_ids: np.ndarray, instance_id: int
    ) -> float:
        """The fraction of the object's pixels that are visible: its pixels in ``instance_ids``
        (rendered from ``camera``) over its pixels when rendered alone from the same camera.
        0.0 when it would cover no pixel at all."""
        instance_ids = np.asarray(instance_ids)
        if instance_ids.shape != (camera.height, camera.width):
            raise SceneError(
                f"instance_ids shape {instance_ids.shape} does not match the camera "
                f"({camera.height}, {camera.width})"
            )
        alone = int(np.count_nonzero(self.render_ids(camera, only_instance=instance_id) >= 0))
        if alone == 0:
            return 0.0
        visible = int(np.count_nonzero(instance_ids == instance_id))
        return min(1.0, visible / alone)


def _window_points(geometries: Sequence[_Geometry]) -> np.ndarray:
    """Points whose projection bounds an object's image: all its vertices when there are at
    most ``_WINDOW_VERTEX_LIMIT`` (exact, cheap), else the 8 corners of its bounding box."""
    vertices = np.concatenate([g.vertices64 for g in geometries])
    if len(vertices) <= _WINDOW_VERTEX_LIMIT:
        return vertices
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    pick = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
    return np.where(pick, high, low)


def _resolve_rgb(channels, height: int, width: int, k: int) -> np.ndarray:
    """Box-filter k×k sub-samples per pixel and round to H×W×3 uint8."""
    rgb = np.empty((height, width, 3), dtype=np.uint8)
    for index, channel in enumerate(channels):
        grid = channel.reshape(height, k, width, k)
        total = grid[:, 0, :, 0].copy()
        for i in range(k):
            for j in range(k):
                if i or j:
                    total += grid[:, i, :, j]
        if k > 1:
            total *= np.float32(1.0 / (k * k))
        total += np.float32(0.5)
        np.clip(total, 0, 255, out=total)
        rgb[..., index] = total
    return rgb

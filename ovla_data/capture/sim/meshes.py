"""Object meshes for the simulated rig: loading, normalising and procedural tables.

Mesh files rarely say their units (STL parts come in millimetres or inches), so every mesh is
rescaled to a requested longest side in metres, turned z-up, centred on x/y and set to rest on
z = 0. Multi-part files (glTF scenes) stay split into parts, each with its own texture, so a
scanned object with several 4k textures never becomes one giant atlas.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ovla_data.errors import OvlaError

SUPPORTED_EXTENSIONS = (".obj", ".glb", ".gltf", ".stl", ".ply", ".off")
DEFAULT_COLOR = (180, 180, 180)
_CREASE_PAIR_LIMIT = 8_000_000


class MeshLoadError(OvlaError):
    """A mesh file that is missing, of an unsupported kind, unreadable or empty."""


def _rgb(value, what: str) -> np.ndarray:
    color = np.asarray(value).reshape(-1)[:3]
    if color.size != 3 or not np.isfinite(color).all() or color.min() < 0 or color.max() > 255:
        raise OvlaError(f"{what} must be three values in 0..255, got {value!r}")
    return np.round(color).astype(np.uint8)


@dataclass(frozen=True, eq=False)
class MeshPart:
    """One renderable piece of an object: a triangle mesh in the object frame (metres).

    ``vertices`` V×3 float64, ``faces`` F×3 int64 indices, ``vertex_normals`` V×3 unit vectors.
    ``uv`` (V×2, OpenGL convention: v = 0 is the bottom row of the image, repeating outside
    [0, 1]) and ``texture`` (H×W×3 uint8) come together or not at all. The albedo is the
    texture times ``base_color``/255 when textured, else the per-vertex ``vertex_colors``
    (V×3 uint8) when present, else ``base_color``. ``flat`` shades with face normals.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    base_color: np.ndarray = DEFAULT_COLOR
    flat: bool = False
    vertex_colors: np.ndarray | None = None
    name: str = ""

    def __post_init__(self) -> None:
        vertices = np.asarray(self.vertices, dtype=np.float64)
        faces = np.asarray(self.faces, dtype=np.int64)
        normals = np.asarray(self.vertex_normals, dtype=np.float64)
        label = self.name or "mesh part"
        if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
            raise MeshLoadError(f"{label}: vertices must be finite V×3, got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise MeshLoadError(f"{label}: faces must be F×3 with F > 0, got {faces.shape}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise MeshLoadError(f"{label}: face indices outside 0..{len(vertices) - 1}")
        if normals.shape != vertices.shape:
            raise MeshLoadError(f"{label}: vertex_normals must be {vertices.shape}")
        if (self.uv is None) != (self.texture is None):
            raise MeshLoadError(f"{label}: uv and texture must be given together")
        arrays = {"vertices": vertices, "faces": faces, "vertex_normals": normals}
        if self.uv is not None:
            uv = np.asarray(self.uv, dtype=np.float64)
            texture = np.asarray(self.texture)
            if uv.shape != (len(vertices), 2) or not np.isfinite(uv).all():
                raise MeshLoadError(f"{label}: uv must be finite {(len(vertices), 2)}")
            if texture.dtype != np.uint8 or texture.ndim != 3 or texture.shape[2] != 3:
                raise MeshLoadError(f"{label}: texture must be H×W×3 uint8, got {texture.shape}")
            arrays.update(uv=uv, texture=np.ascontiguousarray(texture))
        if self.vertex_colors is not None:
            colors = np.asarray(self.vertex_colors)
            if colors.shape != (len(vertices), 3) or colors.dtype != np.uint8:
                raise MeshLoadError(f"{label}: vertex_colors must be uint8 {(len(vertices), 3)}")
            arrays["vertex_colors"] = colors
        arrays["base_color"] = _rgb(self.base_color, f"{label}: base_color")
        for key, array in arrays.items():
            if array is getattr(self, key) and array.flags.writeable:
                array = array.copy()
            array.flags.writeable = False
            object.__setattr__(self, key, array)
        object.__setattr__(self, "flat", bool(self.flat))

    @property
    def face_normals(self) -> np.ndarray:
        """F×3 unit normals from the winding (counter-clockwise seen from outside)."""
        tri = self.vertices[self.faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


@dataclass(frozen=True, eq=False)
class MeshAsset:
    """An object ready for the rig: its parts in one object frame, z-up, metres, centred on
    x/y and resting on z = 0. ``name`` is the file stem."""

    name: str
    parts: tuple[MeshPart, ...]

    def __post_init__(self) -> None:
        parts = tuple(self.parts)
        if not parts:
            raise MeshLoadError(f"mesh asset {self.name!r} has no parts")
        object.__setattr__(self, "parts", parts)

    @property
    def bounds(self) -> np.ndarray:
        """2×3 axis-aligned bounds ``[min, max]`` in the object frame (metres)."""
        vertices = np.concatenate([part.vertices for part in self.parts])
        return np.stack([vertices.min(axis=0), vertices.max(axis=0)])

    @property
    def extent(self) -> np.ndarray:
        """Size of the bounding box along x, y, z in metres."""
        low, high = self.bounds
        return high - low

    @property
    def n_faces(self) -> int:
        return sum(len(part.faces) for part in self.parts)

    def without_textures(self, color=None) -> MeshAsset:
        """The same geometry with textures and vertex colours dropped, in ``color`` (RGB
        0..255) or each part's base colour: for ablations and texture-randomisation rigs."""
        parts = tuple(
            replace(
                part,
                uv=None,
                texture=None,
                vertex_colors=None,
                base_color=part.base_color if color is None else color,
            )
            for part in self.parts
        )
        return MeshAsset(self.name, parts)


def load_mesh(
    path,
    *,
    target_size_m: float,
    up_axis: str = "auto",
    flat_shading: bool | None = None,
    crease_angle_deg: float = 30.0,
) -> MeshAsset:
    """Load a mesh file as a :class:`MeshAsset` whose longest side is ``target_size_m`` metres.

    ``up_axis`` is the file's up axis: ``"z"``, ``"y"`` (rotated +90° about x so that +y becomes
    +z) or ``"auto"`` (``"y"`` for glTF/GLB, which are y-up by specification, else ``"z"``).
    ``flat_shading``: ``True`` shades every face flat, ``False`` smooths with the file's (or
    trimesh's area-weighted) vertex normals, ``None`` (auto) keeps those normals for textured or
    vertex-coloured meshes and, for plain meshes such as CAD STL parts, smooths only across
    edges sharper than ``crease_angle_deg`` (vertices are split at sharper edges), so machined
    faces stay crisp while cylinders stay round. Raises :class:`MeshLoadError` with a one-line
    message for a missing file, an unsupported extension, an unreadable or an empty mesh.
    """
    path = Path(path)
    if not (isinstance(target_size_m, (int, float)) and math.isfinite(target_size_m)) or (
        target_size_m <= 0
    ):
        raise MeshLoadError(f"target_size_m must be a positive number of metres: {target_size_m}")
    if up_axis not in ("auto", "y", "z"):
        raise MeshLoadError(f"up_axis must be 'auto', 'y' or 'z', got {up_axis!r}")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_EXTENSIONS:
        raise MeshLoadError(
            f"unsupported mesh file {path.name!r}: use one of {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    if not path.is_file():
        raise MeshLoadError(f"mesh file not found: {path}")
    import trimesh

    try:
        loaded = trimesh.load(str(path))
    except Exception as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise MeshLoadError(f"cannot read mesh {path.name!r}: {reason}") from None

    if isinstance(loaded, trimesh.Scene):
        pieces = []
        for node in loaded.graph.nodes_geometry:
            transform, geometry_name = loaded.graph[node]
            geometry = loaded.geometry.get(geometry_name)
            if isinstance(geometry, trimesh.Trimesh):
                pieces.append((str(geometry_name), np.asarray(transform, np.float64), geometry))
    elif isinstance(loaded, trimesh.Trimesh):
        pieces = [(path.stem, np.eye(4), loaded)]
    else:
        pieces = []
    pieces = [piece for piece in pieces if len(piece[2].faces) > 0]
    if not pieces:
        raise MeshLoadError(f"mesh file {path.name!r} has no triangles")

    if up_axis == "auto":
        up_axis = "y" if suffix in (".glb", ".gltf") else "z"
    to_z_up = np.eye(4)
    if up_axis == "y":
        to_z_up[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]

    raw = []
    for name, transform, mesh in pieces:
        transform = to_z_up @ transform
        linear = transform[:3, :3]
        vertices = np.asarray(mesh.vertices, np.float64) @ linear.T + transform[:3, 3]
        normal_map = np.linalg.inv(linear).T
        normals = np.asarray(mesh.vertex_normals, np.float64) @ normal_map.T
        faces = np.asarray(mesh.faces, np.int64)
        if np.linalg.det(linear) < 0:
            faces = faces[:, ::-1]
        raw.append((name, vertices, faces, _unit(normals), mesh.visual))

    all_vertices = np.concatenate([item[1] for item in raw])
    low, high = all_vertices.min(axis=0), all_vertices.max(axis=0)
    size = float((high - low).max())
    if not size > 0:
        raise MeshLoadError(f"mesh file {path.name!r} is degenerate (zero size)")
    scale = target_size_m / size
    offset = np.array([(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, low[2]])

    parts = []
    for name, vertices, faces, normals, visual in raw:
        vertices = (vertices - offset) * scale
        uv, texture, base_color, vertex_colors = _read_visual(visual, len(vertices))
        flat = bool(flat_shading)
        if flat_shading is None and uv is None and vertex_colors is None:
            vertices, faces, normals = _crease_normals(vertices, faces, crease_angle_deg, normals)
        parts.append(
            MeshPart(
                vertices=vertices,
                faces=faces,
                vertex_normals=normals,
                uv=uv,
                texture=texture,
                base_color=base_color,
                flat=flat,
                vertex_colors=vertex_colors,
                name=name,
            )
        )
    return MeshAsset(path.stem, tuple(parts))


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return np.divide(vectors, length, out=np.zeros_like(vectors), where=length > 0)


def _image_rgb(image) -> np.ndarray | None:
    if image is None:
        return None
    array = np.asarray(image.convert("RGB"), dtype=np.uint8)
    return array if array.ndim == 3 and array.shape[0] > 0 and array.shape[1] > 0 else None


def _read_visual(visual, n_vertices: int):
    """(uv, texture, base_color, vertex_colors) from a trimesh visual."""
    kind = type(visual).__name__
    if kind == "TextureVisuals":
        material = getattr(visual, "material", None)
        if type(material).__name__ == "PBRMaterial":
            image = material.baseColorTexture
            factor = material.baseColorFactor
            color = np.asarray(factor)[:3] if factor is not None else None
        else:
            image = getattr(material, "image", None)
            diffuse = getattr(material, "diffuse", None)
            color = np.asarray(diffuse)[:3] if diffuse is not None else None
        texture = _image_rgb(image)
        uv = getattr(visual, "uv", None)
        if texture is not None and uv is not None and len(uv) == n_vertices:
            color = (255, 255, 255) if color is None else color
            return np.asarray(uv, np.float64), texture, color, None
        if color is None and material is not None:
            color = np.asarray(material.main_color)[:3]
        return None, None, DEFAULT_COLOR if color is None else color, None
    if kind == "ColorVisuals" and visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.uint8)[:, :3]
        if len(colors) == n_vertices:
            return None, None, colors.mean(axis=0), np.ascontiguousarray(colors)
    if kind == "ColorVisuals" and visual.kind == "face":
        colors = np.asarray(visual.face_colors, dtype=np.uint8)[:, :3]
        return None, None, np.median(colors, axis=0), None
    return None, None, DEFAULT_COLOR, None


def _crease_normals(vertices, faces, angle_deg, fallback_normals):
    """Vertex normals averaged only over faces within ``angle_deg`` of each other.

    Each face corner gets the area-weighted mean normal of the faces around its vertex whose
    normals are within the crease angle of its own face; vertices are then split wherever the
    corners of one vertex disagree. Falls back to ``fallback_normals`` when the corner/face pairs
    would exceed ``_CREASE_PAIR_LIMIT`` (dense meshes with huge vertex valences).
    """
    n_faces = len(faces)
    corner_vertex = faces.reshape(-1)
    corner_face = np.repeat(np.arange(n_faces), 3)
    degree = np.bincount(corner_vertex, minlength=len(vertices))
    corner_degree = degree[corner_vertex]
    n_pairs = int(corner_degree.sum())
    if n_pairs > _CREASE_PAIR_LIMIT:
        return vertices, faces, fallback_normals

    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    unit = _unit(cross)
    order = np.argsort(corner_vertex, kind="stable")
    faces_by_vertex = corner_face[order]
    first = np.concatenate([[0], np.cumsum(degree)[:-1]])

    pair_corner = np.repeat(np.arange(3 * n_faces), corner_degree)
    block_start = np.repeat(np.cumsum(corner_degree) - corner_degree, corner_degree)
    within = np.arange(n_pairs) - block_start
    other_face = faces_by_vertex[first[corner_vertex][pair_corner] + within]
    cos_limit = math.cos(math.radians(angle_deg))
    keep = np.einsum("ij,ij->i", unit[corner_face[pair_corner]], unit[other_face]) >= cos_limit
    corners = pair_corner[keep]
    weighted = cross[other_face[keep]]
    summed = np.stack(
        [np.bincount(corners, weights=weighted[:, k], minlength=3 * n_faces) for k in range(3)],
        axis=1,
    )
    corner_normals = _unit(summed)
    missing = ~np.any(corner_normals, axis=1)
    corner_normals[missing] = unit[corner_face[missing]]

    keys = np.column_stack([corner_vertex.astype(np.float64), corner_normals])
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    new_vertices = vertices[unique[:, 0].astype(np.int64)]
    return new_vertices, inverse.reshape(n_faces, 3).astype(np.int64), unique[:, 1:]


def checker_texture(
    size_px: int = 256,
    squares: int = 8,
    colors=((200, 200, 200), (70, 70, 70)),
) -> np.ndarray:
    """A ``size_px``×``size_px`` RGB uint8 checkerboard with ``squares`` squares per side."""
    cell = np.arange(size_px) * squares // size_px
    parity = (cell[:, None] + cell[None, :]) % 2
    palette = np.stack([_rgb(colors[0], "checker colour"), _rgb(colors[1], "checker colour")])
    return palette[parity]


def _smooth_noise(rng: np.random.Generator, size_px: int, cells_y: int, cells_x: int | None = None):
    """Tileable value noise in [0, 1]: smoothstep upsampling of a random ``cells_y × cells_x``
    grid to ``size_px``² pixels."""
    cells_x = cells_y if cells_x is None else cells_x
    grid = rng.random((cells_y, cells_x))

    def axis(cells):
        coords = np.arange(size_px) * cells / size_px
        i0 = np.floor(coords).astype(int)
        t = coords - i0
        return i0, (i0 + 1) % cells, t * t * (3 - 2 * t)

    y0, y1, ty = axis(cells_y)
    x0, x1, tx = axis(cells_x)
    rows = grid[y0] * (1 - ty)[:, None] + grid[y1] * ty[:, None]
    return rows[:, x0] * (1 - tx)[None, :] + rows[:, x1] * tx[None, :]


def wood_texture(
    rng: np.random.Generator, size_px: int = 512, base_color=(150, 105, 62)
) -> np.ndarray:
    """A seeded, tileable wood-grain RGB uint8 texture: bands along the image x axis, warped by
    low-frequency noise, with fine streaks."""
    warp = _smooth_noise(rng, size_px, 3, 2)
    rows = np.arange(size_px)[:, None] / size_px
    bands = 0.5 + 0.5 * np.sin(2 * np.pi * (rows * int(rng.integers(5, 10)) + 1.5 * warp))
    streaks = _smooth_noise(rng, size_px, 128, 4)
    speckle = _smooth_noise(rng, size_px, 256, 32)
    shade = 0.72 + 0.18 * bands**3 + 0.12 * streaks + 0.05 * speckle
    color = _rgb(base_color, "wood base colour").astype(np.float64)
    return np.clip(color[None, None, :] * shade[..., None], 0, 255).astype(np.uint8)


def noise_texture(
    rng: np.random.Generator, size_px: int = 256, base_color=(128, 128, 128), amplitude=40.0
) -> np.ndarray:
    """A seeded, tileable mottled RGB uint8 texture: ``base_color`` ± ``amplitude``."""
    noise = 0.6 * _smooth_noise(rng, size_px, 8) + 0.4 * _smooth_noise(rng, size_px, 32)
    color = _rgb(base_color, "noise base colour").astype(np.float64)
    return np.clip(color + amplitude * (2 * noise[..., None] - 1), 0, 255).astype(np.uint8)


def make_table_part(
    size_m,
    texture: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    *,
    tile_m: float | None = None,
) -> MeshPart:
    """A table top: one rectangle (two triangles) in the plane z = 0, centred on the origin.

    ``size_m`` is the side (metres) of a square top or its ``(x, y)`` sizes. ``texture`` is an
    H×W×3 uint8 image; ``None`` draws a wood texture from ``rng`` (seed 0 when ``rng`` is also
    ``None``). The texture repeats every ``tile_m`` metres (default: once across the longer side)
    with square texels. Objects rest on this plane, so place them with z = 0 in the world.
    """
    sx, sy = (float(size_m), float(size_m)) if np.isscalar(size_m) else map(float, size_m)
    if not (sx > 0 and sy > 0 and math.isfinite(sx) and math.isfinite(sy)):
        raise OvlaError(f"table size must be positive metres, got {size_m!r}")
    if texture is None:
        texture = wood_texture(rng if rng is not None else np.random.default_rng(0))
    texture = np.asarray(texture)
    tile = float(tile_m) if tile_m is not None else max(sx, sy)
    if not tile > 0:
        raise OvlaError(f"table tile_m must be positive metres, got {tile_m!r}")
    height, width = texture.shape[:2]
    tile_u, tile_v = tile, tile * height / width
    x, y = sx / 2, sy / 2
    vertices = np.array([[-x, -y, 0.0], [x, -y, 0.0], [x, y, 0.0], [-x, y, 0.0]])
    uv = np.column_stack([(vertices[:, 0] + x) / tile_u, (vertices[:, 1] + y) / tile_v])
    return MeshPart(
        vertices=vertices,
        faces=np.array([[0, 1, 2], [0, 2, 3]]),
        vertex_normals=np.tile([0.0, 0.0, 1.0], (4, 1)),
        uv=uv,
        texture=texture,
        base_color=(255, 255, 255),
        flat=True,
        name="table",
    )

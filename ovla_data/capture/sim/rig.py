"""The rig: a pydantic-validated TOML of cameras, table, lighting, placement and objects.

``load_rig(None)`` gives the ObjectVLA-like preset (``presets/objectvla.toml``); a user's TOML
is read on top of its ``preset`` (default ``objectvla``): tables it names replace the preset's,
so a rig file only says what differs. Mesh paths are relative to the TOML's folder. Units:
metres and degrees; intrinsics in pixels, OpenCV convention.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ovla_data.errors import OvlaError

PRESETS_DIR = Path(__file__).parent / "presets"
ASSETS_DIR = Path(__file__).parent / "assets"

Vec3 = tuple[float, float, float]
Range = tuple[float, float]


class RigError(OvlaError):
    """A rig file or preset that is not valid."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CameraSpec(_Spec):
    """One virtual camera: size, intrinsics (or ``hfov_deg``), pose as eye/target, jitter.

    Jitter is drawn per capture: the eye and the target move uniformly within
    ``jitter_eye_m`` / ``jitter_target_m`` metres per axis, the focal lengths scale by up to
    ``jitter_focal`` (relative) and the principal point moves up to ``jitter_principal_px``.
    """

    name: str = Field(min_length=1)
    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    hfov_deg: float | None = Field(default=None, gt=0, lt=180)
    fx: float | None = Field(default=None, gt=0)
    fy: float | None = Field(default=None, gt=0)
    cx: float | None = None
    cy: float | None = None
    eye: Vec3
    target: Vec3
    up: Vec3 = (0.0, 0.0, 1.0)
    jitter_eye_m: float = Field(default=0.0, ge=0)
    jitter_target_m: float = Field(default=0.0, ge=0)
    jitter_focal: float = Field(default=0.0, ge=0, lt=0.5)
    jitter_principal_px: float = Field(default=0.0, ge=0)

    @model_validator(mode="after")
    def _intrinsics_given(self) -> CameraSpec:
        explicit = [self.fx, self.fy, self.cx, self.cy]
        if self.hfov_deg is None and any(v is None for v in explicit):
            raise ValueError(f"camera {self.name!r} needs hfov_deg or all of fx, fy, cx, cy")
        if self.hfov_deg is not None and any(v is not None for v in explicit):
            raise ValueError(f"camera {self.name!r}: give hfov_deg or fx, fy, cx, cy, not both")
        if math.dist(self.eye, self.target) < 1e-6:
            raise ValueError(f"camera {self.name!r}: eye and target are the same point")
        return self

    def intrinsics(self, width: int | None = None, height: int | None = None
                   ) -> tuple[float, float, float, float, int, int]:
        """(fx, fy, cx, cy, width, height) in pixels, rescaled to another image size if asked."""
        w, h = width or self.width, height or self.height
        if self.hfov_deg is not None:
            f = self.width / 2.0 / math.tan(math.radians(self.hfov_deg) / 2.0)
            fx = fy = f
            cx, cy = self.width / 2.0, self.height / 2.0
        else:
            fx, fy, cx, cy = self.fx, self.fy, self.cx, self.cy  # type: ignore[assignment]
        sx, sy = w / self.width, h / self.height
        return fx * sx, fy * sy, cx * sx, cy * sy, w, h


class TableSpec(_Spec):
    """The table top (plane z = 0, centred) and how its surface is drawn per capture."""

    size_m: tuple[float, float] = (1.2, 1.0)
    textures: list[Literal["wood", "checker", "noise", "plain"]] = Field(
        default_factory=lambda: ["wood", "checker", "noise"], min_length=1)


class LightingSpec(_Spec):
    """Ranges a directional light is drawn from per capture (degrees; unitless factors)."""

    azimuth_deg: Range = (0.0, 360.0)
    elevation_deg: Range = (35.0, 80.0)
    intensity: Range = (0.55, 0.85)
    ambient: Range = (0.2, 0.4)


class PlacementSpec(_Spec):
    """Where objects stand and how visible a capture's target must be."""

    area_m: tuple[float, float] = (0.3, 0.24)
    distractors: tuple[int, int] = (0, 2)
    lying_probability: float = Field(default=0.15, ge=0, le=1)
    min_visibility: float = Field(default=0.5, ge=0, le=1)
    max_attempts: int = Field(default=8, ge=1, le=100)


class RenderSpec(_Spec):
    supersample: int = Field(default=1, ge=1, le=4)
    shadows: bool = True
    jpeg_quality: int = Field(default=92, ge=50, le=100)


class EpisodeSpec(_Spec):
    """Scripted robot episodes: the end effector flies from ``home`` to above the target."""

    task: Literal["move-to"] = "move-to"
    steps: int = Field(default=20, ge=2, le=1000)
    fps: float = Field(default=10.0, gt=0)
    objects: tuple[int, int] = (3, 6)
    hover_m: float = Field(default=0.15, gt=0)
    home: Vec3 = (-0.2, 0.0, 0.45)
    annotated_camera: str = "right"


class ObjectSpec(_Spec):
    """A mesh to capture: its file, name (default: file stem), longest side in metres, up axis
    and the colour of untextured parts."""

    mesh: Path
    name: str | None = None
    size_m: float = Field(default=0.15, gt=0, le=5)
    up_axis: Literal["auto", "y", "z"] = "auto"
    color: tuple[int, int, int] | None = None
    flat_shading: bool | None = None

    @property
    def display_name(self) -> str:
        return self.name or self.mesh.stem


class Rig(_Spec):
    name: str = "objectvla"
    preset: str | None = None
    cameras: list[CameraSpec] = Field(alias="camera", min_length=1)
    image_cameras: list[str] | None = None
    table: TableSpec = Field(default_factory=TableSpec)
    lighting: LightingSpec = Field(default_factory=LightingSpec)
    placement: PlacementSpec = Field(default_factory=PlacementSpec)
    render: RenderSpec = Field(default_factory=RenderSpec)
    episodes: EpisodeSpec = Field(default_factory=EpisodeSpec)
    objects: list[ObjectSpec] = Field(default_factory=list, alias="object")

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    @model_validator(mode="after")
    def _cameras_known(self) -> Rig:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        for name in (self.image_cameras or []) + [self.episodes.annotated_camera]:
            if name not in names:
                raise ValueError(f"camera {name!r} is not one of the rig's cameras {names}")
        return self

    def camera(self, name: str) -> CameraSpec:
        for camera in self.cameras:
            if camera.name == name:
                return camera
        raise RigError(f"no camera {name!r} in rig {self.name!r}: {[c.name for c in self.cameras]}")

    def capture_cameras(self) -> list[CameraSpec]:
        names = self.image_cameras or [c.name for c in self.cameras]
        return [self.camera(n) for n in names]


def list_presets() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml"))


def _read_toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RigError(f"rig file not found: {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise RigError(f"{path} is not valid TOML: {err}") from None


def _validation_message(source: str, err: ValidationError) -> str:
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "rig"
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    return f"{source}: {where}: {first['msg']}{more}"


def shipped_objects() -> list[ObjectSpec]:
    """The meshes that ship with ovla-data (``assets/objects.toml``), with absolute paths."""
    data = _read_toml(ASSETS_DIR / "objects.toml")
    specs = []
    for entry in data.get("object", []):
        spec = ObjectSpec.model_validate(entry)
        specs.append(spec.model_copy(update={"mesh": ASSETS_DIR / spec.mesh}))
    return specs


def load_rig(path: str | Path | None = None, *, preset: str | None = None) -> Rig:
    """The rig of a TOML file (on top of its preset), or the preset alone when ``path`` is None.

    Without objects, the shipped meshes are used. Every problem is a one-line ``RigError``.
    """
    user = _read_toml(Path(path)) if path is not None else {}
    base_name = preset or user.get("preset") or "objectvla"
    base_path = PRESETS_DIR / f"{base_name}.toml"
    if not base_path.is_file():
        raise RigError(f"unknown rig preset {base_name!r}; presets: {', '.join(list_presets())}")
    data = _read_toml(base_path)
    data.update(user)
    data["preset"] = base_name
    if path is not None:
        folder = Path(path).resolve().parent
        for entry in data.get("object", []):
            if isinstance(entry, dict) and "mesh" in entry:
                mesh = Path(entry["mesh"]).expanduser()
                entry["mesh"] = mesh if mesh.is_absolute() else folder / mesh
    try:
        rig = Rig.model_validate(data)
    except ValidationError as err:
        raise RigError(_validation_message(str(path or base_path), err)) from None
    if not rig.objects:
        rig = rig.model_copy(update={"objects": shipped_objects()})
    return rig

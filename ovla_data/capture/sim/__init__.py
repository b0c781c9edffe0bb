"""The simulated capture rig: object meshes on a table, seen by virtual robot cameras.

Renders RGB, instance-id and depth images with Embree ray casting and derives exact ground truth
from them: modal boxes (visible pixels), amodal boxes (the whole projected mesh) and visibility
fractions. Importing this package needs only numpy; trimesh and embreex load on first use.
"""

from .camera import CameraError, PinholeCamera, look_at
from .meshes import (
    MeshAsset,
    MeshLoadError,
    MeshPart,
    checker_texture,
    load_mesh,
    make_table_part,
    noise_texture,
    wood_texture,
)
from .render import (
    BACKGROUND_ID,
    TABLE_ID,
    Light,
    RenderResult,
    RenderScene,
    SceneError,
    SceneInstance,
)

__all__ = [
    "BACKGROUND_ID",
    "TABLE_ID",
    "CameraError",
    "Light",
    "MeshAsset",
    "MeshLoadError",
    "MeshPart",
    "PinholeCamera",
    "RenderResult",
    "RenderScene",
    "SceneError",
    "SceneInstance",
    "checker_texture",
    "load_mesh",
    "look_at",
    "make_table_part",
    "noise_texture",
    "wood_texture",
]

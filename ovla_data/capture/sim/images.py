"""Image-text captures from the rig: N renders per object, spread over the cameras.

Each capture puts the target (and some distractors drawn from the other meshes) on a freshly
drawn table under a drawn light, renders it from one jittered camera, and stores the exact
ground truth of the target: modal and amodal boxes, mask, visibility, intrinsics and poses.
A capture whose target is less visible than ``placement.min_visibility`` is drawn again (up to
``max_attempts``); if none is visible enough the last one is kept with a ``low_visibility``
flag, so nothing is silently dropped and every object keeps its N images.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.capture.sim.rig import Rig, RigError
from ovla_data.engines import Stage, StageResult, run_stage
from ovla_data.records import Box, CapturedImage, Image, SimTruth, make_sample_id
from ovla_data.templates import check_object_name

IMAGES_PER_TASK = 5
BACKGROUND_COLORS = ((180, 185, 190), (120, 130, 140), (210, 205, 195), (90, 95, 100))


@dataclass(frozen=True)
class CaptureTask:
    """Renders ``image_indices`` of object ``target``."""

    target: int
    image_indices: tuple[int, ...]


def target_truth(scene, camera, ids: np.ndarray, instance: int, name: str,
                 world_from_object: np.ndarray) -> SimTruth:
    """Exact ground truth of one instance in one rendered view (boxes in pixel xyxy)."""
    from ovla_data.capture.sim.scene import flat, mask_png

    modal = scene.modal_box(ids, instance)
    amodal = scene.amodal_box(camera, instance)
    mask = ids == instance
    return SimTruth(
        object=name,
        modal=Box.from_xyxy(modal) if modal is not None else None,
        amodal=Box.from_xyxy(amodal) if amodal is not None else None,
        visibility=float(scene.visibility(camera, ids, instance)),
        mask_png=mask_png(mask) if mask.any() else None,
        intrinsics=[camera.fx, camera.fy, camera.cx, camera.cy],
        world_from_camera=flat(camera.world_from_camera),
        world_from_object=flat(world_from_object),
    )


@dataclass(frozen=True)
class SimImageStage:
    """The per-task function of image captures (picklable; assets load once per process)."""

    rig: Rig
    seed: int
    size: tuple[int, int] | None = None
    backgrounds: tuple[str, ...] = ()

    def __call__(self, task: CaptureTask) -> Iterator[CapturedImage]:
        for index in task.image_indices:
            yield self.capture(task.target, index)

    def capture(self, target: int, index: int) -> CapturedImage:
        from ovla_data.capture.sim.render import RenderScene, SceneInstance
        from ovla_data.capture.sim.scene import (
            encode_jpeg,
            load_assets,
            place_objects,
            sample_camera,
            sample_light,
            sample_table,
        )

        rig = self.rig
        assets = load_assets(rig.objects)
        names = [spec.display_name for spec in rig.objects]
        cameras = rig.capture_cameras()
        camera_spec = cameras[index % len(cameras)]
        placement = rig.placement
        others = [k for k in range(len(assets)) if k != target]
        for attempt in range(placement.max_attempts):
            rng = np.random.default_rng([self.seed, 1, target, index, attempt])
            lo, hi = placement.distractors
            count = min(len(others), int(rng.integers(lo, hi + 1)))
            chosen = [target] + [others[k] for k in rng.choice(len(others), count, replace=False)]
            poses = place_objects([assets[k] for k in chosen], rng, placement.area_m,
                                  placement.lying_probability, first_at_centre=True)
            instances = [SceneInstance(assets[k], pose, slot)
                         for slot, (k, pose) in enumerate(zip(chosen, poses, strict=True))
                         if pose is not None]
            scene = RenderScene(instances, sample_table(rig.table, rng, self.backgrounds))
            camera = sample_camera(camera_spec, rng, size=self.size)
            light = sample_light(rig.lighting, rng)
            background = BACKGROUND_COLORS[int(rng.integers(len(BACKGROUND_COLORS)))]
            result = scene.render(camera, light, shadows=rig.render.shadows,
                                  supersample=rig.render.supersample, background=background)
            truth = target_truth(scene, camera, result.instance_ids, 0, names[target], poses[0])
            if truth.visibility >= placement.min_visibility and truth.modal is not None:
                break
        flags = []
        if truth.modal is None:
            flags.append("not_visible")
        elif truth.visibility < placement.min_visibility:
            flags.append("low_visibility")
        data = encode_jpeg(result.rgb, rig.render.jpeg_quality)
        return CapturedImage(
            sample_id=make_sample_id("sim", names[target], data),
            object=names[target],
            source="sim",
            camera=camera_spec.name,
            image=Image(bytes=data, path=f"{names[target]}/{camera_spec.name}-{index:04d}.jpg"),
            width=camera.width,
            height=camera.height,
            quality_flags=flags,
            truth=truth,
        )


def check_objects(rig: Rig) -> None:
    """Every object's name passes the template check, names are unique, meshes exist."""
    names = []
    for spec in rig.objects:
        check_object_name(spec.display_name)
        if not Path(spec.mesh).is_file():
            raise RigError(f"mesh file not found: {spec.mesh}")
        names.append(spec.display_name)
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise RigError(f"object names must be unique, {duplicates} appear twice: "
                       "give each mesh its own name")


def capture_sim_images(
    out: str | Path,
    rig: Rig,
    *,
    images_per_object: int = 20,
    seed: int = 0,
    size: tuple[int, int] | None = None,
    backgrounds: Sequence[str] = (),
    workers: int | None = None,
    engine: Any = None,
    overwrite: bool = False,
    resume: bool = False,
    command: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> StageResult:
    """Render ``images_per_object`` captures of each rig object into a CapturedImage shard set.

    ``size`` (width, height) overrides every camera's resolution (intrinsics scale with it).
    The same rig, meshes, seed and size give byte-identical Parquet files for any ``workers``.
    """
    if images_per_object < 1:
        raise RigError(f"images per object must be at least 1, got {images_per_object}")
    check_objects(rig)
    tasks = [
        CaptureTask(target, tuple(range(start, min(start + IMAGES_PER_TASK, images_per_object))))
        for target in range(len(rig.objects))
        for start in range(0, images_per_object, IMAGES_PER_TASK)
    ]
    stage = Stage(tasks=tasks, process=SimImageStage(rig, seed, size, tuple(backgrounds)),
                  model=CapturedImage)
    info = {
        "source": "sim",
        "rig": rig.name,
        "seed": seed,
        "images_per_object": images_per_object,
        "objects": [spec.display_name for spec in rig.objects],
        "cameras": [c.name for c in rig.capture_cameras()],
        "size": list(size) if size else None,
        "min_visibility": rig.placement.min_visibility,
        "visibility_policy": "redraw, then keep flagged low_visibility",
    }
    return run_stage(stage, out, engine=engine, workers=workers, overwrite=overwrite,
                     resume=resume, command=command, info=info, progress=progress)


def sim_image_tasks(rig: Rig, images_per_object: int) -> int:
    """How many tasks (progress steps) a capture run has."""
    per_object = -(-images_per_object // IMAGES_PER_TASK)
    return per_object * len(rig.objects)

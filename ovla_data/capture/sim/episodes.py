"""Scripted robot episodes in the rig: ``move to the {object}``, fully simulated.

A scene of 3-6 objects stands on the table; the end effector (a simple two-finger gripper,
in view of the wrist camera mounted behind it) flies from ``home`` to above the target along a
minimum-jerk path over ``steps`` steps. State is the end-effector pose ``[x, y, z, yaw,
gripper_opening]`` (metres, radians, metres) and the action is the next state's difference.
Every camera renders every step, and each step carries the target's exact ground truth in
every camera, so the robot data has boxes to annotate and to check annotation against.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.capture.sim.images import BACKGROUND_COLORS, check_objects, target_truth
from ovla_data.capture.sim.rig import Rig, RigError
from ovla_data.engines import Stage, StageResult, run_stage
from ovla_data.records import Image, RobotStep, make_sample_id
from ovla_data.templates import parse_instruction, render_instruction

GRIPPER_ID = 99
GRIPPER_OPENING_M = 0.07
FINGER_LENGTH_M = 0.105
EPISODE_AREA_SCALE = 1.4


def _box_part(centre, size, color, name: str):
    from ovla_data.capture.sim.meshes import MeshPart

    c, h = np.asarray(centre, dtype=np.float64), np.asarray(size, dtype=np.float64) / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * h + c
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    normals = (corners - c) / np.linalg.norm(corners - c, axis=1, keepdims=True)
    return MeshPart(vertices=corners, faces=faces, vertex_normals=normals,
                    base_color=color, flat=True, name=name)


def gripper_asset():
    """A palm and two fingers in the end-effector frame (z along the tool, towards the table)."""
    from ovla_data.capture.sim.meshes import MeshAsset

    grey, dark = (170, 170, 175), (60, 60, 65)
    half = GRIPPER_OPENING_M / 2
    parts = (
        _box_part((0, 0, 0.02), (0.05, 0.10, 0.04), grey, "palm"),
        _box_part((0, half, 0.04 + 0.0325), (0.018, 0.012, 0.065), dark, "finger-left"),
        _box_part((0, -half, 0.04 + 0.0325), (0.018, 0.012, 0.065), dark, "finger-right"),
    )
    return MeshAsset("gripper", parts)


def ee_pose(position, yaw: float) -> np.ndarray:
    """World-from-end-effector: the tool axis (z) points down, x forward rotated by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    forward = np.array([c, s, 0.0])
    down = np.array([0.0, 0.0, -1.0])
    pose = np.eye(4)
    pose[:3, 0] = forward
    pose[:3, 2] = down
    pose[:3, 1] = np.cross(down, forward)
    pose[:3, 3] = position
    return pose


def wrist_camera(spec, pose: np.ndarray, size):
    """The wrist camera, mounted in front of the flange looking down along the tool, with the
    fingertips at the bottom of its image (image up is the gripper's forward direction)."""
    from ovla_data.capture.sim.camera import PinholeCamera, look_at

    fx, fy, cx, cy, width, height = spec.intrinsics(*(size or (None, None)))
    eye = pose[:3, 3] + pose[:3, :3] @ np.array([0.08, 0.0, -0.02])
    target = pose[:3, 3] + pose[:3, :3] @ np.array([0.02, 0.0, 0.30])
    return PinholeCamera(fx, fy, cx, cy, width, height, look_at(eye, target, up=pose[:3, 0]))


def min_jerk(tau: np.ndarray) -> np.ndarray:
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


@dataclass(frozen=True)
class SimEpisodeStage:
    """The per-episode function of scripted episodes (picklable)."""

    rig: Rig
    seed: int
    steps: int
    size: tuple[int, int] | None = None
    backgrounds: tuple[str, ...] = ()
    wrist: str = "wrist"

    @property
    def dataset(self) -> str:
        return f"sim-{self.rig.name}-seed{self.seed}"

    def __call__(self, episode: int) -> Iterator[RobotStep]:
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
        rng = np.random.default_rng([self.seed, 2, episode])
        lo, hi = rig.episodes.objects
        count = max(1, min(len(assets), int(rng.integers(lo, hi + 1))))
        chosen = [int(k) for k in rng.choice(len(assets), count, replace=False)]
        area = tuple(v * EPISODE_AREA_SCALE for v in rig.placement.area_m)
        poses = place_objects([assets[k] for k in chosen], rng, area, 0.0)
        placed = [(k, p) for k, p in zip(chosen, poses, strict=True) if p is not None]
        slot = int(rng.integers(len(placed)))
        target_asset, target_pose = assets[placed[slot][0]], placed[slot][1]
        target_name = names[placed[slot][0]]
        instruction = render_instruction(rig.episodes.task, target_name)
        parsed = parse_instruction(instruction)
        table = sample_table(rig.table, rng, self.backgrounds)
        light = sample_light(rig.lighting, rng)
        background = BACKGROUND_COLORS[int(rng.integers(len(BACKGROUND_COLORS)))]
        fixed = {c.name: sample_camera(c, rng, size=self.size)
                 for c in rig.cameras if c.name != self.wrist}
        objects = [SceneInstance(assets[k], p, i) for i, (k, p) in enumerate(placed)]
        gripper = gripper_asset()

        vertices = np.concatenate([part.vertices for part in target_asset.parts])
        top = float((vertices @ target_pose[:3, :3].T + target_pose[:3, 3])[:, 2].max())
        start = np.asarray(rig.episodes.home, dtype=np.float64)
        end = np.array([target_pose[0, 3], target_pose[1, 3],
                        top + rig.episodes.hover_m + FINGER_LENGTH_M])
        tau = min_jerk(np.linspace(0.0, 1.0, self.steps))
        path = start + (end - start) * tau[:, None]
        path[:, 2] += 0.04 * np.sin(np.pi * tau)
        yaw = float(rng.uniform(-0.3, 0.3)) * tau
        states = np.column_stack([path, yaw, np.full(self.steps, GRIPPER_OPENING_M)])
        actions = np.vstack([np.diff(states, axis=0), np.zeros((1, states.shape[1]))])
        camera_names = [c.name for c in rig.cameras]
        episode_id = f"episode_{episode:06d}"

        for t in range(self.steps):
            pose = ee_pose(path[t], float(yaw[t]))
            scene = RenderScene(objects + [SceneInstance(gripper, pose, GRIPPER_ID)], table)
            images, widths, heights, truths = [], [], [], []
            for spec in rig.cameras:
                if spec.name == self.wrist:
                    camera = wrist_camera(spec, pose, self.size)
                else:
                    camera = fixed[spec.name]
                result = scene.render(camera, light, shadows=rig.render.shadows,
                                      supersample=rig.render.supersample, background=background)
                truths.append(target_truth(scene, camera, result.instance_ids, slot,
                                           target_name, target_pose))
                data = encode_jpeg(result.rgb, rig.render.jpeg_quality)
                images.append(Image(bytes=data, path=f"{episode_id}/{spec.name}/{t:06d}.jpg"))
                widths.append(camera.width)
                heights.append(camera.height)
            yield RobotStep(
                sample_id=make_sample_id("robot", self.dataset, episode_id, str(t)),
                dataset=self.dataset,
                episode_id=episode_id,
                frame_index=t,
                timestamp=t / rig.episodes.fps,
                instruction=instruction,
                object=parsed.object if parsed is not None else target_name,
                object_from="instruction" if parsed is not None else "sim",
                state=[float(v) for v in states[t]],
                action=[float(v) for v in actions[t]],
                cameras=camera_names,
                images=images,
                widths=widths,
                heights=heights,
                annotated_camera=rig.episodes.annotated_camera,
                truth=truths,
            )


def capture_sim_episodes(
    out: str | Path,
    rig: Rig,
    *,
    episodes: int,
    steps: int | None = None,
    seed: int = 0,
    size: tuple[int, int] | None = None,
    backgrounds: tuple[str, ...] = (),
    workers: int | None = None,
    engine: Any = None,
    overwrite: bool = False,
    resume: bool = False,
    command: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> StageResult:
    """Render ``episodes`` scripted episodes into a RobotStep shard set (one task each)."""
    if episodes < 1:
        raise RigError(f"episodes must be at least 1, got {episodes}")
    check_objects(rig)
    names = [c.name for c in rig.cameras]
    wrist = "wrist" if "wrist" in names else None
    if wrist is None:
        raise RigError(f"scripted episodes need a camera named 'wrist' in the rig, got {names}")
    steps = steps or rig.episodes.steps
    if steps < 2:
        raise RigError(f"an episode needs at least 2 steps, got {steps}")
    stage_fn = SimEpisodeStage(rig, seed, steps, size, tuple(backgrounds), wrist)
    stage = Stage(tasks=list(range(episodes)), process=stage_fn, model=RobotStep)
    info = {
        "source": "sim",
        "source_format": "sim",
        "rig": rig.name,
        "seed": seed,
        "task": rig.episodes.task,
        "episodes": episodes,
        "steps": steps,
        "fps": rig.episodes.fps,
        "cameras": names,
        "annotated_camera": rig.episodes.annotated_camera,
        "objects": [spec.display_name for spec in rig.objects],
        "state": ["x", "y", "z", "yaw", "gripper_opening"],
        "action": "next state minus state",
    }
    return run_stage(stage, out, engine=engine, workers=workers, overwrite=overwrite,
                     resume=resume, command=command, info=info, progress=progress)

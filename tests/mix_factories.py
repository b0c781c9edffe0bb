"""Builders of reviewed image-text sets and annotated robot sets for the mix and export tests."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ovla_data.records import (
    AnnotatedImage,
    AnnotatedRobotStep,
    Box,
    Candidate,
    Image,
    Provenance,
    make_sample_id,
)
from ovla_data.shards import ShardWriter

from factories import encode_jpeg, make_captured

MODEL = Provenance(source="model", detector="fixed", score=0.9)


def reviewed_image(i: int, status: str = "accepted", obj: str = "apple", width: int = 64,
                   height: int = 48, box: Box | None = None) -> AnnotatedImage:
    """An image-text row with a box (None for ``not_visible`` and ``rejected`` unless given)."""
    base = make_captured(i, width, height, obj=obj)
    if box is None and status not in ("not_visible",):
        box = Box(x1=width / 4 + i % 5, y1=height / 4, x2=3 * width / 4, y2=3 * height / 4)
    return AnnotatedImage(
        **{**base.model_dump(), "sample_id": make_sample_id("vl", obj, str(i))},
        candidates=[Candidate(box=box, score=0.9, query=obj)] if box else [],
        box=box, provenance=MODEL if box else None, status=status,
    )


def robot_step(episode: int, frame: int, *, obj: str = "apple", status: str = "auto",
               origin: str | None = "detected", width: int = 32, height: int = 24,
               cameras: Sequence[str] = ("left", "right"), action_dim: int = 7,
               state_dim: int = 7, fps: float = 10.0) -> AnnotatedRobotStep:
    """One annotated robot step; the box moves with the frame; ``origin="none"`` hides it."""
    images = [Image(bytes=encode_jpeg(width, height, seed=episode * 1000 + frame * 7 + k))
              for k in range(len(cameras))]
    visible = origin != "none" and status != "not_visible"
    x = 2.0 + frame % 10
    box = Box(x1=x, y1=3.0, x2=x + 12.0, y2=15.0) if visible else None
    return AnnotatedRobotStep(
        sample_id=make_sample_id("robot", str(episode), str(frame)),
        dataset="test", episode_id=f"episode_{episode:06d}", frame_index=frame,
        timestamp=frame / fps, instruction=f"move to the {obj}", object=obj,
        state=[float(frame + d) for d in range(state_dim)],
        action=[float(frame + 0.5 + d) for d in range(action_dim)],
        cameras=list(cameras), images=images, widths=[width] * len(cameras),
        heights=[height] * len(cameras), annotated_camera=cameras[-1],
        candidates=[Candidate(box=box, score=0.8, query=obj)] if box else [],
        box=box, provenance=MODEL if box else None, status=status,
        box_origin=origin, keyframe=frame % 5 == 0,
    )


def write_images(path: Path, n: int, *, statuses: Sequence[str] = ("accepted",),
                 objects: Sequence[str] = ("apple",), row_group_rows: int = 8,
                 **kwargs) -> Path:
    """An image-text set of ``n`` rows cycling through ``statuses`` and ``objects``."""
    with ShardWriter(path, AnnotatedImage, command="test", row_group_rows=row_group_rows,
                     **kwargs) as writer:
        for i in range(n):
            writer.write(reviewed_image(i, status=statuses[i % len(statuses)],
                                        obj=objects[i % len(objects)]))
    return path


def write_robot(path: Path, lengths: Sequence[int], *, hidden: Sequence[int] = (),
                obj: str = "apple", row_group_rows: int = 8, **kwargs) -> Path:
    """A robot set with one episode per entry of ``lengths``; frames in ``hidden`` get no box."""
    with ShardWriter(path, AnnotatedRobotStep, command="test",
                     row_group_rows=row_group_rows) as writer:
        for episode, length in enumerate(lengths):
            for frame in range(length):
                origin = "none" if frame in hidden else "detected"
                writer.write(robot_step(episode, frame, obj=obj, origin=origin, **kwargs))
    return path


def spec_dict(robot: Path | None, vl: Path | None, *, ratio: tuple[float, float] = (10, 1),
              seed: int = 0, length: str | int = "anchor-epoch",
              robot_options: dict | None = None, vl_options: dict | None = None) -> dict:
    """A spec as TOML would give it: robot (the anchor) and image-text sources."""
    sources = []
    if robot is not None:
        sources.append({"name": "robot", "path": str(robot), "weight": ratio[0],
                        "anchor": True, **(robot_options or {})})
    if vl is not None:
        sources.append({"name": "vl", "path": str(vl), "weight": ratio[1],
                        "anchor": robot is None, **(vl_options or {})})
    return {"seed": seed, "length": length, "source": sources}


def make_mixed(root: Path, *, lengths: Sequence[int] = (12, 9, 7), hidden: Sequence[int] = (2,),
               vl_rows: int = 6, length: str | int = "anchor-epoch", seed: int = 0) -> Path:
    """A mixed set: robot episodes (the anchor, frames in ``hidden`` not visible) and
    image-text pairs at 10 : 1 (the image-text source repeats when ``length`` is long)."""
    from ovla_data.mix import mix

    robot = write_robot(root / "robot", lengths, hidden=hidden)
    vl = write_images(root / "vl", vl_rows, objects=("apple", "brown toy cat"))
    out = root / "mixed"
    mix(spec_dict(robot, vl, length=length, seed=seed), out, workers=1)
    return out

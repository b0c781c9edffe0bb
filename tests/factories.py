"""Builders of tiny real rows and images for tests (in the spirit of lerobot's factories)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ovla_data.records import (
    AnnotatedImage,
    Box,
    Candidate,
    CapturedImage,
    Image,
    Provenance,
    RobotStep,
    SimTruth,
    make_sample_id,
)

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes"
"""The project's real test meshes (``../shared/data/meshes`` beside the checkout)."""


def encode_jpeg(width: int, height: int, seed: int = 0) -> bytes:
    """A real JPEG of a coloured rectangle on noise."""
    import cv2

    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    cv2.rectangle(pixels, (width // 4, height // 4), (3 * width // 4, 3 * height // 4),
                  (30, 200, 30), -1)
    ok, buf = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def make_captured(i: int, width: int = 64, height: int = 48, obj: str = "apple") -> CapturedImage:
    data = encode_jpeg(width, height, seed=i)
    return CapturedImage(
        sample_id=make_sample_id("test", obj, data),
        object=obj,
        source="phone",
        image=Image(bytes=data, path=f"{obj}/{i:04d}.jpg"),
        width=width,
        height=height,
    )


def make_annotated(i: int, width: int = 64, height: int = 48) -> AnnotatedImage:
    base = make_captured(i, width, height)
    box = Box(x1=width / 4, y1=height / 4, x2=3 * width / 4, y2=3 * height / 4)
    return AnnotatedImage(
        **base.model_dump(),
        candidates=[Candidate(box=box, score=0.9, query=base.object)],
        box=box,
        provenance=Provenance(source="model", detector="fixed", score=0.9),
        status="auto",
    )


def make_robot_step(episode: int, frame: int) -> RobotStep:
    cams = ["left", "right"]
    images = [Image(bytes=encode_jpeg(32, 24, seed=episode * 1000 + frame * 2 + k))
              for k in range(2)]
    return RobotStep(
        sample_id=make_sample_id("test-robot", str(episode), str(frame)),
        dataset="test",
        episode_id=f"episode_{episode:06d}",
        frame_index=frame,
        timestamp=frame / 10,
        instruction="move to the apple",
        object="apple",
        state=[0.0] * 7,
        action=[0.1] * 7,
        cameras=cams,
        images=images,
        widths=[32, 32],
        heights=[24, 24],
        annotated_camera="right",
    )




def sim_truth(obj: str, modal: Box | None) -> SimTruth:
    """Sim ground truth of ``obj`` with the visible box ``modal`` (None: not visible)."""
    return SimTruth(object=obj, modal=modal, visibility=1.0 if modal else 0.0,
                    intrinsics=[50.0, 50.0, 32.0, 24.0], world_from_camera=[0.0] * 16,
                    world_from_object=[0.0] * 16)

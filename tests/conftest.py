"""Fixtures that build tiny real shard sets on disk (in the spirit of lerobot's factories)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import settings

from ovla_data.records import AnnotatedImage, CapturedImage, RobotStep
from ovla_data.shards import ShardWriter

from factories import make_annotated, make_captured, make_robot_step

settings.register_profile("ci", derandomize=True, deadline=None)
settings.register_profile("dev", deadline=None)
settings.register_profile("stress", max_examples=2000, deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


@pytest.fixture
def shard_set_factory(tmp_path: Path) -> Callable[..., Path]:
    """Write ``rows`` rows of a row kind into a new shard set under tmp_path; return its path."""
    counter = iter(range(10_000))

    def factory(rows: int = 10, kind: str = "annotated", **writer_args) -> Path:
        out = tmp_path / f"set-{next(counter)}"
        make = {"captured": make_captured, "annotated": make_annotated}.get(kind)
        if kind == "robot":
            model, items = RobotStep, [make_robot_step(i // 5, i % 5) for i in range(rows)]
        else:
            model = CapturedImage if kind == "captured" else AnnotatedImage
            items = [make(i) for i in range(rows)]
        with ShardWriter(out, model, command="test", **writer_args) as writer:
            writer.write_many(items)
        return out

    return factory


@pytest.fixture(scope="session")
def sim_episodes(tmp_path_factory) -> Path:
    """Two scripted sim episodes of 8 steps at 96x72 (left, right, wrist cameras)."""
    from ovla_data.capture.sim.episodes import capture_sim_episodes
    from ovla_data.capture.sim.rig import load_rig

    out = tmp_path_factory.mktemp("sim-episodes") / "episodes"
    capture_sim_episodes(out, load_rig(), episodes=2, steps=8, seed=1, size=(96, 72), workers=1)
    return out

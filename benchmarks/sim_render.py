"""Benchmark the sim renderer: frames per second per core at 640x480.

The scene is the 10k-face textured ``capsule.obj`` (0.15 m tall) on a 1.2 x 0.8 m wood table,
seen from 0.33 m. The reference is the bare Embree cast of all the frame's rays, the floor of
any renderer that sends every ray through embreex's single-ray loop; ours sends only the rays
inside the object's projected bounds and meets the table in closed form, so the ratio
render / cast can approach 1. Everything runs on one core (embreex casts one ray at a time;
numpy's elementwise work is single-threaded). Run:

    python benchmarks/sim_render.py [--meshes DIR] [--frames 30]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from ovla_data.capture.sim import (  # noqa: E402
    Light,
    PinholeCamera,
    RenderScene,
    SceneInstance,
    load_mesh,
    look_at,
    make_table_part,
)

DEFAULT_MESHES = Path("/work/shared/data/meshes")
STAGES = ("rays", "cast", "shading", "texture", "shadows", "resolve")


def _median_ms(fn, frames: int) -> float:
    times = []
    for _ in range(frames):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=Path, default=DEFAULT_MESHES)
    parser.add_argument("--frames", type=int, default=30)
    args = parser.parse_args()

    start = time.perf_counter()
    asset = load_mesh(args.meshes / "capsule.obj", target_size_m=0.15)
    load_s = time.perf_counter() - start
    start = time.perf_counter()
    scene = RenderScene(
        [SceneInstance(asset, np.eye(4), 0)],
        make_table_part((1.2, 0.8), rng=np.random.default_rng(0)),
    )
    build_s = time.perf_counter() - start
    camera = PinholeCamera.from_fov(640, 480, 60.0, look_at((0.2, -0.2, 0.2), (0, 0, 0.07)))
    light = Light.from_angles(200.0, 45.0)

    start = time.perf_counter()
    origins, directions = camera.ray_directions(1)
    rays_ms = (time.perf_counter() - start) * 1e3
    first = scene.render(camera, light)
    coverage = float(np.mean(first.instance_ids == 0))

    cast_ms = _median_ms(lambda: scene._scene.run(origins, directions, output=1), args.frames)
    print(f"capsule.obj: {asset.n_faces} faces, load {load_s:.2f} s, scene build {build_s:.3f} s")
    print(f"640x480, object covers {coverage:.1%} of the image, table the rest; one core")
    print(f"ray generation (first use, then cached): {rays_ms:.1f} ms")
    print(f"bare Embree cast of all {len(directions)} rays (full-Embree floor): {cast_ms:.1f} ms")
    print()
    print(f"{'setting':<27}{'ms/frame':>9}{'frames/s':>10}{'x cast':>8}   mean breakdown (ms)")
    settings = (
        ("shading", {}),
        ("shading + shadows", {"shadows": True}),
        ("shading, supersample 3", {"supersample": 3}),
    )
    for label, kwargs in settings:
        scene.render(camera, light, **kwargs)
        timings: dict[str, float] = {}

        def frame(kwargs=kwargs, timings=timings):
            scene.render(camera, light, timings=timings, **kwargs)

        ms = _median_ms(frame, args.frames)
        parts = "  ".join(
            f"{stage} {timings[stage] / args.frames * 1e3:.1f}"
            for stage in STAGES
            if stage in timings
        )
        print(f"{label:<27}{ms:>9.1f}{1e3 / ms:>10.1f}{ms / cast_ms:>8.2f}   {parts}")
    for label, fn in (
        ("render_ids()", lambda: scene.render_ids(camera)),
        ("render_ids(only_instance)", lambda: scene.render_ids(camera, only_instance=0)),
    ):
        ms = _median_ms(fn, args.frames)
        print(f"{label:<27}{ms:>9.1f}{1e3 / ms:>10.1f}{ms / cast_ms:>8.2f}")


if __name__ == "__main__":
    main()

"""Engine scaling: rows per second with 1 and 2 local workers and with Ray on 2 CPUs.

Run: python benchmarks/engines.py [--images 48] [--size 320x240]

The same work on each engine: ``capture sim`` rendering ``--images`` captures, then ``annotate
--detector border`` over them. Prints rows/s, the ratio to one local worker, and the scaling
efficiency (speed-up / workers). Ray's time includes starting its local instance once per run.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=48)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--no-ray", action="store_true")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))

    from ovla_data.annotate import annotate
    from ovla_data.capture.sim.images import capture_sim_images
    from ovla_data.capture.sim.rig import load_rig
    from ovla_data.engines import make_engine

    rig = load_rig()
    per_object = max(1, args.images // len(rig.objects))
    work = Path(tempfile.mkdtemp(prefix="ovla-bench-engines-"))
    engines = [("local, 1 worker", make_engine("local", workers=1), 1),
               ("local, 2 workers", make_engine("local", workers=2), 2)]
    if not args.no_ray:
        engines.append(("ray, 2 CPUs", make_engine("ray", workers=2, concurrency=2), 2))
    print(f"{per_object * len(rig.objects)} captures at {size[0]}x{size[1]} on "
          f"{os.cpu_count()} cores")
    print(f"{'stage':<12}{'engine':<18}{'rows/s':>9}{'x 1 worker':>12}{'efficiency':>12}")
    baseline: dict[str, float] = {}
    for k, (label, engine, workers) in enumerate(engines):
        captures = work / f"captures-{k}"
        start = time.perf_counter()
        result = capture_sim_images(captures, rig, images_per_object=per_object, size=size,
                                    engine=engine)
        render = result.rows / (time.perf_counter() - start)
        start = time.perf_counter()
        summary = annotate(captures, work / f"annotated-{k}", detector="border",
                           use_cache=False, rows_per_task=8, engine=engine)
        border = summary.rows / (time.perf_counter() - start)
        for stage, rate in (("sim render", render), ("border", border)):
            base = baseline.setdefault(stage, rate)
            print(f"{stage:<12}{label:<18}{rate:>9.1f}{rate / base:>12.2f}"
                  f"{rate / base / workers:>12.0%}")
    first = sorted((work / "captures-0").glob("*.parquet"))
    for k in range(1, len(engines)):
        same = all(p.read_bytes() == (work / f"captures-{k}" / p.name).read_bytes()
                   for p in first)
        print(f"{engines[k][0]}: output identical to one local worker: {same}")


if __name__ == "__main__":
    main()

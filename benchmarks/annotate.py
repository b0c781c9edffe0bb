"""Annotate throughput, and the share of wall time spent outside the detector.

Run: python benchmarks/annotate.py [--images 40] [--size 640x480]

Renders sim captures once, then for the border backend and a tiny randomly initialised OWLv2
(the real transformers loading, batching and post-processing code; random weights cost the
same as trained ones) at batch sizes 1, 4 and 16, it times a full ``annotate`` run on one
worker (decode, detect, decide, write) and, inside it, the detector's ``detect`` calls and,
for transformers, the model's forward alone. The goal is at most 5% of the wall time outside
the detector: ``detect`` is the pipeline's share; ``forward`` adds the Hugging Face image
processor (on CPU without torchvision, OWLv2's anti-aliased scipy resize), which a tiny random
model makes look large next to its almost free forward.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed_annotate(captures: Path, out: Path, detector: str, options: dict, batch: int):
    """(rows, wall s, s inside the per-row-group tasks, s inside ``detect``, s inside the
    model's forward or None) of one run."""
    from ovla_data import annotate as annotate_module
    from ovla_data.annotate import annotate

    spent = {"detect": 0.0, "forward": 0.0}
    original_build = annotate_module.DetectorSpec.build

    def build(spec):
        built = original_build(spec)
        inner = built.detect

        def timed(requests):
            start = time.perf_counter()
            try:
                return inner(requests)
            finally:
                spent["detect"] += time.perf_counter() - start

        built.detect = timed
        model = getattr(built, "_model", None)
        if model is not None:
            forward = model.forward

            def timed_forward(*args, **kwargs):
                start = time.perf_counter()
                try:
                    return forward(*args, **kwargs)
                finally:
                    spent["forward"] += time.perf_counter() - start

            model.forward = timed_forward
            spent["has_forward"] = True
        return built

    from ovla_data.engines import local

    original_task = local.run_task

    def run_task(*args, **kwargs):
        start = time.perf_counter()
        try:
            return original_task(*args, **kwargs)
        finally:
            spent["tasks"] += time.perf_counter() - start

    spent["tasks"] = 0.0
    annotate_module.DetectorSpec.build = build
    local.run_task = run_task
    annotate_module._WORKER.clear()
    try:
        start = time.perf_counter()
        summary = annotate(captures, out, detector=detector, options=options, batch_size=batch,
                           use_cache=False, workers=1)
        wall = time.perf_counter() - start
    finally:
        annotate_module.DetectorSpec.build = original_build
        local.run_task = original_task
    forward = spent["forward"] if spent.get("has_forward") else None
    return summary.rows, wall, spent["tasks"], spent["detect"], forward


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=40)
    parser.add_argument("--size", default="640x480")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))

    from ovla_data.capture.sim.images import capture_sim_images
    from ovla_data.capture.sim.rig import load_rig

    work = Path(tempfile.mkdtemp(prefix="ovla-bench-annotate-"))
    captures = work / "captures"
    rig = load_rig()
    per_object = max(1, args.images // len(rig.objects))
    capture_sim_images(captures, rig, images_per_object=per_object, size=(width, height),
                       workers=1)
    print(f"{per_object * len(rig.objects)} sim captures at {width}x{height}, one worker")
    print(f"{'backend':<22}{'batch':>6}{'images/s':>10}{'wall s':>8}{'setup s':>9}"
          f"{'tasks s':>9}{'detect s':>10}{'outside detect':>16}{'forward s':>11}"
          f"{'outside forward':>17}")
    runs = [("border", {}, 8)]
    try:
        sys.path.insert(0, str(ROOT / "tests"))
        from tiny_models import build_tiny_owlv2

        model = build_tiny_owlv2(work / "tiny-owlv2")
        runs += [("transformers", {"model": str(model), "device": "cpu"}, b) for b in (1, 4, 16)]
    except ImportError as err:
        print(f"(transformers runs skipped: {err}; install the hf extra)")
    for k, (name, options, batch) in enumerate(runs):
        rows, wall, tasks, inside, forward = timed_annotate(captures, work / f"out-{k}", name,
                                                            options, batch)
        label = "tiny OWLv2 (random)" if name == "transformers" else name
        model = (f"{forward:>11.2f}{(tasks - forward) / tasks:>17.1%}" if forward is not None
                 else f"{'-':>11}{'-':>17}")
        print(f"{label:<22}{batch:>6}{rows / wall:>10.1f}{wall:>8.2f}{wall - tasks:>9.2f}"
              f"{tasks:>9.2f}{inside:>10.2f}{(tasks - inside) / tasks:>16.1%}{model}")
    print("setup: reading the input manifest, building the detector (loading weights), "
          "writing the manifest and the summary; it does not grow with the rows.")
    preprocessing(width, height)


def preprocessing(width: int, height: int, repeats: int = 5) -> None:
    """OWLv2-B/16's preprocessing to 960x960: the Hugging Face processor (scipy, no
    torchvision) against ``owlv2_pixel_values`` (OpenCV), same process, best of ``repeats``."""
    import numpy as np

    try:
        from PIL import Image
        from transformers import Owlv2ImageProcessor
    except ImportError:
        return
    from ovla_data.detect.hf import owlv2_pixel_values

    processor = Owlv2ImageProcessor()
    image = (np.random.default_rng(0).random((height, width, 3)) * 255).astype(np.uint8)

    def best(fn) -> float:
        fn()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    reference = best(lambda: processor([Image.fromarray(image)], return_tensors="np"))
    ours = owlv2_pixel_values([image], processor)
    if ours is None:
        print("(OWLv2 preprocessing: this processor is not the scipy one; nothing to compare)")
        return
    fast = best(lambda: owlv2_pixel_values([image], processor))
    same = np.abs(ours - processor([Image.fromarray(image)],
                                   return_tensors="np")["pixel_values"]).max()
    print(f"OWLv2 preprocessing {width}x{height} -> 960x960: processor {reference * 1000:.0f} ms,"
          f" OpenCV {fast * 1000:.0f} ms ({reference / fast:.1f}x), max difference {same:.1e}")


if __name__ == "__main__":
    main()

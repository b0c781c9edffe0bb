"""Annotate throughput, and the share of wall time spent outside the detector.

Run: python benchmarks/annotate.py [--images 40] [--size 640x480]

Renders sim captures once, then for the border backend and a tiny randomly initialised OWLv2
(the real transformers loading, batching and post-processing code; random weights cost the
same as trained ones) at batch sizes 1, 4 and 16, it times a full ``annotate`` run on one
worker (decode, detect, decide, write) and, inside it, the detector's ``detect`` calls. The
goal is at most 5% of the wall time outside ``detect``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed_annotate(captures: Path, out: Path, detector: str, options: dict, batch: int):
    from ovla_data import annotate as annotate_module
    from ovla_data.annotate import annotate

    spent = {"detect": 0.0}
    original = annotate_module.AnnotateStage.detect

    def detect(self, det, cache, rows):
        inner = det.detect

        def timed(requests):
            start = time.perf_counter()
            try:
                return inner(requests)
            finally:
                spent["detect"] += time.perf_counter() - start

        det.detect = timed
        try:
            return original(self, det, cache, rows)
        finally:
            det.detect = inner

    annotate_module.AnnotateStage.detect = detect
    try:
        start = time.perf_counter()
        summary = annotate(captures, out, detector=detector, options=options, batch_size=batch,
                           use_cache=False, workers=1)
        wall = time.perf_counter() - start
    finally:
        annotate_module.AnnotateStage.detect = original
    return summary.rows, wall, spent["detect"]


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
    print(f"{'backend':<26}{'batch':>6}{'images/s':>10}{'detect s':>10}{'wall s':>8}"
          f"{'outside':>9}")
    runs = [("border", {}, 8)]
    try:
        sys.path.insert(0, str(ROOT / "tests"))
        from tiny_models import build_tiny_owlv2

        model = build_tiny_owlv2(work / "tiny-owlv2")
        runs += [("transformers", {"model": str(model), "device": "cpu"}, b) for b in (1, 4, 16)]
    except ImportError as err:
        print(f"(transformers runs skipped: {err}; install the hf extra)")
    for k, (name, options, batch) in enumerate(runs):
        rows, wall, inside = timed_annotate(captures, work / f"out-{k}", name, options, batch)
        label = "tiny OWLv2 (random)" if name == "transformers" else name
        print(f"{label:<26}{batch:>6}{rows / wall:>10.1f}{inside:>10.2f}{wall:>8.2f}"
              f"{(wall - inside) / wall:>9.1%}")


if __name__ == "__main__":
    main()

"""Run: python examples/demo_steps.py --out demo-steps

``ovla-data demo`` (``ovla_data.recipes.demo.run_demo``) taken apart: the same library calls,
one function per stage, so each can be read, changed or rerun on its own. It renders image-text
captures of the shipped meshes and scripted ``move to the {object}`` episodes with the simulated
rig, boxes both with the offline ``border`` detector (robot steps on the right external camera),
scores the detector against the sim's ground truth, reviews the boxes with decisions answered
from that truth (saved as ``.rrd`` files for ``rerun``), mixes robot steps and image-text pairs
at 10 : 1 and exports the mixture for LLaMA-Factory. Every stage writes its own shard set under
``--out``; the defaults are small so it finishes in well under a minute.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

from ovla_data.annotate import annotate
from ovla_data.capture.sim.episodes import capture_sim_episodes
from ovla_data.capture.sim.images import capture_sim_images
from ovla_data.capture.sim.rig import Rig, load_rig
from ovla_data.eval import evaluate, write_report
from ovla_data.export import export
from ovla_data.mix import mix, spec_from_flags
from ovla_data.review import QueueSpec, review

SEED = 0


def capture(out: Path, rig: Rig, images_per_object: int, episodes: int,
            size: tuple[int, int], workers: int | None) -> tuple[Path, Path]:
    """Step 1: render image captures (CapturedImage rows) and episodes (RobotStep rows)."""
    images, robot = out / "images", out / "episodes"
    result = capture_sim_images(images, rig, images_per_object=images_per_object, seed=SEED,
                                size=size, workers=workers)
    print(f"capture images: {result.rows} rows -> {images}")
    result = capture_sim_episodes(robot, rig, episodes=episodes, seed=SEED, size=size,
                                  workers=workers)
    print(f"capture episodes: {result.rows} robot steps -> {robot}")
    return images, robot


def annotate_all(out: Path, captures: dict[str, Path], rig: Rig,
                 workers: int | None) -> dict[str, Path]:
    """Step 2: box every capture with the offline border detector. Robot steps are boxed on
    the rig's annotated camera ("right") and propagated between keyframes."""
    annotated = {}
    for key, source in captures.items():
        annotated[key] = out / f"annotated-{key}"
        extra = {"camera": rig.episodes.annotated_camera} if key == "episodes" else {}
        summary = annotate(source, annotated[key], detector="border", cache_dir=out / ".cache",
                           workers=workers, **extra)
        print(f"annotate {key}: {summary.rows} rows, {summary.auto} auto-accepted, "
              f"{summary.needs_review} need review")
    return annotated


def score(out: Path, annotated: dict[str, Path]) -> None:
    """Step 3: recall@0.5 of the detector against the sim's truth; eval.json + eval.png."""
    for key, path in annotated.items():
        report = evaluate(path)
        json_path, _ = write_report(report, out / "eval" / key)
        print(f"eval {key}: recall@0.5 {report.recall_50:.3f} -> {json_path}")


def review_all(out: Path, annotated: dict[str, Path]) -> dict[str, Path]:
    """Step 4: review the needs_review rows plus a 10 % spot check of auto-accepted ones,
    decisions scripted from the ground truth, no viewer window, the session saved as .rrd."""
    reviewed = {}
    for key, path in annotated.items():
        reviewed[key] = out / f"reviewed-{key}"
        run = review(path, reviewed[key], scripted="truth", viewer="none",
                     save=out / f"review-{key}.rrd",
                     queue_spec=QueueSpec(sample_accepted=0.1, seed=SEED),
                     reviewer="demo_steps (sim ground truth)",
                     stdout=io.StringIO(), stdin=io.StringIO())
        rows = run.applied.rows_out if run.applied else 0
        print(f"review {key}: {run.session.decided} decided, {rows} rows -> {reviewed[key]}")
    return reviewed


def mix_and_export(out: Path, reviewed: dict[str, Path], workers: int | None) -> Path:
    """Step 5: one epoch of robot steps : image-text pairs = 10 : 1 (the robot set is the
    anchor), then the LLaMA-Factory export (``dexvla-hdf5`` and others work the same way)."""
    spec = spec_from_flags(robot=reviewed["episodes"], vl=reviewed["images"], ratio="10:1",
                           seed=SEED, template="qwen2-vl")
    mixed = out / "mixed"
    result = mix(spec, mixed, workers=workers)
    print(f"mix: {result.rows} rows {result.counts} -> {mixed}")
    target = out / "exports" / "llamafactory"
    exported = export(mixed, "llamafactory", target)
    print(f"export llamafactory: {exported.samples} samples, {exported.images} images "
          f"-> {target}")
    return target


def parse_size(text: str) -> tuple[int, int]:
    width, _, height = text.lower().partition("x")
    try:
        return int(width), int(height)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo-steps"),
                        help="folder for every output (must not hold an earlier run)")
    parser.add_argument("--images-per-object", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--size", type=parse_size, default=(160, 120),
                        help="every camera's WIDTHxHEIGHT in pixels")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes per stage (default one per core; 1 runs in-process)")
    args = parser.parse_args()

    out = args.out.resolve()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        parser.error(f"{out} is not an empty folder: choose a new one or delete it first")
    out.mkdir(parents=True, exist_ok=True)
    rig = load_rig()  # the objectvla preset with the shipped meshes
    images, robot = capture(out, rig, args.images_per_object, args.episodes, args.size,
                            args.workers)
    annotated = annotate_all(out, {"images": images, "episodes": robot}, rig, args.workers)
    score(out, annotated)
    reviewed = review_all(out, annotated)
    mix_and_export(out, reviewed, args.workers)
    print(f"train on it: python examples/train_loop.py --robot {reviewed['episodes']} "
          f"--vl {reviewed['images']} --steps 5")


if __name__ == "__main__":  # the local engine starts worker processes
    main()

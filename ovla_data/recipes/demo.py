"""The whole ObjectVLA data recipe on the embedded default, unattended, in one call.

``run_demo`` renders image-text captures of the shipped meshes and scripted ``move to the
{object}`` episodes with the simulated rig, boxes both with the offline ``border`` detector (robot
steps on the right external camera, as in the paper), reviews them with decisions answered from
the sim's ground truth (the ``needs_review`` rows plus a spot check of auto-accepted ones; the
review is saved as an ``.rrd``), scores the detector against the truth, mixes robot steps and
image-text pairs at 10 : 1, and exports the mixture for LLaMA-Factory and DexVLA. Every stage
writes its own shard set atomically under ``out``; ``demo.json``, written last, lists them.
"""

from __future__ import annotations

import io
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ovla_data.recipes.outputs import (
    ProgressFactory,
    RecipeError,
    StageReport,
    finish_recipe_dir,
    no_progress,
    start_recipe_dir,
)

MARKER = "demo.json"
ENTRIES = {"images", "episodes", "annotated-images", "annotated-episodes", "eval",
           "reviewed-images", "reviewed-episodes", "reviewed-images.corrections.jsonl",
           "reviewed-episodes.corrections.jsonl", "review-images.rrd", "review-episodes.rrd",
           "preview-images.png", "preview-episodes.png", "mixed", "exports"}
"""Everything the demo writes in its folder (``overwrite`` deletes nothing else)."""


@dataclass(frozen=True)
class DemoConfig:
    """The demo's sizes. ``size`` (width, height in pixels) overrides every camera's; None keeps
    the rig's 640x480. ``steps`` None keeps the rig's steps per episode."""

    images_per_object: int = 20
    episodes: int = 16
    steps: int | None = None
    size: tuple[int, int] | None = None
    seed: int = 0
    spot_check: float = 0.1
    ratio: str = "10:1"
    template: str = "qwen2-vl"
    workers: int | None = None

    def __post_init__(self) -> None:
        if self.images_per_object < 1 or self.episodes < 1:
            raise RecipeError("the demo needs at least 1 image per object and 1 episode")
        if not 0.0 <= self.spot_check <= 1.0:
            raise RecipeError(f"--spot-check must be a share in [0, 1], got {self.spot_check}")
        from ovla_data.mix.spec import parse_ratio
        from ovla_data.templates import get_template

        weights = parse_ratio(self.ratio)
        if not all(math.isfinite(w) and w > 0 for w in weights):
            raise RecipeError(f"--ratio needs two positive weights such as 10:1, got "
                              f"{self.ratio!r}")
        get_template(self.template)
        if self.size is not None and min(self.size) < 16:
            raise RecipeError(f"--size must be at least 16x16 pixels, got {self.size}")


@dataclass
class DemoReport:
    """What the demo did; ``recall`` is recall@0.5 of the detector per set (images, robot)."""

    out: str
    config: dict[str, Any]
    stages: list[StageReport] = field(default_factory=list)
    recall: dict[str, float] = field(default_factory=dict)
    pair: dict[str, str] = field(default_factory=dict)
    step: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0


def _rendered_examples(mixed: Path, reviewed_images: Path, template: str
                       ) -> tuple[dict[str, str], dict[str, str]]:
    """The first image-text pair and the first robot step with a visible target, as text.

    A small mixture can hold no image-text pair at 10 : 1; the pair is then rendered from the
    first reviewed image, as mix would render it."""
    from ovla_data.shards import ShardReader
    from ovla_data.templates import render_grounding, render_question

    pair: dict[str, str] = {}
    step: dict[str, str] = {}
    columns = ["kind", "prompt", "answer", "reasoning", "object", "episode_id", "frame_index"]
    for row in ShardReader(mixed).iter_rows(columns=columns):
        if row["kind"] == "image" and not pair:
            pair = {"question": row["prompt"], "answer": row["answer"]}
        elif row["kind"] == "robot_step" and not step and row["reasoning"]:
            step = {"instruction": row["prompt"], "reasoning": row["reasoning"],
                    "episode": f"{row['episode_id']} frame {row['frame_index']}"}
        if pair and step:
            break
    if not pair:
        for row in ShardReader(reviewed_images).iter_records():
            if row.box is not None and row.status in ("auto", "accepted", "corrected"):
                pair = {"question": render_question(row.object),
                        "answer": render_grounding(template, row.object, row.box.xyxy(),
                                                   row.width, row.height)}
                break
    return pair, step


def run_demo(out: str | Path, config: DemoConfig | None = None, *, overwrite: bool = False,
             progress: ProgressFactory | None = None,
             on_stage: Callable[[StageReport], None] | None = None) -> DemoReport:
    """Run every stage into ``out`` (see the module docstring) and return what each did.

    ``progress`` draws a bar per stage; ``on_stage`` hears of each stage as it finishes.
    """
    from ovla_data.annotate import annotate
    from ovla_data.capture.sim.episodes import capture_sim_episodes
    from ovla_data.capture.sim.images import capture_sim_images, sim_image_tasks
    from ovla_data.capture.sim.rig import load_rig
    from ovla_data.eval import evaluate, write_report
    from ovla_data.export import export
    from ovla_data.export.dexvla import require_h5py
    from ovla_data.mix import mix, spec_from_flags
    from ovla_data.report import render_preview
    from ovla_data.review import QueueSpec, review

    config = config or DemoConfig()
    out = Path(out).resolve()
    require_h5py()  # the DexVLA export's, checked before any work
    bars = progress or no_progress
    start_recipe_dir(out, MARKER, "demo", ENTRIES, overwrite=overwrite)
    report = DemoReport(out=str(out), config=asdict(config))
    started = time.perf_counter()
    rig = load_rig()
    cache = out / ".cache"
    workers = config.workers

    def stage(name: str, path: Path, rows: int, t0: float, detail: str = "") -> None:
        done = StageReport(name, rows, round(time.perf_counter() - t0, 2), str(path), detail)
        report.stages.append(done)
        if on_stage is not None:
            on_stage(done)

    images = out / "images"
    t0 = time.perf_counter()
    total = sim_image_tasks(rig, config.images_per_object)
    with bars("capture sim images", total) as advance:
        result = capture_sim_images(images, rig, images_per_object=config.images_per_object,
                                    seed=config.seed, size=config.size, workers=workers,
                                    progress=advance)
    stage("capture images", images, result.rows, t0,
          f"{config.images_per_object} per object of "
          f"{', '.join(o.display_name for o in rig.objects)}")

    episodes = out / "episodes"
    t0 = time.perf_counter()
    with bars("capture sim episodes", config.episodes) as advance:
        result = capture_sim_episodes(episodes, rig, episodes=config.episodes,
                                      steps=config.steps, seed=config.seed, size=config.size,
                                      workers=workers, progress=advance)
    stage("capture episodes", episodes, result.rows, t0,
          f"{config.episodes} scripted move-to episodes, cameras "
          f"{', '.join(c.name for c in rig.cameras)}")

    annotated: dict[str, Path] = {}
    for key, source, extra in (("images", images, {}), ("episodes", episodes,
                                                        {"camera": rig.episodes.annotated_camera})):
        annotated[key] = out / f"annotated-{key}"
        t0 = time.perf_counter()
        with bars(f"annotate {key}", None) as advance:
            summary = annotate(source, annotated[key], detector="border", cache_dir=cache,
                               workers=workers, progress=advance, **extra)
        stage(f"annotate {key}", annotated[key], summary.rows, t0,
              f"border detector: {summary.auto} auto-accepted, {summary.needs_review} "
              "need review")

    t0 = time.perf_counter()
    eval_dir = out / "eval"
    for key in ("images", "episodes"):
        scored = evaluate(annotated[key])
        write_report(scored, eval_dir / key)
        report.recall[key] = scored.recall_50
    stage("eval", eval_dir, 0, t0, "recall@0.5 of the border detector: " + ", ".join(
        f"{k} {v:.3f}" for k, v in report.recall.items()))

    reviewed: dict[str, Path] = {}
    for key in ("images", "episodes"):
        reviewed[key] = out / f"reviewed-{key}"
        t0 = time.perf_counter()
        run = review(annotated[key], reviewed[key], scripted="truth", viewer="none",
                     save=out / f"review-{key}.rrd",
                     queue_spec=QueueSpec(sample_accepted=config.spot_check, seed=config.seed),
                     reviewer="demo (sim ground truth)", stdout=io.StringIO(),
                     stdin=io.StringIO())
        session, applied = run.session, run.applied
        actions = ", ".join(f"{k} {v}" for k, v in sorted(session.actions.items()))
        stage(f"review {key}", reviewed[key], applied.rows_out if applied else 0, t0,
              f"{session.decided} decided from ground truth ({actions}); spot checks "
              f"{session.spot_checks}, changed {session.spot_changed}; "
              f"viewer log {out / f'review-{key}.rrd'}")

    t0 = time.perf_counter()
    sheets = [render_preview(reviewed["images"], out / "preview-images.png", per_object=6,
                             thumb=192),
              render_preview(reviewed["episodes"], out / "preview-episodes.png", per_object=8,
                             thumb=192, max_rows=4)]
    stage("preview", out / "preview-images.png", 0, t0,
          f"contact sheets {', '.join(s.path.name for s in sheets)}")

    mixed = out / "mixed"
    t0 = time.perf_counter()
    spec = spec_from_flags(robot=reviewed["episodes"], vl=reviewed["images"],
                           ratio=config.ratio, seed=config.seed, template=config.template)
    with bars("mix", None) as advance:
        mixed_result = mix(spec, mixed, workers=workers, progress=advance)
    counts = ", ".join(f"{k} {v}" for k, v in mixed_result.counts.items())
    stage("mix", mixed, mixed_result.rows, t0, f"robot : image-text = {config.ratio} ({counts})")

    for fmt, name in (("llamafactory", "export llamafactory"), ("dexvla-hdf5", "export dexvla")):
        target = out / "exports" / fmt
        t0 = time.perf_counter()
        with bars(name, mixed_result.rows) as advance:
            exported = export(mixed, fmt, target, progress=advance)
        stage(name, target, exported.samples or exported.episodes, t0,
              f"{exported.samples} samples, {exported.episodes} episodes, "
              f"{exported.images} images")

    report.pair, report.step = _rendered_examples(mixed, reviewed["images"], config.template)
    report.seconds = round(time.perf_counter() - started, 2)
    finish_recipe_dir(out, MARKER, "demo", report)
    return report


"""``ovla-data annotate``: boxes from an open-vocabulary detector, with review flags."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ovla_data.cli import _engine
from ovla_data.cli._progress import progress_bar


def annotate(
    captures: Path = typer.Argument(..., help="Captures (capture phone, camera or sim)."),
    out: Path = typer.Option(..., "--out", "-o", help="The annotated shard set to write."),
    detector: str = typer.Option("auto", "--detector", "-d",
                                 help="auto, border, transformers, dinox, exemplar, sim-gt, "
                                      "fixed (auto: dinox with DDS_CLOUDAPI_TOKEN, else "
                                      "exemplar with --exemplars, else a local --model, else "
                                      "border)."),
    model: str | None = typer.Option(None, "--model", "-m",
                                     help="Local model directory or hub id (transformers; "
                                          "exemplar: an OWLv2/OWL-ViT for image-guided "
                                          "matching), or the JSON file of the fixed detector."),
    exemplars: Path | None = typer.Option(None, "--exemplars",
                                          help="A reviewed shard set whose accepted boxes the "
                                               "exemplar detector matches (auto picks it)."),
    options: str | None = typer.Option(None, "--options",
                                       help='Detector options as JSON: {"device": "cpu"}.'),
    threshold: float = typer.Option(0.1, "--threshold", help="Lowest candidate score kept."),
    top_k: int = typer.Option(5, "--top-k", help="Candidates kept per row."),
    auto_accept: float = typer.Option(0.5, "--auto-accept",
                                      help="Lowest top score accepted without review."),
    batch_size: int = typer.Option(8, "--batch-size", help="Images per detector call."),
    camera: str | None = typer.Option(None, "--camera",
                                      help="Robot steps: the camera to box the target in "
                                           "(default: the set's annotated camera)."),
    check_camera: str | None = typer.Option(
        None, "--check-camera",
        help="Robot steps: also detect keyframes in this camera and send the episode to "
             "review where the two views disagree."),
    keyframes: str = typer.Option("every:10", "--keyframes",
                                  help="Robot steps: detect on every:K steps or the first only "
                                       "(plus the last, and bisected where the box jumps)."),
    propagate: str = typer.Option("interpolate", "--propagate",
                                  help="Robot steps between keyframes: interpolate or carry."),
    cache_dir: Path | None = typer.Option(None, "--cache-dir",
                                          help="Detection cache (default $OVLA_CACHE_DIR or "
                                               "~/.cache/ovla-data)."),
    no_cache: bool = typer.Option(False, "--no-cache", help="Do not read or write the cache."),
    allow_download: bool = typer.Option(False, "--allow-download",
                                        help="Let transformers fetch --model from the hub."),
    workers: int | None = typer.Option(None, "--workers", "-j",
                                       help="Processes (default: one per core)."),
    engine: str = _engine.ENGINE,
    ray_address: str | None = _engine.RAY_ADDRESS,
    concurrency: int | None = _engine.CONCURRENCY,
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing shard set."),
) -> None:
    """Run a detector over captures or robot steps: candidates, a chosen box, a review status.

    Example: ovla-data annotate data/sim-images --out data/sim-annotated --detector border

    Example: ovla-data annotate data/robot --out data/robot-annotated --keyframes every:5

    Rerun the same command after a crash: it finishes only the unfinished row groups.
    """
    from ovla_data.annotate import AnnotateError, group_tasks
    from ovla_data.annotate import annotate as run_annotate
    from ovla_data.shards import ShardReader

    extra = {}
    if options:
        try:
            extra = json.loads(options)
        except json.JSONDecodeError as err:
            raise AnnotateError(f"--options is not JSON: {err}") from None
        if not isinstance(extra, dict):
            raise AnnotateError("--options must be a JSON object")
    if allow_download:
        extra["allow_download"] = True
    if propagate not in ("interpolate", "carry"):
        raise AnnotateError(f"--propagate must be interpolate or carry, got {propagate!r}")
    reader = ShardReader(captures)
    if reader.kind == "robot_step":
        from ovla_data.annotate_robot import KeyframePolicy, episode_tasks

        KeyframePolicy.parse(keyframes)
        tasks = len(episode_tasks(reader))
    else:
        tasks = len(group_tasks(reader))
    with progress_bar("annotating", tasks) as advance:
        summary = run_annotate(
            captures, out, detector=detector, model=model, options=extra, exemplars=exemplars,
            threshold=threshold, camera=camera, check_camera=check_camera,
            keyframes=keyframes,
            interpolate=propagate == "interpolate",
            top_k=top_k, auto_accept=auto_accept, batch_size=batch_size, cache_dir=cache_dir,
            use_cache=not no_cache, workers=workers, overwrite=overwrite, progress=advance,
            engine=_engine.engine_from(engine, workers, ray_address, concurrency))
    typer.echo(f"detector: {summary.detector}")
    typer.echo(f"wrote {summary.rows} rows to {out}: {summary.auto} auto-accepted, "
               f"{summary.needs_review} need review")
    if summary.reasons:
        typer.echo("review reasons: " + ", ".join(f"{k} {v}" for k, v in summary.reasons.items()))

"""``ovla-data capture sim``: render meshes in the simulated rig, with exact boxes."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import typer

from ovla_data.capture.sim.rig import ObjectSpec, RigError, load_rig
from ovla_data.cli import _engine
from ovla_data.cli._parsing import parse_size
from ovla_data.cli._progress import progress_bar


def _object_specs(objects: list[str], size_m: float) -> list[ObjectSpec]:
    specs = []
    for entry in objects:
        name, sep, path = entry.rpartition("=")
        mesh = Path(path if sep else entry).expanduser()
        specs.append(ObjectSpec(mesh=mesh.resolve(), name=name or None, size_m=size_m))
    return specs


def sim(
    rig_file: Path | None = typer.Argument(None, help="A rig TOML (default: the preset)."),
    out: Path = typer.Option(..., "--out", "-o", help="The shard set to write."),
    preset: str | None = typer.Option(None, "--preset", help="Base rig preset (objectvla)."),
    objects: list[str] | None = typer.Option(
        None, "--objects", help="Mesh files to capture, as PATH or NAME=PATH (repeatable; "
                                "default: the rig's objects, else the shipped meshes)."),
    size_m: float = typer.Option(0.15, "--size-m", help="Longest side of --objects, metres."),
    images_per_object: int = typer.Option(20, "--images-per-object", "-n",
                                          help="Image captures per object."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random draw."),
    episodes: int = typer.Option(0, "--episodes", help="Render N scripted robot episodes "
                                                       "(robot steps) instead of images."),
    task: str = typer.Option("move-to", "--task", help="Episode task (move-to)."),
    steps: int | None = typer.Option(None, "--steps", help="Steps per episode (rig default)."),
    size: str | None = typer.Option(None, "--size", help="Override every camera's WIDTHxHEIGHT."),
    backgrounds: Path | None = typer.Option(None, "--backgrounds",
                                            help="Folder of images used as table surfaces."),
    workers: int | None = typer.Option(None, "--workers", "-j", help="Processes (default: "
                                                                     "one per core)."),
    engine: str = _engine.ENGINE,
    ray_address: str | None = _engine.RAY_ADDRESS,
    concurrency: int | None = _engine.CONCURRENCY,
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing shard set."),
    resume: bool = typer.Option(False, "--resume", help="Keep the finished tasks of an "
                                                        "interrupted run."),
) -> None:
    """Render image-text captures (or scripted robot episodes) of meshes with exact boxes.

    Example: ovla-data capture sim --out data/sim-images --images-per-object 20

    Example: ovla-data capture sim --out data/sim-robot --episodes 10 --task move-to
    """
    from ovla_data.capture.sim.episodes import capture_sim_episodes
    from ovla_data.capture.sim.images import capture_sim_images, sim_image_tasks
    from ovla_data.capture.sim.scene import list_backgrounds
    from ovla_data.shards import check_output

    check_output(out, overwrite=overwrite)
    rig = load_rig(rig_file, preset=preset)
    if objects:
        rig = rig.model_copy(update={"objects": _object_specs(objects, size_m)})
    if task != rig.episodes.task:
        raise RigError(f"unknown episode task {task!r}: the rig scripts {rig.episodes.task!r}")
    resolution = parse_size(size) if size else None
    background_files = tuple(list_backgrounds(backgrounds))
    started = time.perf_counter()
    common = dict(seed=seed, size=resolution, backgrounds=background_files, workers=workers,
                  engine=_engine.engine_from(engine, workers, ray_address, concurrency),
                  overwrite=overwrite, resume=resume)
    if episodes:
        with progress_bar("rendering episodes", episodes) as advance:
            result = capture_sim_episodes(out, rig, episodes=episodes, steps=steps,
                                          progress=advance, **common)
        what = f"{result.rows} robot steps in {episodes} episodes"
    else:
        total = sim_image_tasks(rig, images_per_object)
        with progress_bar("rendering captures", total) as advance:
            result = capture_sim_images(out, rig, images_per_object=images_per_object,
                                        progress=advance, **common)
        what = f"{result.rows} image captures of {len(rig.objects)} objects"
    elapsed = time.perf_counter() - started
    typer.echo(f"wrote {what} to {out} in {elapsed:.1f} s")
    if not episodes:
        from ovla_data.shards import ShardReader

        flags = Counter(f for row in ShardReader(out).iter_rows(columns=["quality_flags"])
                        for f in row["quality_flags"])
        if flags:
            typer.echo("flagged: " + ", ".join(f"{k} {v}" for k, v in sorted(flags.items())))

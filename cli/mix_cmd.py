"""``ovla-data mix``: robot steps and image-text pairs at an exact ratio, as mixed shards."""

from __future__ import annotations

from pathlib import Path

import typer

from ovla_data.cli import _engine
from ovla_data.cli._progress import progress_bar


def _describe(name: str, report: dict) -> str:
    seen = (f"each seen {report['min_seen']}x" if report["min_seen"] == report["max_seen"]
            else f"seen {report['min_seen']}-{report['max_seen']}x")
    how = ("repeated, reshuffled each pass" if report["passes"] > 1 else
           "subsampled without repetition" if report["passes"] < 1 else "one pass")
    drawn = ", by episode" if report["drawn_by"] == "episode" else ""
    left_out = sum(report["excluded"].values())
    reasons = ", ".join(f"{k} {v}" for k, v in report["excluded"].items())
    extra = f"; {left_out} rows left out ({reasons})" if left_out else ""
    empty = f"; {report['empty_reasoning']} with empty reasoning" \
        if report["empty_reasoning"] else ""
    return (f"  {name}: {report['samples']:,} {report['unit']}s{drawn} from "
            f"{report['usable']:,} usable rows ({report['passes']:.2f} passes, {how}; {seen})"
            f"{extra}{empty}")


def mix(
    spec_file: Path | None = typer.Argument(None, help="A mixture spec (mixture.toml)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="The mixed shard set to write."),
    robot: Path | None = typer.Option(None, "--robot", help="Without a spec: the annotated "
                                                            "robot set (the anchor)."),
    vl: Path | None = typer.Option(None, "--vl", help="Without a spec: the reviewed "
                                                      "image-text set."),
    ratio: str | None = typer.Option(None, "--ratio",
                                     help="Without a spec: ROBOT:IMAGE_TEXT (default 10:1)."),
    seed: int | None = typer.Option(None, "--seed", help="Seed (overrides the spec's)."),
    length: str | None = typer.Option(None, "--length",
                                      help="Samples, or anchor-epoch (overrides the spec's)."),
    template: str | None = typer.Option(None, "--template",
                                        help="Without a spec: the grounding template."),
    include_status: str | None = typer.Option(
        None, "--include-status",
        help="Without a spec: statuses of usable image-text rows (default "
             "auto,accepted,corrected)."),
    weight_by: str | None = typer.Option(None, "--weight-by",
                                         help="Without a spec: robot frames drawn by sample "
                                              "(default) or episode."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Check and plan; write nothing."),
    workers: int | None = typer.Option(None, "--workers", "-j",
                                       help="Processes (default: one per core)."),
    engine: str = _engine.ENGINE,
    ray_address: str | None = _engine.RAY_ADDRESS,
    concurrency: int | None = _engine.CONCURRENCY,
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing shard set."),
) -> None:
    """Mix robot steps and image-text pairs at an exact ratio into mixed shards.

    Example: ovla-data mix mixture.toml --out data/mixed

    Example: ovla-data mix --robot data/robot-annot --vl data/vl-reviewed --out data/mixed

    At every prefix of the sequence each source is within one sample of its share; the same
    spec and seed give the same sequence. Rerun the same command after a crash to finish it.
    """
    from ovla_data.mix import Mixture, load_spec, spec_from_flags
    from ovla_data.mix import mix as run_mix
    from ovla_data.mix.materialize import mix_tasks
    from ovla_data.mix.spec import MixSpecError
    from ovla_data.shards import check_output

    if spec_file is not None:
        simple = {"--robot": robot, "--vl": vl, "--ratio": ratio, "--template": template,
                  "--include-status": include_status, "--weight-by": weight_by}
        given = [flag for flag, value in simple.items() if value is not None]
        if given:
            raise MixSpecError(f"{', '.join(given)} describe a mixture without a spec file; "
                               f"with {spec_file} set them in the file")
        spec = load_spec(spec_file).with_overrides(seed=seed, length=length)
    else:
        statuses = tuple(s.strip() for s in include_status.split(",")) \
            if include_status else None
        spec = spec_from_flags(robot=robot, vl=vl, ratio=ratio or "10:1", seed=seed or 0,
                               length=length, template=template, include_status=statuses,
                               weight_by=weight_by or "sample")
    if out is None and not dry_run:
        raise MixSpecError("--out is required (or pass --dry-run to only plan)")
    if out is not None:
        check_output(out, overwrite=overwrite)
    mixture = Mixture(spec)
    weights = " : ".join(f"{n} {w}" for n, w in zip(mixture.names, mixture.weights,
                                                    strict=True))
    typer.echo(f"mixture {mixture.spec_hash}: {mixture.length:,} samples per epoch "
               f"(seed {spec.seed}; {weights}; worst prefix error "
               f"{mixture.interleave.max_error:.3f} samples)")
    for name, report in mixture.source_report().items():
        typer.echo(_describe(name, report))
    if dry_run:
        return
    assert out is not None
    tasks = len(mix_tasks(mixture.length))
    with progress_bar("mixing", tasks) as advance:
        result = run_mix(spec, out, engine=_engine.engine_from(engine, workers, ray_address,
                                                               concurrency),
                         workers=workers, overwrite=overwrite, progress=advance,
                         mixture=mixture)
    resumed = f" (resumed: {result.tasks_skipped} tasks were done)" \
        if result.tasks_skipped else ""
    typer.echo(f"wrote {result.rows:,} rows to {out}{resumed}")

"""``ovla-data review``: verify and correct the detector's boxes; the terminal decides, Rerun
shows."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import typer


def review(
    annotated: Path = typer.Argument(..., help="An annotated shard set (ovla-data annotate)."),
    out: Path = typer.Option(..., "--out", "-o",
                             help="REVIEWED: the shard set to write from the corrections log."),
    viewer: str = typer.Option("auto", "--viewer",
                               help="spawn (a native window; serve when there is no display), "
                                    "serve (web viewer on --bind), save (an .rrd: --save FILE, "
                                    "save=FILE, default REVIEWED.review.rrd) or none; auto: "
                                    "spawn on a terminal, none when scripted."),
    save: Path | None = typer.Option(None, "--save",
                                     help="Also write everything shown to this .rrd file."),
    bind: str = typer.Option("127.0.0.1", "--bind",
                             help="Where spawn/serve listen; 0.0.0.0 only for remote review."),
    port: int | None = typer.Option(None, "--port", help="The viewer's gRPC port (9876)."),
    web_port: int | None = typer.Option(None, "--web-port",
                                        help="The web viewer's HTTP port (9090)."),
    queue: str = typer.Option("needs-review", "--queue", "-q",
                              help="needs-review, all, low-score or object=NAME."),
    objects: list[str] = typer.Option([], "--object", help="Only this object (repeatable)."),
    sources: list[str] = typer.Option([], "--source",
                                      help="Only this source or robot dataset (repeatable)."),
    reasons: list[str] = typer.Option([], "--reason",
                                      help="Only rows flagged for this reason (repeatable)."),
    score_below: float = typer.Option(0.5, "--score-below",
                                      help="The score under which --queue low-score takes rows."),
    sample_accepted: float = typer.Option(0.0, "--sample-accepted",
                                          help="Share of auto-accepted rows mixed in as a "
                                               "spot check (0-1)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the spot-check draw."),
    reviewer: str | None = typer.Option(None, "--reviewer",
                                        help="Who decides (default: your user name)."),
    log: Path | None = typer.Option(None, "--log",
                                    help="The corrections log (default: "
                                         "REVIEWED.corrections.jsonl beside REVIEWED)."),
    scripted: str | None = typer.Option(None, "--scripted",
                                        help="Decisions from FILE, - (stdin, one a line) or "
                                             "truth (sim ground truth)."),
    apply_only: bool = typer.Option(False, "--apply",
                                    help="Only write REVIEWED from the log; no review loop."),
    no_apply: bool = typer.Option(False, "--no-apply",
                                  help="Do not write REVIEWED when the loop ends."),
    keep_rejected: bool = typer.Option(False, "--keep-rejected",
                                       help="Keep rejected rows in REVIEWED (status rejected)."),
    export: tuple[str, Path] | None = typer.Option(None, "--export", metavar="coco|csv FILE",
                                                   help="Write the queue as COCO or CSV (and "
                                                        "its images) for another tool; no loop."),
    import_file: Path | None = typer.Option(None, "--import",
                                            help="Log the boxes of a fixed COCO/CSV file, then "
                                                 "write REVIEWED."),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="Replace a REVIEWED that review did not write."),
) -> None:
    """Review the detector's boxes: accept, reject, choose, edit; every decision fsynced.

    Example: ovla-data review data/sim-annotated --out data/sim-reviewed --viewer serve

    Keys: a accept, r reject, 1-9 choose, e edit (x1 y1 x2 y2, or nudges like x1-4),
    n not visible, u undo, b back, s skip, q quit. Rerun the same command to resume.
    """
    from ovla_data.review.apply import apply_decisions
    from ovla_data.review.errors import ReviewError
    from ovla_data.review.log import CorrectionsLog, default_log_path
    from ovla_data.review.queue import QueueSpec, build_queue
    from ovla_data.review.session import default_reviewer
    from ovla_data.review.session import review as run_review
    from ovla_data.shards import ShardReader

    command = shlex.join(["ovla-data", *sys.argv[1:]])
    spec = QueueSpec(mode=queue, objects=tuple(objects), sources=tuple(sources),
                     reasons=tuple(reasons), score_below=score_below,
                     sample_accepted=sample_accepted, seed=seed)
    log_path = log or default_log_path(out)
    if sum(bool(x) for x in (apply_only, export, import_file)) > 1:
        raise ReviewError("--apply, --export and --import each run alone: pick one")
    if export:
        from ovla_data.review.interchange import export_queue
        from ovla_data.review.log import final_decisions

        fmt, path = export
        reader = ShardReader(annotated)
        items = build_queue(reader, spec)
        done = export_queue(reader, items, path, fmt, final=final_decisions(log_path))
        typer.echo(f"exported {done.rows} queue rows to {done.path}"
                   + (f" (images in {done.images_dir})" if done.images_dir else ""))
        return
    if import_file:
        from ovla_data.review.interchange import import_file as run_import

        reader = ShardReader(annotated)
        with CorrectionsLog(log_path, reviewer=reviewer or default_reviewer()) as opened:
            summary = run_import(reader, import_file, opened)
        logged = ", ".join(f"{k} {v}" for k, v in sorted(summary.logged.items())) or "nothing"
        typer.echo(f"imported {import_file}: logged {logged}; {summary.unchanged} unchanged, "
                   f"{summary.silent} without a statement, {summary.unknown} unknown ids")
        for problem in summary.problems[:10]:
            typer.echo(f"  {problem}", err=True)
        if len(summary.problems) > 10:
            typer.echo(f"  ... {len(summary.problems) - 10} more problems", err=True)
        if not no_apply:
            _report_apply(apply_decisions(annotated, log_path, out, keep_rejected=keep_rejected,
                                          overwrite=overwrite, command=command))
        return
    if apply_only:
        _report_apply(apply_decisions(annotated, log_path, out, keep_rejected=keep_rejected,
                                      overwrite=overwrite, command=command))
        return
    if viewer.startswith(("save=", "save:")):
        viewer, save = "save", Path(viewer[5:])
    if viewer == "auto":
        viewer = "spawn" if scripted is None and sys.stdin.isatty() else "none"
    if viewer == "save" and save is None:
        save = out.with_name(out.name + ".review.rrd")
    if viewer == "none" and save is not None:
        viewer = "save"
    run = run_review(annotated, out, queue_spec=spec, log_path=log_path, reviewer=reviewer,
                     scripted=scripted, viewer=viewer, save=save, bind=bind, port=port,
                     web_port=web_port, apply=not no_apply, keep_rejected=keep_rejected,
                     overwrite=overwrite, command=command)
    s = run.session
    typer.echo(f"reviewed {s.this_session} this session ({s.rate_per_min:.1f}/min); "
               f"{s.decided}/{s.queue} of the queue decided, {s.left} left; log {run.log_path}")
    if s.spot_checks:
        typer.echo(f"spot checks: {s.spot_decided} of {s.spot_checks} auto-accepted rows "
                   f"reviewed, {s.spot_changed} changed")
    if run.rrd:
        typer.echo(f"saved the viewer log to {run.rrd}")
    if run.applied is not None:
        _report_apply(run.applied)


def _report_apply(summary) -> None:
    statuses = ", ".join(f"{k} {v}" for k, v in sorted(summary.statuses.items())) or "none"
    typer.echo(f"wrote {summary.rows_out} rows to {summary.out}: decided {summary.decided} "
               f"({statuses}); {summary.excluded} rejected left out; "
               f"{summary.needs_review} still need review")
    if summary.propagated:
        redone = ", ".join(f"{k} {v}" for k, v in sorted(summary.propagated.items()))
        typer.echo(f"re-propagated {sum(summary.propagated.values())} robot steps from the "
                   f"reviewed keyframes ({redone})")
    if summary.unmatched:
        typer.echo(f"note: {summary.unmatched} logged decisions are for samples not in this set",
                   err=True)

"""A new object from about 21 phone photos, ready for one short epoch of continued training.

The paper's cheap path: ``capture phone`` the photos; ``annotate`` them with the auto detector;
match the crops of the boxes accepted so far in every photo (the ``exemplar`` detector): a
row left for review takes the match's box where the rules accept it, and an accepted row whose
box the match confidently puts elsewhere goes to review. Accepted so far means
by the rules, or, when the rules accepted none, by the person: the review then stops at the
first box they give, the matching runs, and the review goes on with the rest. ``review`` takes
what is still uncertain in the terminal loop (``yes``: keep what the rules accepted, no person);
then mix the new pairs with a replay share of the base data (a mixed shard set, whose
``manifest.json`` records its spec, or a mixture TOML), so continued training does not forget
the old objects and robot skills. The report separates the person's time in review from the
compute time of everything else.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, TextIO

from ovla_data.recipes.outputs import (
    ProgressFactory,
    RecipeError,
    StageReport,
    finish_recipe_dir,
    no_progress,
    start_recipe_dir,
)

ACCEPTED_BY_RULE = ("auto", "accepted", "corrected")
MARKER = "add-object.json"


@dataclass
class AddObjectReport:
    """What ``add_object`` did: stages, the new pairs used, and the two clocks (seconds)."""

    out: str
    object: str
    stages: list[StageReport] = field(default_factory=list)
    new_pairs: int = 0
    left_for_review: int = 0
    human_seconds: float = 0.0
    compute_seconds: float = 0.0
    mixed: str = ""
    counts: dict[str, int] = field(default_factory=dict)


def base_spec(base: str | Path):
    """The mixture spec of ``base``: a mixture TOML, or a mixed shard set's recorded spec."""
    from ovla_data.mix.spec import load_spec, spec_from_dict
    from ovla_data.shards import ShardReader

    base = Path(base)
    if base.is_file():
        return load_spec(base)
    if not base.is_dir():
        raise RecipeError(f"--base {base}: no such mixed shard set or mixture TOML")
    reader = ShardReader(base)
    spec = reader.manifest.info.get("mixture", {}).get("spec") if reader.kind == "mixed" else None
    if spec is None:
        raise RecipeError(f"--base {base} holds {reader.kind} rows, not a mixed shard set: "
                             "give a mixed set (ovla-data mix) or a mixture TOML")
    return spec_from_dict(spec, where=f"{base}/manifest.json")


def replay_spec(new: Path, base, *, replay: float, seed: int, length: int | None):
    """The new pairs as the anchor (share ``1 - replay``) and the base's sources sharing
    ``replay`` in their own proportions, in the base's grounding template; weights are the
    smallest integers of those shares (``replay`` to 1/1000), so the sequence's period stays
    short."""
    from ovla_data.mix.spec import spec_from_dict

    if not 0.0 <= replay < 1.0:
        raise RecipeError(f"--replay must be a share in [0, 1), got {replay}")
    share = Fraction(replay).limit_denominator(1000)
    base_weights = [Fraction(s.weight).limit_denominator(1000) for s in base.sources]
    total = sum(base_weights)
    weights = [(1 - share) * total] + ([share * w for w in base_weights] if share else [])
    scale = math.lcm(*(w.denominator for w in weights))
    weights = [w * scale for w in weights]
    divisor = math.gcd(*(int(w) for w in weights))
    sources: list[dict[str, Any]] = [{"name": "new", "path": str(new), "anchor": True,
                                      "weight": int(weights[0]) // divisor}]
    for s, weight in zip(base.sources, weights[1:], strict=False):
        entry = s.model_dump(mode="json", exclude_none=True)
        entry.update(name=f"base-{s.name}", anchor=False, weight=int(weight) // divisor)
        sources.append(entry)
    data: dict[str, Any] = {"seed": seed, "template": base.grounding_template(),
                            "source": sources}
    if length is not None:
        data["length"] = length
    return spec_from_dict(data, where="add-object")


def _merge_exemplar(detector_set: Path, exemplar_set: Path, out: Path, command: str | None
                    ) -> tuple[int, int]:
    """Rows the detector left for review take the exemplar's box where its rules accepted it,
    else keep the detector's row with the exemplar's candidates first; an auto-accepted row
    whose box the exemplar confidently puts elsewhere (IoU < 0.5) goes to review
    (``exemplar_disagrees``). Returns (rows taken, rows sent to review)."""
    from ovla_data.boxes import box_iou
    from ovla_data.records import AnnotatedImage
    from ovla_data.shards import ShardReader, ShardWriter

    found = {r.sample_id: r for r in ShardReader(exemplar_set).iter_records()}
    reader = ShardReader(detector_set)
    taken = flagged = 0
    with ShardWriter(out, AnnotatedImage, command=command,
                     parents=[reader.as_parent(), ShardReader(exemplar_set).as_parent()],
                     info={**reader.manifest.info, "exemplar_pass": str(exemplar_set)}) as w:
        for row in reader.iter_records():
            other = found.get(row.sample_id)
            if other is None or not other.candidates:
                w.write(row)
                continue
            merged = [*other.candidates, *row.candidates][:10]
            if row.status == "needs_review" and other.status == "auto":
                row, taken = other, taken + 1
            elif row.status == "needs_review":
                row = row.model_copy(update={
                    "candidates": merged, "reasons": sorted({*row.reasons, "exemplar_unsure"})})
            elif (row.status == "auto" and other.status == "auto" and row.box is not None
                  and other.box is not None
                  and box_iou(row.box.xyxy(), other.box.xyxy())[0, 0] < 0.5):
                flagged += 1
                row = row.model_copy(update={
                    "status": "needs_review", "candidates": merged,
                    "reasons": sorted({*row.reasons, "exemplar_disagrees"})})
            w.write(row)
    return taken, flagged


def _has_rows(path: Path, statuses: tuple[str, ...]) -> bool:
    from ovla_data.shards import ShardReader

    if not (path / "manifest.json").is_file():
        return False
    return any(row["status"] in statuses and row["box"] is not None
               for row in ShardReader(path).iter_rows(columns=["status", "box"]))


def add_object(photos: str | Path, out: str | Path, *, object_name: str, base: str | Path,
               replay: float = 0.5, detector: str = "auto", model: str | None = None,
               auto_accept: float = 0.5, max_side: int | None = 1024, yes: bool = False,
               scripted: str | None = None, viewer: str = "none", reviewer: str | None = None,
               length: int | None = None, seed: int = 0, workers: int | None = None,
               overwrite: bool = False, command: str | None = None,
               stdin: TextIO | None = None, stdout: TextIO | None = None,
               progress: ProgressFactory | None = None,
               on_stage: Callable[[StageReport], None] | None = None) -> AddObjectReport:
    """Run the new-object flow into ``out`` (see the module docstring).

    Review is the terminal loop on ``stdin``/``stdout`` unless ``yes`` (no review: rows the
    rules did not accept are left out of the mixture) or ``scripted`` (a decisions file, ``-``,
    or ``truth``). The base spec is checked before any photo is read.
    """
    from ovla_data.annotate import annotate
    from ovla_data.capture.phone import capture_phone
    from ovla_data.mix import mix
    from ovla_data.review import review
    from ovla_data.review.apply import apply_decisions
    from ovla_data.shards import ShardReader

    out = Path(out).resolve()
    spec_of_base = base_spec(base)
    if not 0.0 <= replay < 1.0:
        raise RecipeError(f"--replay must be a share in [0, 1), got {replay}")
    start_recipe_dir(out, MARKER, "add-object", overwrite=overwrite)
    bars = progress or no_progress
    report = AddObjectReport(out=str(out), object=object_name)
    cache = out / ".cache"

    def stage(name: str, path: Path, rows: int, t0: float, detail: str = "",
              human: bool = False) -> None:
        seconds = round(time.perf_counter() - t0, 2)
        done = StageReport(name, rows, seconds, str(path), detail)
        report.stages.append(done)
        if not human:
            report.compute_seconds += seconds
        if on_stage is not None:
            on_stage(done)

    captures = out / "captures"
    t0 = time.perf_counter()
    with bars("capture phone", None) as advance:
        captured = capture_phone(photos, captures, object_name=object_name, max_side=max_side,
                                 workers=workers, progress=advance, command=command)
    stage("capture phone", captures, captured.rows, t0,
          f"{len(captured.quarantine)} quarantined, {captured.duplicates} duplicates")

    detected = out / "annotated-detector"
    t0 = time.perf_counter()
    with bars("annotate", None) as advance:
        first = annotate(captures, detected, detector=detector, model=model,
                         auto_accept=auto_accept, cache_dir=cache, workers=workers,
                         progress=advance, command=command)
    stage("annotate", detected, first.rows, t0,
          f"{first.detector}: {first.auto} auto-accepted, {first.needs_review} need review")

    reviewed = out / "reviewed"
    log_path = out / "corrections.jsonl"
    stdin = stdin if stdin is not None else sys.stdin
    stdout = stdout if stdout is not None else sys.stdout

    def run_review(annotated: Path, until_boxed: bool = False):
        run = review(annotated, reviewed, scripted=scripted, viewer=viewer, reviewer=reviewer,
                     log_path=log_path, stdin=stdin, stdout=stdout, command=command,
                     apply=not until_boxed, until_boxed=until_boxed)
        report.human_seconds = round(report.human_seconds + run.session.elapsed_s, 2)
        return run

    seeds, seed_statuses = detected, ACCEPTED_BY_RULE
    if not first.auto and first.needs_review and not yes:
        t0 = time.perf_counter()
        first_run = run_review(detected, until_boxed=True)
        if first_run.session.decided:
            seeds, seed_statuses = out / "first-reviewed", ("accepted", "corrected")
            apply_decisions(detected, log_path, seeds, command=command)
        stage("review the first box", log_path, first_run.session.decided, t0,
              f"{first_run.session.decided} decided before the first box", human=True)

    annotated = detected
    if _has_rows(seeds, seed_statuses):
        matched, annotated = out / "annotated-exemplar", out / "annotated"
        t0 = time.perf_counter()
        with bars("exemplar matching", None) as advance:
            annotate(captures, matched, detector="exemplar", exemplars=seeds,
                     options={"statuses": ",".join(seed_statuses)},
                     auto_accept=auto_accept, cache_dir=cache, workers=workers,
                     progress=advance, command=command)
        taken, flagged = _merge_exemplar(detected, matched, annotated, command)
        stage("exemplar propagation", annotated, first.rows, t0,
              f"{taken} of {first.needs_review} uncertain rows boxed from the accepted crops; "
              f"{flagged} accepted boxes the crops put elsewhere sent to review")

    t0 = time.perf_counter()
    if yes:
        applied = apply_decisions(annotated, {}, reviewed, command=command)
        stage("review", reviewed, applied.rows_out, t0,
              "--yes: the rules' decisions kept, no person", human=True)
    else:
        run = run_review(annotated)
        applied = run.applied
        stage("review", reviewed, applied.rows_out if applied else 0, t0,
              f"{run.session.decided} decided, {report.human_seconds:.1f} s in review",
              human=True)
    statuses: dict[str, int] = {}
    for row in ShardReader(reviewed).iter_rows(columns=["status"]):
        statuses[row["status"]] = statuses.get(row["status"], 0) + 1
    report.new_pairs = sum(statuses.get(s, 0) for s in ACCEPTED_BY_RULE)
    report.left_for_review = statuses.get("needs_review", 0)
    if report.new_pairs == 0:
        raise RecipeError(f"no photo of {object_name!r} has an accepted box after review "
                             f"({statuses}): review them, or retake the photos")

    mixed = out / "mixed"
    t0 = time.perf_counter()
    spec = replay_spec(reviewed, spec_of_base, replay=replay, seed=seed, length=length)
    with bars("mix", None) as advance:
        result = mix(spec, mixed, workers=workers, progress=advance, command=command)
    report.mixed, report.counts = str(mixed), dict(result.counts)
    stage("mix", mixed, result.rows, t0, f"replay share {replay:g}: " + ", ".join(
        f"{k} {v}" for k, v in result.counts.items()))

    report.compute_seconds = round(report.compute_seconds, 2)
    finish_recipe_dir(out, MARKER, report)
    return report

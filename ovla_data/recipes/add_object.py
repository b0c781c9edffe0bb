"""A new object from about 21 phone photos, ready for one short epoch of continued training.

The paper's cheap path: ``capture phone`` the photos; ``annotate`` them with the auto detector;
match the crops of the boxes accepted so far in every photo (the ``exemplar`` detector): a row
left for review takes the match's box where the rules accept it, and an accepted row whose box
the match confidently puts elsewhere goes to review. Accepted so far means by the rules or,
when the rules accepted none, by the person: the review then stops at the first box they give,
the matching runs, and the review goes on with the rest. ``review`` takes what is still
uncertain in the terminal loop (``yes``: keep what the rules accepted, no person); then the new
pairs are mixed with a replay share of the base data (a mixed shard set, whose manifest records
its spec, or a mixture TOML), so continued training does not forget the old objects and robot
skills. The report separates the person's time in review from the compute time of the rest.

Everything that can be checked (the base's sources, the replay weights, the photos folder, the
decisions file) is checked before any work. The corrections log survives ``overwrite``: sample
ids come from the photos' content, so redoing an interrupted run resumes its review.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Sequence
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
LOG_NAME = "corrections.jsonl"
ENTRIES = {"captures", "annotated-detector", "first-reviewed", "annotated-exemplar",
           "annotated", "reviewed", "mixed", "review.rrd"}
"""Everything add-object writes in its folder besides the log (``overwrite`` deletes no other)."""
MAX_WEIGHT_TOTAL = 10_000
"""Replay weights are integers summing to at most this, so the mixed sequence's period stays
short (exact fractions when they fit, else the shares rounded to this total)."""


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
    """The mixture spec of ``base``, a mixture TOML or a mixed shard set (whose manifest records
    its spec, and its sources' absolute paths as parents), with every source checked to exist."""
    from ovla_data.mix.spec import load_spec, spec_from_dict
    from ovla_data.shards import ShardReader

    base = Path(base)
    if base.is_file():
        spec = load_spec(base)
    elif not base.is_dir():
        raise RecipeError(f"--base {base}: no such mixed shard set or mixture TOML")
    else:
        reader = ShardReader(base)
        data = reader.manifest.info.get("mixture", {}).get("spec") if reader.kind == "mixed" \
            else None
        if data is None:
            raise RecipeError(f"--base {base} holds {reader.kind} rows, not a mixed shard set: "
                              "give a mixed set (ovla-data mix) or a mixture TOML")
        parents = [p.path for p in reader.manifest.parents]
        data = json.loads(json.dumps(data))
        for source, parent in zip(data.get("source", []), parents, strict=False):
            if not Path(source["path"]).is_absolute():
                source["path"] = parent
        spec = spec_from_dict(data, where=f"{base}/manifest.json")
    for source in spec.sources:
        if not (Path(source.path) / "manifest.json").is_file():
            raise RecipeError(f"--base {base}: its source {source.name!r} ({source.path}) is "
                              "not a shard set any more")
    return spec


def replay_weights(replay: float, base_weights: Sequence[float]) -> list[int]:
    """Integer weights of (new, *base sources): ``1 - replay`` for the new pairs, ``replay``
    shared by the base's sources in their own proportions. Exact when the fractions (``replay``
    to 1/1000) fit ``MAX_WEIGHT_TOTAL``, else rounded to it (largest remainder, each at least 1).
    """
    if not 0.0 <= replay < 1.0:
        raise RecipeError(f"--replay must be a share in [0, 1), got {replay}")
    share = Fraction(replay).limit_denominator(1000)
    if replay > 0 and share == 0:
        raise RecipeError(f"--replay {replay} is below 0.001: use 0 for no replay")
    if share == 1:
        raise RecipeError(f"--replay {replay} leaves no room for the new pairs")
    base = [Fraction(w).limit_denominator(1000) for w in base_weights] if share else []
    total = sum(base)
    shares = [1 - share] + [share * w / total for w in base]
    scale = math.lcm(*(s.denominator for s in shares))
    exact = [int(s * scale) for s in shares]
    divisor = math.gcd(*exact)
    exact = [w // divisor for w in exact]
    if sum(exact) <= MAX_WEIGHT_TOTAL:
        return exact
    raw = [s * MAX_WEIGHT_TOTAL for s in shares]
    weights = [max(1, math.floor(r)) for r in raw]
    order = sorted(range(len(raw)), key=lambda i: raw[i] - math.floor(raw[i]), reverse=True)
    for i in order[: max(0, MAX_WEIGHT_TOTAL - sum(weights))]:
        weights[i] += 1
    divisor = math.gcd(*weights)
    return [w // divisor for w in weights]


def replay_spec(new: Path, base, *, replay: float, seed: int, length: int | None):
    """The new pairs as the anchor and the base's sources as ``base-<name>`` at the
    ``replay_weights``, in the base's grounding template."""
    from ovla_data.mix.spec import spec_from_dict

    weights = replay_weights(replay, [s.weight for s in base.sources])
    sources: list[dict[str, Any]] = [{"name": "new", "path": str(new), "anchor": True,
                                      "weight": weights[0]}]
    for source, weight in zip(base.sources, weights[1:], strict=False):
        entry = source.model_dump(mode="json", exclude_none=True)
        entry.update(name=f"base-{source.name}", anchor=False, weight=weight)
        sources.append(entry)
    data: dict[str, Any] = {"seed": seed, "template": base.grounding_template(),
                            "source": sources}
    if length is not None:
        if length < 1:
            raise RecipeError(f"--length must be at least 1 sample, got {length}")
        data["length"] = length
    return spec_from_dict(data, where="add-object")


def _merge_exemplar(detector_set: Path, exemplar_set: Path, out: Path, command: str | None,
                    decided: set[str]) -> tuple[int, int]:
    """Rows the detector left for review take the exemplar's box where its rules accepted
    it, else keep the detector's row with the exemplar's candidates first; an auto-accepted row
    whose box the exemplar confidently puts elsewhere (IoU < 0.5) goes to review
    (``exemplar_disagrees``). Returns (rows taken, rows sent to review), not counting rows a
    person already decided (``decided`` sample ids)."""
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
            fresh = row.sample_id not in decided
            if row.status == "needs_review" and other.status == "auto":
                row = other.model_copy(update={"candidates": merged})
                taken += fresh
            elif row.status == "needs_review":
                row = row.model_copy(update={
                    "candidates": merged, "reasons": sorted({*row.reasons, "exemplar_unsure"})})
            elif (row.status == "auto" and other.status == "auto" and row.box is not None
                  and other.box is not None
                  and box_iou(row.box.xyxy(), other.box.xyxy())[0, 0] < 0.5):
                flagged += fresh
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


def _owl_model(model: str | None) -> str | None:
    """``model`` when it is a local OWLv2/OWL-ViT checkpoint (exemplar's image-guided mode)."""
    from ovla_data.detect.exemplar import OWL_MODEL_TYPES

    if not model or not (Path(model) / "config.json").is_file():
        return None
    try:
        config = json.loads((Path(model) / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return model if config.get("model_type") in OWL_MODEL_TYPES else None


def _check_inside(out: Path, **paths: Path) -> None:
    for flag, path in paths.items():
        path = Path(path).resolve()
        if path == out or path.is_relative_to(out):
            raise RecipeError(f"--{flag} {path} lies inside --out {out}: choose another --out")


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
    or ``truth``), read once across both review passes.
    """
    from ovla_data.annotate import choose_detector
    from ovla_data.detect.registry import detector_class
    from ovla_data.review.session import make_decider
    from ovla_data.review.viewer import VIEWER_MODES
    from ovla_data.templates import check_object_name

    out = Path(out).resolve()
    check_object_name(object_name)
    if not Path(photos).is_dir():
        raise RecipeError(f"{photos}: no such folder of photos")
    if viewer not in VIEWER_MODES:
        raise RecipeError(f"--viewer must be one of {', '.join(VIEWER_MODES)}, got {viewer!r}")
    detector_class(choose_detector(detector, model))
    spec_of_base = base_spec(base)
    replay_spec(out / "reviewed", spec_of_base, replay=replay, seed=seed, length=length)
    _check_inside(out, photos=Path(photos), base=Path(base),
                  **{f"base source {s.name}": Path(s.path) for s in spec_of_base.sources})
    stdin = stdin if stdin is not None else sys.stdin
    stdout = stdout if stdout is not None else sys.stdout
    decider = None if yes else make_decider(scripted, stdin, stdout)
    try:
        start_recipe_dir(out, MARKER, "add-object", ENTRIES, overwrite=overwrite,
                         keep=(LOG_NAME,))
        report = _run(photos, out, object_name, spec_of_base, replay, detector, model,
                      auto_accept, max_side, decider, viewer, reviewer, length, seed, workers,
                      command, progress or no_progress, on_stage)
    finally:
        if decider is not None:
            decider.close()
    finish_recipe_dir(out, MARKER, "add-object", report)
    return report


def _run(photos, out: Path, object_name: str, spec_of_base, replay: float, detector: str,
         model: str | None, auto_accept: float, max_side: int | None, decider, viewer: str,
         reviewer: str | None, length: int | None, seed: int, workers: int | None,
         command: str | None, bars: ProgressFactory,
         on_stage: Callable[[StageReport], None] | None) -> AddObjectReport:
    """The stages of ``add_object`` in its prepared folder."""
    from ovla_data.annotate import annotate
    from ovla_data.capture.phone import capture_phone
    from ovla_data.mix import mix
    from ovla_data.review import review
    from ovla_data.review.apply import apply_decisions
    from ovla_data.review.log import final_decisions
    from ovla_data.shards import ShardReader

    report = AddObjectReport(out=str(out), object=object_name)
    cache = out / ".cache"
    log_path = out / LOG_NAME
    reviewed = out / "reviewed"

    def stage(name: str, path: Path, rows: int, t0: float, detail: str = "",
              human: bool = False) -> None:
        seconds = round(time.perf_counter() - t0, 2)
        report.stages.append(StageReport(name, rows, seconds, str(path), detail))
        if not human:
            report.compute_seconds = round(report.compute_seconds + seconds, 2)
        if on_stage is not None:
            on_stage(report.stages[-1])

    def run_review(annotated: Path, until_boxed: bool = False):
        run = review(annotated, reviewed, viewer=viewer, reviewer=reviewer, log_path=log_path,
                     decider=decider, command=command, apply=not until_boxed,
                     save=out / "review.rrd" if viewer == "save" else None,
                     until_boxed=until_boxed, overwrite=True)
        report.human_seconds = round(report.human_seconds + run.session.elapsed_s, 2)
        return run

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

    seeds, seed_statuses = detected, ACCEPTED_BY_RULE
    if not first.auto and first.needs_review and decider is not None:
        t0 = time.perf_counter()
        opening = run_review(detected, until_boxed=True)
        if opening.session.quit and not _has_boxed(final_decisions(log_path)):
            raise RecipeError("the review stopped before the first box: run the same command "
                              "with --overwrite to go on (your decisions are kept)")
        if _has_boxed(final_decisions(log_path)):
            seeds, seed_statuses = out / "first-reviewed", ("accepted", "corrected")
            apply_decisions(detected, log_path, seeds, command=command)
        stage("review to the first box", log_path, opening.session.decided, t0,
              f"{opening.session.decided} decided", human=True)

    annotated = detected
    if _has_rows(seeds, seed_statuses):
        matched, annotated = out / "annotated-exemplar", out / "annotated"
        t0 = time.perf_counter()
        owl = _owl_model(model)
        with bars("exemplar matching", None) as advance:
            annotate(captures, matched, detector="exemplar", exemplars=seeds, model=owl,
                     options={"statuses": ",".join(seed_statuses)},
                     auto_accept=auto_accept, cache_dir=cache, workers=workers,
                     progress=advance, command=command)
        taken, flagged = _merge_exemplar(detected, matched, annotated, command,
                                         set(final_decisions(log_path)))
        stage("exemplar propagation", annotated, first.rows, t0,
              f"{taken} of {first.needs_review} uncertain rows boxed from the accepted crops"
              f"{' (OWL image-guided)' if owl else ''}; {flagged} accepted boxes the crops "
              "put elsewhere sent to review")

    t0 = time.perf_counter()
    if decider is None:
        applied = apply_decisions(annotated, {}, reviewed, command=command, overwrite=True)
        stage("review", reviewed, applied.rows_out, t0,
              "--yes: the rules' decisions kept, no person", human=True)
    else:
        run = run_review(annotated)
        applied = run.applied
        stage("review", reviewed, applied.rows_out if applied else 0, t0,
              f"{run.session.decided} of {run.session.queue} decided, "
              f"{report.human_seconds:.1f} s in review", human=True)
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
    return report


def _has_boxed(final: dict) -> bool:
    return any(d.box is not None and d.action in ("accept", "choose", "edit")
               for d in final.values())

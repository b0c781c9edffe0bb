"""Annotate: run a detector over a shard set of captures; candidates, a chosen box, a status.

Each row gets its top-K candidates for its object's name, the chosen box with ``model``
provenance, and a status: ``auto`` when the rules accept it (score >= ``auto_accept``, one clear
winner, a sane size, not touching the border) or ``needs_review`` with the reasons. Detections
are cached by (image hash, prompt, backend, model id and revision, detector settings), so a
rerun with another ``auto_accept`` costs no detector call. One task per run of input row groups
(at least 64 rows), run by an engine: a killed run reruns only its unfinished tasks. Human
decisions live in the review's corrections log, never here, so re-annotating cannot overwrite
them.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError
from ovla_data.engines import Stage, StageResult, run_stage
from ovla_data.errors import OvlaError
from ovla_data.records import (
    AnnotatedImage,
    AnnotatedRobotStep,
    Box,
    Candidate,
    CapturedImage,
    Provenance,
)
from ovla_data.shards import ShardReader, check_output, write_atomic


class AnnotateError(OvlaError):
    """An annotate run that cannot start as asked."""


@dataclass(frozen=True)
class DecisionRules:
    """When a detection is accepted without a person.

    ``auto_accept`` is the lowest top score accepted; a second candidate within ``margin`` of
    the top score that overlaps it less than ``distinct_iou`` makes the row ambiguous; a box
    under ``min_area`` or over ``max_area`` of the image (fractions) is implausible; one within
    ``border_px`` pixels of the image edge touches the border.
    """

    auto_accept: float = 0.5
    margin: float = 0.1
    distinct_iou: float = 0.5
    min_area: float = 0.0005
    max_area: float = 0.8
    border_px: float = 1.0

    def __post_init__(self) -> None:
        if not 0 <= self.auto_accept <= 1:
            raise AnnotateError(f"auto-accept must be a score in [0, 1], got {self.auto_accept}")


def decide(candidates: Detections, width: int, height: int, rules: DecisionRules,
           detector_flags: Sequence[str] = ()) -> tuple[np.ndarray | None, str, list[str]]:
    """(chosen pixel xyxy or None, status, reasons) for one row's sorted candidates."""
    from ovla_data.boxes import box_iou, xyxy_area

    if len(candidates) == 0:
        return None, "needs_review", ["no_detection"]
    top = candidates.xyxy[0]
    reasons = [f for f in detector_flags if f]
    if candidates.scores[0] < rules.auto_accept:
        reasons.append("low_score")
    if len(candidates) > 1:
        close = candidates.scores[1:] >= candidates.scores[0] - rules.margin
        distinct = box_iou(top, candidates.xyxy[1:])[0] < rules.distinct_iou
        if (close & distinct).any():
            reasons.append("ambiguous")
    share = float(xyxy_area(top)) / (width * height)
    if not rules.min_area <= share <= rules.max_area:
        reasons.append("implausible_area")
    b = rules.border_px
    if top[0] <= b or top[1] <= b or top[2] >= width - b or top[3] >= height - b:
        if "touches_border" not in reasons:
            reasons.append("touches_border")
    return top, ("needs_review" if reasons else "auto"), sorted(set(reasons))


@dataclass(frozen=True)
class DetectorSpec:
    """A detector to build in each worker: registry name and keyword options (picklable)."""

    name: str
    options: dict[str, Any] = field(default_factory=dict)

    def build(self) -> Detector:
        from ovla_data.detect.registry import make_detector

        return make_detector(self.name, **self.options)


def default_cache_dir() -> Path:
    """``$OVLA_CACHE_DIR`` or ``~/.cache/ovla-data``; detections go in ``detections/``."""
    return Path(os.environ.get("OVLA_CACHE_DIR", Path.home() / ".cache" / "ovla-data"))


class DetectionCache:
    """Detections on disk, one small JSON file per (image, prompt, detector, settings)."""

    def __init__(self, directory: str | Path, detector: Detector) -> None:
        self.directory = Path(directory) / "detections" / detector.name
        identity = {"backend": detector.name, "model_id": detector.model_id,
                    "revision": detector.revision, "settings": detector.settings()}
        self.identity = json.dumps(identity, sort_keys=True, default=str)

    def key(self, image_bytes: bytes, queries: Sequence[str]) -> str:
        digest = hashlib.sha256(self.identity.encode())
        digest.update(hashlib.sha256(image_bytes).digest())
        digest.update(json.dumps(list(queries)).encode())
        return digest.hexdigest()

    def _path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str) -> Detections | None:
        try:
            data = json.loads(self._path(key).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            return None
        return Detections(np.asarray(data["xyxy"]).reshape(-1, 4), data["scores"],
                          data["query_ids"], {"flags": data.get("flags", [])})

    def put(self, key: str, detections: Detections) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps({
            "xyxy": detections.xyxy.tolist(), "scores": detections.scores.tolist(),
            "query_ids": detections.query_ids.tolist(),
            "flags": list(detections.extra.get("flags", [])),
        }))


_WORKER: dict[tuple, Any] = {}


def _worker_detector(spec: DetectorSpec) -> Detector:
    key = ("detector", spec.name, json.dumps(spec.options, sort_keys=True, default=str))
    if key not in _WORKER:
        _WORKER[key] = spec.build()
    return _WORKER[key]


def _worker_reader(path: str) -> ShardReader:
    key = ("reader", path)
    if key not in _WORKER:
        _WORKER[key] = ShardReader(path)
    return _WORKER[key]


def decode_rgb(data: bytes) -> np.ndarray:
    """Encoded image bytes as an H x W x 3 uint8 RGB array (one-line error if unreadable)."""
    import cv2

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise AnnotateError("an image in the shard set cannot be decoded")
    return np.ascontiguousarray(image[:, :, ::-1])


@dataclass(frozen=True)
class AnnotateTask:
    """Consecutive input row groups, as (file index, row group) pairs."""

    groups: tuple[tuple[int, int], ...]


ROWS_PER_TASK = 64


def group_tasks(reader: ShardReader, rows_per_task: int = ROWS_PER_TASK) -> list[AnnotateTask]:
    """Tasks of consecutive row groups holding at least ``rows_per_task`` rows each (small
    input files are merged, so decoding can run ahead of detection within a task)."""
    tasks, current, count = [], [], 0
    for span in reader.row_groups():
        current.append((span.file_index, span.row_group))
        count += span.rows
        if count >= rows_per_task:
            tasks.append(AnnotateTask(tuple(current)))
            current, count = [], 0
    if current:
        tasks.append(AnnotateTask(tuple(current)))
    return tasks


@dataclass(frozen=True)
class AnnotateStage:
    """The per-row-group function of annotate (picklable; one detector per worker)."""

    input_dir: str
    detector: DetectorSpec
    rules: DecisionRules = DecisionRules()
    top_k: int = 5
    threshold: float = 0.1
    batch_size: int = 8
    cache_dir: str | None = None

    def __call__(self, task: AnnotateTask) -> Iterator[AnnotatedImage]:
        from concurrent.futures import ThreadPoolExecutor

        reader = _worker_reader(self.input_dir)
        rows = [row for file_index, group in task.groups
                for row in reader.read_row_group(file_index, group).to_pylist()]
        detector = _worker_detector(self.detector)
        cache = DetectionCache(self.cache_dir, detector) if self.cache_dir else None
        captured = set(CapturedImage.model_fields)
        batches = [[{k: v for k, v in row.items() if k in captured}
                    for row in rows[start:start + self.batch_size]]
                   for start in range(0, len(rows), self.batch_size)]
        if not batches:
            return
        with ThreadPoolExecutor(max_workers=1) as prefetch:
            upcoming = prefetch.submit(self.prepare, cache, batches[0])
            for k, batch in enumerate(batches):
                prepared = upcoming.result()
                if k + 1 < len(batches):
                    upcoming = prefetch.submit(self.prepare, cache, batches[k + 1])
                found = self.complete(detector, cache, prepared)
                for row, detections in zip(batch, found, strict=True):
                    yield self.annotate_row(CapturedImage.model_validate(row), detections,
                                            detector)

    def prepare(self, cache: DetectionCache | None, rows: Sequence[dict]):
        """Cache look-ups and image decoding for one batch (runs ahead in a thread, so the
        next batch decodes while this one is detected)."""
        keys = [cache.key(r["image"]["bytes"], (r["object"],)) if cache else "" for r in rows]
        results = [cache.get(key) if cache else None for key in keys]
        requests = [
            DetectionRequest(decode_rgb(rows[i]["image"]["bytes"]), (rows[i]["object"],),
                             {"sample_id": rows[i]["sample_id"], "truth": rows[i].get("truth")})
            for i, hit in enumerate(results) if hit is None
        ]
        return keys, results, requests

    def complete(self, detector: Detector, cache: DetectionCache | None,
                 prepared) -> list[Detections]:
        """Detect the images the cache did not answer, and remember the answers."""
        keys, results, requests = prepared
        missing = [i for i, hit in enumerate(results) if hit is None]
        if requests:
            answers = detector.detect(requests)
            if len(answers) != len(requests):
                raise DetectorError(f"{detector.name} answered {len(answers)} of "
                                    f"{len(requests)} images")
            for i, answer in zip(missing, answers, strict=True):
                results[i] = answer
                if cache:
                    cache.put(keys[i], answer)
        return results

    def annotate_row(self, row: CapturedImage, found: Detections,
                     detector: Detector) -> AnnotatedImage:
        candidates = found.for_query(0).sorted()
        keep = candidates.scores >= self.threshold
        candidates = Detections(candidates.xyxy[keep][: self.top_k],
                                candidates.scores[keep][: self.top_k],
                                candidates.query_ids[keep][: self.top_k], found.extra)
        box, status, reasons = decide(candidates, row.width, row.height, self.rules,
                                      found.extra.get("flags", ()))
        provenance = None
        if box is not None:
            provenance = Provenance(
                source="model", detector=detector.name, model_id=detector.model_id,
                revision=detector.revision, prompt=row.object,
                score=float(candidates.scores[0]), threshold=self.threshold,
                auto_accept=self.rules.auto_accept)
        return AnnotatedImage(
            **row.model_dump(),
            candidates=[Candidate(box=Box.from_xyxy(b), score=float(s), query=row.object)
                        for b, s in zip(candidates.xyxy, candidates.scores, strict=True)],
            box=Box.from_xyxy(box) if box is not None else None,
            provenance=provenance,
            status=status,
            reasons=reasons,
        )


def choose_detector(name: str, model: str | None, exemplars: str | Path | None = None) -> str:
    """Resolve ``auto``: dinox with a token; exemplar matching when reviewed crops are given
    (OWL image-guided with a local ``model``); a local transformers model; else border."""
    if name != "auto":
        return name
    if os.environ.get("DDS_CLOUDAPI_TOKEN"):
        return "dinox"
    if exemplars is not None:
        return "exemplar"
    if model and Path(model).is_dir():
        return "transformers"
    return "border"


@dataclass
class AnnotateSummary:
    detector: str
    rows: int
    auto: int
    needs_review: int
    reasons: dict[str, int]
    result: StageResult


def annotate(
    captures: str | Path,
    out: str | Path,
    *,
    detector: str = "auto",
    model: str | None = None,
    options: dict[str, Any] | None = None,
    exemplars: str | Path | None = None,
    threshold: float = 0.1,
    top_k: int = 5,
    auto_accept: float = 0.5,
    batch_size: int = 8,
    rows_per_task: int = ROWS_PER_TASK,
    camera: str | None = None,
    check_camera: str | None = None,
    keyframes: str = "every:10",
    interpolate: bool = True,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    workers: int | None = None,
    engine: Any = None,
    overwrite: bool = False,
    command: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> AnnotateSummary:
    """Annotate the shard set ``captures`` into ``out``.

    Image captures give AnnotatedImage rows; robot steps give AnnotatedRobotStep rows, boxed in
    ``camera`` (default: the set's annotated camera) on ``keyframes`` (``every:K`` or
    ``first``) and propagated between them (see ``ovla_data.annotate_robot``); with
    ``check_camera``, each keyframe is also detected in that camera and flagged
    ``camera_disagreement`` when the two views disagree (``ovla_data.cross_view``).

    Rerunning the same command after a crash finishes only the unfinished tasks (runs of at
    least ``rows_per_task`` rows) and gives the same output as an uninterrupted run.
    """
    if top_k < 1 or batch_size < 1 or rows_per_task < 1:
        raise AnnotateError("top-k, batch size and rows per task must be at least 1")
    reader = ShardReader(captures)
    if reader.kind not in ("image", "robot_step"):
        raise AnnotateError(f"{captures} holds {reader.kind} rows; annotate reads image "
                            "captures or robot steps")
    check_output(out, overwrite=overwrite)
    name = choose_detector(detector, model, exemplars)
    opts = dict(options or {})
    if model:
        opts.setdefault("model", model)
    if exemplars is not None:
        opts.setdefault("exemplars", str(Path(exemplars).resolve()))
    if name in ("transformers", "dinox") or (name == "exemplar" and model):
        opts.setdefault("threshold", threshold)
    spec = DetectorSpec(name, opts)
    _worker_detector(spec)  # fail fast on a bad model, token or option; reused in-process
    rules = DecisionRules(auto_accept=auto_accept)
    cache = str(cache_dir or default_cache_dir()) if use_cache else None
    source = str(Path(captures).resolve())
    info = {"detector": name, "detector_options": {k: str(v) for k, v in opts.items()},
            "threshold": threshold, "top_k": top_k, "rules": asdict(rules)}
    if check_camera is not None and reader.kind != "robot_step":
        raise AnnotateError("--check-camera applies to robot steps; "
                            f"{captures} holds image captures")
    if reader.kind == "robot_step":
        from ovla_data.annotate_robot import KeyframePolicy, RobotAnnotateStage, episode_tasks

        policy = KeyframePolicy.parse(keyframes)
        camera = camera or reader.manifest.info.get("annotated_camera")
        cameras = reader.manifest.info.get("cameras")
        if check_camera is not None and cameras and (
                check_camera not in cameras or check_camera == camera):
            raise AnnotateError(f"--check-camera {check_camera!r} must be another of this "
                                f"set's cameras {cameras} (annotated: {camera!r})")
        stage_fn: Any = RobotAnnotateStage(source, spec, camera, policy, rules, top_k,
                                           threshold, interpolate, cache, check_camera)
        stage = Stage(episode_tasks(reader), stage_fn, AnnotatedRobotStep)
        info.update({key: reader.manifest.info[key] for key in ("cameras", "fps", "task")
                     if key in reader.manifest.info})
        info.update({"annotated_camera": camera, "check_camera": check_camera,
                     "keyframes": keyframes,
                     "propagation": "interpolate" if interpolate else "carry"})
    else:
        stage_fn = AnnotateStage(source, spec, rules, top_k, threshold, batch_size, cache)
        stage = Stage(group_tasks(reader, rows_per_task), stage_fn, AnnotatedImage)
    run_key = hashlib.sha256(json.dumps(
        [reader.manifest_sha256(), spec.name, spec.options, asdict(rules), top_k, threshold,
         camera, check_camera, keyframes, interpolate], sort_keys=True,
        default=str).encode()).hexdigest()
    result = run_stage(stage, out, engine=engine, workers=workers,
                       overwrite=overwrite, run_key=run_key,
                       parents=[reader.as_parent()], command=command, info=info,
                       progress=progress)
    counts: dict[str, int] = {}
    statuses = {"auto": 0, "needs_review": 0}
    for row in ShardReader(out).iter_rows(columns=["status", "reasons"]):
        statuses[row["status"]] = statuses.get(row["status"], 0) + 1
        for reason in row["reasons"]:
            counts[reason] = counts.get(reason, 0) + 1
    return AnnotateSummary(name, result.rows, statuses["auto"], statuses["needs_review"],
                           dict(sorted(counts.items())), result)


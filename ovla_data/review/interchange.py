"""Batch review without the loop: export the queue as COCO or CSV, import the fixed file back.

``export_queue`` writes the queue's images (as stored, named ``<sample_id>.<ext>``) into
``<FILE stem>-images/`` beside FILE and one box per image: the decided box where the log has
one, else the model's. Fix the boxes in CVAT, Label Studio, FiftyOne or a spreadsheet, then
``import_file`` turns the file into decisions in the corrections log:

- a box equal to the model's (within ``tolerance`` pixels) is ``accept``, one equal to another
  candidate ``choose``, any other box ``edit`` (clipped to the image);
- no box where the model had one is ``not_visible``; no box where it had none says nothing;
- an explicit action (CSV column ``action``, COCO image field ``ovla_action``: accept, edit,
  reject, not_visible, skip) wins; importing a file says you reviewed every image in it,
  so delete the rows you did not look at, or set their action to ``skip``.

A decision equal to the one already in force is not logged again, so importing twice is a
no-op. Images are matched by ``ovla_sample_id`` (COCO) or ``sample_id`` (CSV), or else by the
image file's stem, which tools keep.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ovla_data.records import Box
from ovla_data.review.errors import ReviewError
from ovla_data.review.log import CorrectionsLog, same_box
from ovla_data.review.queue import QueueItem, load_sample
from ovla_data.shards import ShardReader, write_atomic

FORMATS = ("coco", "csv")
CSV_COLUMNS = ["sample_id", "object", "source", "camera", "width", "height", "image",
               "x1", "y1", "x2", "y2", "score", "status", "reasons", "action"]
IMPORT_ACTIONS = {"": "", "accept": "accept", "edit": "edit", "reject": "reject",
                  "not_visible": "not_visible", "not-visible": "not_visible", "skip": "skip"}


@dataclass
class ExportSummary:
    path: Path
    images_dir: Path | None
    rows: int


def _extension(data: bytes) -> str:
    return ".png" if data[:8] == b"\x89PNG\r\n\x1a\n" else ".jpg"


def export_queue(reader: ShardReader, queue: Sequence[QueueItem], path: str | Path,
                 fmt: str, *, final: dict | None = None, images: bool = True) -> ExportSummary:
    """Write the queue as COCO JSON or CSV at ``path`` (and its images beside it)."""
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise ReviewError(f"unknown export format {fmt!r}: use coco or csv")
    path = Path(path)
    if path.is_dir():
        raise ReviewError(f"{path} is a directory; --export wants a file path")
    final = final or {}
    path.parent.mkdir(parents=True, exist_ok=True)
    images_dir = path.with_name(f"{path.stem}-images") if images else None
    if images_dir is not None:
        images_dir.mkdir(exist_ok=True)
    rows = []
    for position in range(len(queue)):
        sample = load_sample(reader, queue, position)
        view = next(v for v in sample.views if v.name == sample.annotated)
        name = None
        if images_dir is not None:
            file = images_dir / f"{sample.sample_id}{_extension(view.data)}"
            file.write_bytes(view.data)
            name = f"{images_dir.name}/{file.name}"
        decision = final.get(sample.sample_id)
        box = decision.box if decision is not None else sample.model_box
        score = next((c.score for c in sample.candidates if same_box(c.box, box)), None)
        rows.append({"sample": sample, "file_name": name or f"{sample.sample_id}.jpg",
                     "box": box, "score": score,
                     "status": sample.item.status if decision is None else decision.action})
    if fmt == "coco":
        write_atomic(path, json.dumps(_coco(rows), indent=1) + "\n")
    else:
        write_atomic(path, _csv(rows))
    return ExportSummary(path, images_dir, len(rows))


def _coco(rows: list[dict]) -> dict:
    objects = sorted({r["sample"].item.object or "" for r in rows})
    categories = {name: k for k, name in enumerate(objects, start=1)}
    images, annotations = [], []
    for k, row in enumerate(rows, start=1):
        sample, box = row["sample"], row["box"]
        images.append({
            "id": k, "file_name": row["file_name"], "width": sample.width,
            "height": sample.height, "ovla_sample_id": sample.sample_id,
            "ovla_object": sample.item.object, "ovla_status": row["status"],
            "ovla_reasons": list(sample.item.reasons)})
        if box is not None:
            w, h = box.x2 - box.x1, box.y2 - box.y1
            entry = {"id": len(annotations) + 1, "image_id": k,
                     "category_id": categories[sample.item.object or ""],
                     "bbox": [box.x1, box.y1, w, h], "area": w * h, "iscrowd": 0}
            if row["score"] is not None:
                entry["score"] = row["score"]
            annotations.append(entry)
    return {"info": {"description": "ovla-data review queue"}, "images": images,
            "annotations": annotations,
            "categories": [{"id": i, "name": n, "supercategory": "object"}
                           for n, i in categories.items()]}


def _csv(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        sample, box = row["sample"], row["box"]
        xyxy = box.xyxy() if box is not None else ("", "", "", "")
        writer.writerow({
            "sample_id": sample.sample_id, "object": sample.item.object,
            "source": sample.item.source, "camera": sample.annotated if sample.is_robot
            else (sample.item.camera or ""), "width": sample.width, "height": sample.height,
            "image": row["file_name"], "x1": xyxy[0], "y1": xyxy[1], "x2": xyxy[2],
            "y2": xyxy[3], "score": "" if row["score"] is None else f"{row['score']:.4f}",
            "status": row["status"], "reasons": ";".join(sample.item.reasons), "action": ""})
    return buffer.getvalue()


# ---- import ----------------------------------------------------------------------------


@dataclass
class ImportSummary:
    """Decisions logged by action; ``unchanged`` were already in force, ``silent`` said
    nothing (no box before or after, or ``skip``); ``unknown`` ids are not in the set."""

    logged: dict[str, int] = field(default_factory=dict)
    unchanged: int = 0
    silent: int = 0
    unknown: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return sum(self.logged.values())


@dataclass(frozen=True)
class _Entry:
    """One image of an imported file: its id, the box (None: no box), an explicit action."""

    sample_id: str
    box: tuple[float, float, float, float] | None
    action: str
    where: str


def _read_coco(path: Path) -> list[_Entry]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        images = data["images"]
        annotations = data.get("annotations", [])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as err:
        raise ReviewError(f"{path} is not a COCO file ({err})") from None
    boxes: dict = {}
    for ann in annotations:
        boxes.setdefault(ann.get("image_id"), []).append(ann)
    entries = []
    for image in images:
        sample_id = image.get("ovla_sample_id") or Path(str(image.get("file_name", ""))).stem
        anns = boxes.get(image.get("id"), [])
        where = f"{path.name} image {image.get('id')}"
        if len(anns) > 1:
            entries.append(_Entry(sample_id, None, "many", where))
            continue
        box = None
        if anns:
            try:
                x, y, w, h = (float(v) for v in anns[0]["bbox"])
            except (KeyError, TypeError, ValueError):
                entries.append(_Entry(sample_id, None, "bad", where))
                continue
            box = (x, y, x + w, y + h)
        entries.append(_Entry(sample_id, box, str(image.get("ovla_action") or ""), where))
    return entries


def _read_csv(path: Path) -> list[_Entry]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as err:
        raise ReviewError(f"{path} is not a UTF-8 CSV file ({err})") from None
    reader = csv.DictReader(io.StringIO(text))
    if not reader.fieldnames or "sample_id" not in reader.fieldnames:
        raise ReviewError(f"{path} has no sample_id column: export it with --export csv FILE")
    entries = []
    for number, row in enumerate(reader, start=2):
        where = f"{path.name} line {number}"
        sample_id = (row.get("sample_id") or "").strip() or Path(row.get("image") or "").stem
        values = [(row.get(k) or "").strip() for k in ("x1", "y1", "x2", "y2")]
        box = None
        if any(values):
            try:
                x1, y1, x2, y2 = (float(v) for v in values)
            except ValueError:
                entries.append(_Entry(sample_id, None, "bad", where))
                continue
            box = (x1, y1, x2, y2)
        entries.append(_Entry(sample_id, box, (row.get("action") or "").strip(), where))
    return entries


def read_interchange(path: str | Path) -> list[_Entry]:
    path = Path(path)
    if not path.is_file():
        raise ReviewError(f"--import {path}: no such file")
    if path.suffix.lower() == ".json":
        return _read_coco(path)
    if path.suffix.lower() in (".csv", ".tsv", ".txt"):
        return _read_csv(path)
    raise ReviewError(f"{path}: import reads COCO (.json) or CSV (.csv) files")


def _targets(reader: ShardReader) -> dict[str, tuple[Box | None, list, int, int]]:
    """Model box, candidates, width and height of every row, by sample id (no images)."""
    robot = "annotated_camera" in reader.schema.names
    columns = ["sample_id", "box", "candidates"]
    columns += ["cameras", "annotated_camera", "widths", "heights"] if robot else [
        "width", "height"]
    out = {}
    for row in reader.iter_rows(columns=columns):
        if robot:
            i = row["cameras"].index(row["annotated_camera"]) if row["annotated_camera"] \
                in (row["cameras"] or []) else 0
            width, height = row["widths"][i], row["heights"][i]
        else:
            width, height = row["width"], row["height"]
        box = Box.model_validate(row["box"]) if row["box"] else None
        cands = [Box.model_validate(c["box"]) for c in row["candidates"] or []]
        out[row["sample_id"]] = (box, cands, width, height)
    return out


def _close(a: Box | None, b: Box | None, tolerance: float) -> bool:
    return a is not None and b is not None and same_box(a, b, tolerance)


def import_file(reader: ShardReader, path: str | Path, log: CorrectionsLog, *,
                tolerance: float = 0.5) -> ImportSummary:
    """Log the decisions a fixed COCO or CSV file states (see the module's rules)."""
    from ovla_data.boxes import clip_xyxy, xyxy_problems

    entries = read_interchange(path)
    targets = _targets(reader)
    summary = ImportSummary()
    for entry in entries:
        if entry.sample_id not in targets:
            summary.unknown += 1
            continue
        if entry.action in ("many", "bad"):
            what = "several boxes (one is expected)" if entry.action == "many" else \
                "an unreadable box"
            summary.problems.append(f"{entry.where}: {what}; skipped")
            continue
        action = IMPORT_ACTIONS.get(entry.action.lower().replace(" ", "_"))
        if action is None:
            summary.problems.append(f"{entry.where}: unknown action {entry.action!r}; skipped")
            continue
        model_box, candidates, width, height = targets[entry.sample_id]
        box = None
        if entry.box is not None:
            clipped = clip_xyxy(list(entry.box), width, height)
            problem = xyxy_problems(clipped, width, height)[0]
            if problem is not None:
                summary.problems.append(f"{entry.where}: box {list(entry.box)}: {problem}; "
                                        "skipped")
                continue
            box = Box.from_xyxy(clipped)
        kind, candidate = None, None
        if action == "skip":
            pass
        elif action in ("reject", "not_visible"):
            kind, box = action, None
        elif action == "accept" and box is None:
            if model_box is None:
                summary.problems.append(f"{entry.where}: accept without a box, and the model "
                                        "has none; skipped")
                continue
            kind, box = "accept", model_box
        elif box is not None:
            if action != "edit" and _close(box, model_box, tolerance):
                kind, box = "accept", model_box
            else:
                match = next((k for k, c in enumerate(candidates)
                              if _close(box, c, tolerance)), None)
                if match is not None and action != "edit":
                    kind, candidate, box = "choose", match, candidates[match]
                else:
                    kind = "edit"
        elif action == "edit":
            summary.problems.append(f"{entry.where}: edit without a box; skipped")
            continue
        elif model_box is not None:
            kind = "not_visible"
        if kind is None:
            summary.silent += 1
            continue
        current = log.final.get(entry.sample_id)
        if current is not None and current.action == kind and same_box(current.box, box):
            summary.unchanged += 1
            continue
        log.record(entry.sample_id, kind, box=box, candidate=candidate, replaced=model_box,
                   reason="imported" if kind == "reject" else None)
        summary.logged[kind] = summary.logged.get(kind, 0) + 1
    return summary

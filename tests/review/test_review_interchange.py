import csv
import json

import pytest

from ovla_data.records import Box
from ovla_data.review.apply import apply_decisions
from ovla_data.review.errors import ReviewError
from ovla_data.review.interchange import export_queue, import_file
from ovla_data.review.log import CorrectionsLog, final_decisions, read_decisions
from ovla_data.review.queue import QueueSpec, build_queue
from ovla_data.shards import ShardReader

from review_rows import SECOND, TOP, standard_rows


def _export(annotated, path, fmt, spec=QueueSpec(mode="all")):
    reader = ShardReader(annotated)
    return reader, export_queue(reader, build_queue(reader, spec), path, fmt)


def _import(reader, path, log_path):
    with CorrectionsLog(log_path, reviewer="ana") as log:
        return import_file(reader, path, log)


def test_coco_round_trip(annotated, tmp_path):
    rows = {r.sample_id: r for r in standard_rows()}
    reader, done = _export(annotated, tmp_path / "queue.json", "coco")
    data = json.loads((tmp_path / "queue.json").read_text())
    assert done.rows == 6 and len(data["images"]) == 6 and len(data["annotations"]) == 5
    assert {c["name"] for c in data["categories"]} == {"apple", "pear"}
    image = data["images"][0]
    assert (tmp_path / image["file_name"]).read_bytes()[:2] == b"\xff\xd8"
    assert image["file_name"] == f"queue-images/{image['ovla_sample_id']}.jpg"
    first = data["annotations"][0]
    assert first["bbox"] == [TOP.x1, TOP.y1, TOP.x2 - TOP.x1, TOP.y2 - TOP.y1]
    # what a person does in CVAT: move one box, delete one, pick the other candidate, add one
    by_image = {a["image_id"]: a for a in data["annotations"]}
    ids = {im["id"]: im["ovla_sample_id"] for im in data["images"]}
    moved, deleted, chosen, kept, rejected = list(by_image)[:5]
    by_image[moved]["bbox"] = [10, 10, 30, 20]
    by_image[chosen]["bbox"] = [SECOND.x1, SECOND.y1, 16.2, 16]  # within 0.5 px
    drawn = next(im for im in data["images"] if im["id"] not in by_image)
    data["annotations"] = [a for a in data["annotations"] if a["image_id"] != deleted]
    data["annotations"].append({"id": 99, "image_id": drawn["id"], "category_id": 1,
                                "bbox": [1, 2, 20, 20], "area": 400, "iscrowd": 0})
    next(im for im in data["images"] if im["id"] == rejected)["ovla_action"] = "reject"
    for im in data["images"]:  # CVAT drops unknown fields: ids come from the file names
        im.pop("ovla_sample_id")
    (tmp_path / "fixed.json").write_text(json.dumps(data))
    summary = _import(reader, tmp_path / "fixed.json", tmp_path / "r.jsonl")
    assert summary.logged == {"edit": 2, "not_visible": 1, "choose": 1, "accept": 1,
                              "reject": 1}
    final = final_decisions(tmp_path / "r.jsonl")
    assert final[ids[moved]].box == Box(x1=10, y1=10, x2=40, y2=30)
    assert final[ids[chosen]].box == SECOND and final[ids[chosen]].candidate == 1
    assert final[ids[kept]].action == "accept" and final[ids[kept]].box == TOP
    assert final[ids[deleted]].action == "not_visible"
    assert final[ids[drawn["id"]]].box == Box(x1=1, y1=2, x2=21, y2=22)
    assert final[ids[rejected]].action == "reject"
    assert final[ids[moved]].replaced == rows[ids[moved]].box
    again = _import(reader, tmp_path / "fixed.json", tmp_path / "r.jsonl")
    assert again.total == 0 and again.unchanged == 6, "importing twice logged again"
    apply_decisions(annotated, tmp_path / "r.jsonl", tmp_path / "reviewed")
    reviewed = {r.sample_id: r for r in ShardReader(tmp_path / "reviewed").iter_records()}
    assert reviewed[ids[moved]].box == Box(x1=10, y1=10, x2=40, y2=30)
    assert reviewed[ids[moved]].provenance.source == "human"


def test_csv_round_trip_with_explicit_actions(annotated, tmp_path):
    reader, done = _export(annotated, tmp_path / "queue.csv", "csv", QueueSpec())
    with open(tmp_path / "queue.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert done.rows == 4 and [r["status"] for r in rows] == ["needs_review"] * 4
    assert rows[0]["x1"] == "" and rows[1]["x1"] == "16.0" and rows[1]["score"] == "0.2000"
    rows[0].update(x1="5", y1="5", x2="70", y2="30")   # past the edge: clipped to 64
    rows[1]["action"] = "not-visible"
    rows[2]["action"] = "skip"
    rows[3].update(x1="16.3")                           # within 0.5 px: accept
    rows.append({**rows[3], "sample_id": "not-in-the-set"})
    with open(tmp_path / "fixed.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    summary = _import(reader, tmp_path / "fixed.csv", tmp_path / "r.jsonl")
    assert summary.logged == {"edit": 1, "not_visible": 1, "accept": 1}
    assert summary.silent == 1 and summary.unknown == 1
    decisions = read_decisions(tmp_path / "r.jsonl")
    assert decisions[0].box == Box(x1=5, y1=5, x2=64, y2=30)
    assert decisions[2].box == TOP


@pytest.mark.parametrize(("name", "text", "message"), [
    ("bad.json", "{not json", "is not a COCO file"),
    ("bad.csv", "object,x1\napple,1\n", "has no sample_id column"),
    ("bad.xml", "<x/>", "reads COCO"),
])
def test_unreadable_files_are_one_line_errors(annotated, tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(ReviewError, match=message):
        _import(ShardReader(annotated), tmp_path / name, tmp_path / "r.jsonl")


def test_bad_boxes_are_reported_and_skipped(annotated, tmp_path):
    reader, _ = _export(annotated, tmp_path / "q.csv", "csv", QueueSpec())
    text = (tmp_path / "q.csv").read_text().splitlines()
    header, first = text[0], text[1].split(",")
    first[7:11] = ["30", "10", "10", "20"]
    (tmp_path / "f.csv").write_text(header + "\n" + ",".join(first) + "\n")
    summary = _import(reader, tmp_path / "f.csv", tmp_path / "r.jsonl")
    assert summary.total == 0 and "x1 > x2" in summary.problems[0]
    with pytest.raises(ReviewError, match="unknown export format"):
        _export(annotated, tmp_path / "q.xml", "xml")

"""COCO export, checked as pycocotools' ``COCO.createIndex`` and loaders read it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ovla_data.export import export
from ovla_data.shards import ShardReader

from mix_factories import make_mixed


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("coco")
    mixed = make_mixed(root, length=70)
    out = root / "out"
    export(mixed, "coco", out)
    return mixed, out


def test_the_index_builds_as_pycocotools_builds_it(exported) -> None:
    mixed, out = exported
    data = json.loads((out / "annotations.json").read_text())
    assert {"images", "annotations", "categories"} <= set(data)
    images = {img["id"]: img for img in data["images"]}
    categories = {cat["id"]: cat for cat in data["categories"]}
    assert len(images) == len(data["images"]) and len(categories) == len(data["categories"])
    assert sorted(c["name"] for c in data["categories"]) == ["apple", "brown toy cat"]
    ids = [a["id"] for a in data["annotations"]]
    assert len(set(ids)) == len(ids)
    for ann in data["annotations"]:
        image = images[ann["image_id"]]
        assert ann["category_id"] in categories and ann["iscrowd"] == 0
        x, y, w, h = ann["bbox"]
        assert w > 0 and h > 0 and x >= 0 and y >= 0
        assert x + w <= image["width"] + 1e-6 and y + h <= image["height"] + 1e-6
        assert ann["area"] == pytest.approx(w * h)
    for image in data["images"]:
        assert (out / image["file_name"]).is_file()
        assert isinstance(image["width"], int) and isinstance(image["height"], int)
    distinct = {(r["source"], r["source_sample_id"])
                for r in ShardReader(mixed).iter_rows(["source", "source_sample_id"])}
    assert len(data["images"]) == len(distinct)  # repeats are written once


def test_boxes_are_the_canonical_pixel_boxes(exported) -> None:
    mixed, out = exported
    data = json.loads((out / "annotations.json").read_text())
    rows = {r["box"]["x1"]: r for r in ShardReader(mixed).iter_rows(["kind", "box"])
            if r["kind"] == "image"}
    for ann in data["annotations"]:
        x, y, w, h = ann["bbox"]
        if x in rows:
            box = rows[x]["box"]
            assert [x, y, x + w, y + h] == pytest.approx(
                [box["x1"], box["y1"], box["x2"], box["y2"]])

"""COCO detection JSON: every distinct image of a mixed set, its target box, one category per
object, for tools that read COCO (pycocotools, detectron2, mmdetection, FiftyOne).

``OUT/annotations.json`` holds ``images`` (``id``, ``file_name`` relative to ``OUT``,
``width``, ``height``), ``annotations`` (``id``, ``image_id``, ``category_id``, ``bbox`` as COCO's
``[x, y, width, height]`` in pixels, ``area``, ``iscrowd`` 0) and ``categories`` (``id``,
``name``, ``supercategory`` "object"). An image-text pair gives its image; a robot step gives its
annotated camera's image, with no annotation where the target is not visible (a negative).
Rows repeated by the mixture are written once. The lists are streamed to temporary files and
joined at the end, so memory does not grow with the set.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ovla_data.export.common import (
    ExportSummary,
    ImageFiles,
    finish_export,
    iter_samples,
    open_mixed,
    prepare_export_dir,
)


def export(directory: str | Path, out: str | Path, *, overwrite: bool = False,
           progress=None) -> ExportSummary:
    reader = open_mixed(directory)
    out = prepare_export_dir(out, overwrite=overwrite)
    summary = ExportSummary(format="coco", out=str(out), source=str(directory))
    images = ImageFiles(out)
    categories: dict[str, int] = {}
    seen: set[tuple[str, str]] = set()
    parts = {name: out / f".{name}.part" for name in ("images", "annotations")}
    files = {name: open(path, "w", encoding="utf-8")  # noqa: SIM115
             for name, path in parts.items()}
    counts = {"images": 0, "annotations": 0}

    def put(name: str, item: dict) -> None:
        files[name].write(("" if counts[name] == 0 else ",\n") + json.dumps(item))
        counts[name] += 1

    try:
        for sample in iter_samples(reader):
            summary.rows_read += 1
            key = (sample["source"], sample["source_sample_id"])
            if key in seen:
                summary.skip("repeated rows")
                continue
            seen.add(key)
            if sample["kind"] == "image":
                camera = 0
            elif sample["box_camera"] in sample["cameras"]:
                camera = sample["cameras"].index(sample["box_camera"])
            else:
                camera = len(sample["cameras"]) - 1
            image_id = counts["images"] + 1
            put("images", {"id": image_id, "file_name": images.path(sample, camera),
                           "width": sample["widths"][camera],
                           "height": sample["heights"][camera]})
            box = sample["box"]
            if box is not None and sample["object"] is not None:
                category = categories.setdefault(sample["object"], len(categories) + 1)
                w, h = box["x2"] - box["x1"], box["y2"] - box["y1"]
                put("annotations", {"id": counts["annotations"] + 1, "image_id": image_id,
                                    "category_id": category,
                                    "bbox": [box["x1"], box["y1"], w, h], "area": w * h,
                                    "iscrowd": 0})
            if progress is not None:
                progress(1)
    finally:
        for f in files.values():
            f.close()
    tmp = out / ".annotations.json.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write('{"info": ' + json.dumps({"description": f"ovla-data export of {directory}",
                                          "version": "1.0"}))
        for name in ("images", "annotations"):
            f.write(f', "{name}": [\n')
            with open(parts[name], encoding="utf-8") as part:
                while block := part.read(1 << 20):
                    f.write(block)
            f.write("\n]")
            os.unlink(parts[name])
        f.write(', "categories": ' + json.dumps(
            [{"id": i, "name": n, "supercategory": "object"} for n, i in categories.items()]))
        f.write("}\n")
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(out / "annotations.json")
    summary.samples = counts["annotations"]
    summary.images = len(images)
    summary.files = ["annotations.json"]
    negatives = counts["images"] - counts["annotations"]
    if negatives:
        summary.notes.append(f"{negatives} images have no annotation (target not visible)")
    return finish_export(summary, reader)

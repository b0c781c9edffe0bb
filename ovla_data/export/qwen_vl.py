"""Qwen-VL finetune (``qwen-vl-finetune``) / LLaVA style: ``image`` + ``conversations``.

Writes ``OUT/annotations.json`` (or ``.jsonl`` with ``jsonl=True``) and the images under
``OUT/images/``: each record is ``{"image": "images/...jpg", "conversations": [{"from":
"human", "value": "<image>\\n<question>"}, {"from": "gpt", "value": "<answer>"}]}`` with image
paths relative to ``OUT``, so the finetune's dataset entry is ``{"annotation_path":
"OUT/annotations.json", "data_path": "OUT"}``. One ``<image>`` tag per image. Rows keep the
mixture's order and repeats (the finetune shuffles its list itself); robot steps whose target
is not visible are skipped (counted); robot steps carry the annotated camera's image only, the
one their box is on.
"""

from __future__ import annotations

from pathlib import Path

from ovla_data.export.common import (
    ExportSummary,
    ImageFiles,
    JsonListWriter,
    finish_export,
    iter_samples,
    open_mixed,
    prepare_export_dir,
    text_pair,
)

IMAGE_TAG = "<image>"


def llava_record(sample: dict, prompt: str, response: str, image: str) -> dict:
    """One LLaVA-style record (``id``, ``image``, ``conversations``)."""
    return {
        "id": sample["sample_id"],
        "image": image,
        "conversations": [{"from": "human", "value": f"{IMAGE_TAG}\n{prompt}"},
                          {"from": "gpt", "value": response}],
    }


def export(directory: str | Path, out: str | Path, *, overwrite: bool = False,
           jsonl: bool = False, progress=None) -> ExportSummary:
    reader = open_mixed(directory)
    out = prepare_export_dir(out, overwrite=overwrite)
    summary = ExportSummary(format="qwen-vl", out=str(out), source=str(directory))
    images = ImageFiles(out)
    file_name = "annotations.jsonl" if jsonl else "annotations.json"
    with JsonListWriter(out / file_name, lines=jsonl) as writer:
        for sample in iter_samples(reader):
            summary.rows_read += 1
            if progress is not None:
                progress(1)
            pair = text_pair(sample)
            if pair is None:
                summary.skip("robot step without a visible target")
                continue
            prompt, response, camera = pair
            writer.write(llava_record(sample, prompt, response, images.path(sample, camera)))
        summary.samples = writer.count
    summary.images = len(images)
    summary.files = [file_name]
    summary.notes.append(f'dataset entry: {{"annotation_path": "{out / file_name}", '
                         f'"data_path": "{out}"}}')
    return finish_export(summary, reader,
                         dataset_entry={"annotation_path": str(out / file_name),
                                        "data_path": str(out)})

"""LLaMA-Factory: ShareGPT-style ``messages`` + ``images`` and its ``dataset_info.json`` entry.

Writes ``OUT/<name>.json`` (a JSON list), the images under ``OUT/images/`` and
``OUT/dataset_info.json`` with the entry that names them (``formatting: sharegpt``, the
``messages``/``images`` columns and the ``role``/``content`` tags), so ``dataset_dir: OUT`` and
``dataset: <name>`` train on it. Each user message holds one ``<image>`` tag per image, as
LLaMA-Factory's multimodal plugins require, then the question (image-text rows) or the
instruction (robot steps, with the annotated camera's image and the reasoning as the answer).
Rows keep the mixture's order and repeats; robot steps whose target is not visible have no text
to learn and are skipped (counted). Image paths are relative to ``OUT``, LLaMA-Factory's
``media_dir`` default.
"""

from __future__ import annotations

import json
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
from ovla_data.shards import write_atomic

IMAGE_TAG = "<image>"
DATASET_INFO = "dataset_info.json"


def dataset_info_entry(file_name: str) -> dict:
    """The ``dataset_info.json`` entry of an exported file."""
    return {
        "file_name": file_name,
        "formatting": "sharegpt",
        "columns": {"messages": "messages", "images": "images"},
        "tags": {"role_tag": "role", "content_tag": "content", "user_tag": "user",
                 "assistant_tag": "assistant"},
    }


def export(directory: str | Path, out: str | Path, *, overwrite: bool = False,
           name: str = "ovla_mix", progress=None) -> ExportSummary:
    reader = open_mixed(directory)
    out = prepare_export_dir(out, overwrite=overwrite)
    summary = ExportSummary(format="llamafactory", out=str(out), source=str(directory))
    images = ImageFiles(out)
    file_name = f"{name}.json"
    with JsonListWriter(out / file_name) as writer:
        for sample in iter_samples(reader):
            summary.rows_read += 1
            if progress is not None:
                progress(1)
            pair = text_pair(sample)
            if pair is None:
                summary.skip("robot step without a visible target")
                continue
            prompt, response, camera = pair
            writer.write({
                "messages": [{"role": "user", "content": IMAGE_TAG + prompt},
                             {"role": "assistant", "content": response}],
                "images": [images.path(sample, camera)],
            })
        summary.samples = writer.count
    write_atomic(out / DATASET_INFO,
                 json.dumps({name: dataset_info_entry(file_name)}, indent=2) + "\n")
    summary.images = len(images)
    summary.files = [file_name, DATASET_INFO]
    summary.notes.append(f"train with dataset_dir: {out} and dataset: {name}")
    return finish_export(summary, reader)

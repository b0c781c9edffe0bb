"""Qwen-VL finetune / LLaVA export, checked as qwen-vl-finetune's LazySupervisedDataset reads it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from ovla_data.export import export

from mix_factories import make_mixed


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    return make_mixed(tmp_path_factory.mktemp("qwen"))


def read_annotations(path: Path) -> list[dict]:
    """As the finetune reads them: JSON lines by the file's suffix, else one JSON list."""
    if path.suffix == ".jsonl":
        with open(path) as f:
            return [json.loads(line) for line in f]
    return json.loads(path.read_text())


@pytest.mark.parametrize("jsonl", [False, True])
def test_records_pass_the_finetunes_checks(mixed, tmp_path: Path, jsonl) -> None:
    out = tmp_path / "out"
    summary = export(mixed, "qwen-vl", out, jsonl=jsonl)
    entry = json.loads((out / "export.json").read_text())["dataset_entry"]
    assert entry == {"annotation_path": str(out / summary.files[0]), "data_path": str(out)}
    records = read_annotations(Path(entry["annotation_path"]))
    assert len(records) == summary.samples > 0
    from PIL import Image

    for record in records:
        conversations = record["conversations"]
        assert conversations[0]["from"] == "human"
        for turn, message in enumerate(conversations):
            assert message["from"] == ("human", "gpt")[turn % 2]
            assert isinstance(message["value"], str) and message["value"]
        files = record["image"] if isinstance(record["image"], list) else [record["image"]]
        tags = sum(m["value"].count("<image>") for m in conversations if m["from"] == "human")
        assert tags == len(files)  # one grid_thw per <image>, in order
        assert conversations[0]["value"].startswith("<image>\n")
        for file in files:  # joined with data_path, opened with PIL and converted to RGB
            with Image.open(os.path.join(entry["data_path"], file)) as image:
                assert image.convert("RGB").size[0] > 0
    answers = [r["conversations"][1]["value"] for r in records]
    assert all("<|box_start|>" in a for a in answers)

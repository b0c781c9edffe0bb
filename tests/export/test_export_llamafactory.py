"""LLaMA-Factory export, checked as LLaMA-Factory's sharegpt converter and mm plugin check it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ovla_data.export import export
from ovla_data.export.common import ExportError
from ovla_data.shards import ShardReader

from mix_factories import make_mixed


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("llamafactory")
    mixed = make_mixed(root, length=80)
    out = root / "out"
    export(mixed, "llamafactory", out, name="objectvla")
    return mixed, out


def test_dataset_info_names_the_file_and_columns(exported) -> None:
    _, out = exported
    info = json.loads((out / "dataset_info.json").read_text())
    entry = info["objectvla"]
    assert entry["file_name"] == "objectvla.json" and (out / entry["file_name"]).is_file()
    assert entry["formatting"] == "sharegpt"
    assert entry["columns"] == {"messages": "messages", "images": "images"}
    assert entry["tags"] == {"role_tag": "role", "content_tag": "content", "user_tag": "user",
                             "assistant_tag": "assistant"}


def test_examples_pass_the_sharegpt_and_image_tag_checks(exported) -> None:
    mixed, out = exported
    entry = json.loads((out / "dataset_info.json").read_text())["objectvla"]
    tags = entry["tags"]
    examples = json.loads((out / entry["file_name"]).read_text())
    for example in examples:
        messages = example[entry["columns"]["messages"]]
        images = example[entry["columns"]["images"]]
        # SharegptDatasetConverter: user/assistant alternate, an even number of turns
        assert len(messages) % 2 == 0
        for turn, message in enumerate(messages):
            assert message[tags["role_tag"]] == (tags["user_tag"], tags["assistant_tag"])[turn % 2]
            assert isinstance(message[tags["content_tag"]], str)
            assert message[tags["content_tag"]]
        # mm_plugin: as many <image> tokens in the messages as images
        tokens = sum(m[tags["content_tag"]].count("<image>") for m in messages)
        assert tokens == len(images) == 1
        for image in images:  # paths are relative to media_dir (the dataset dir by default)
            assert (out / image).is_file()
    rows = list(ShardReader(mixed).iter_rows(["kind", "reasoning", "answer"]))
    kept = [r for r in rows if r["kind"] == "image" or r["reasoning"]]
    assert [e["messages"][1]["content"] for e in examples] == \
        [r["answer"] or r["reasoning"] for r in kept]


def test_image_text_rows_keep_the_mixture_ratio_and_repeats(exported) -> None:
    mixed, out = exported
    examples = json.loads((out / "objectvla.json").read_text())
    questions = [e for e in examples if e["messages"][0]["content"].startswith(
        "<image>Detecting the bounding box of ")]
    assert len(questions) == 7  # 80 samples at 10:1, the 6 pairs repeated
    assert len({e["images"][0] for e in questions}) == 6
    summary = json.loads((out / "export.json").read_text())
    hidden = sum(1 for r in ShardReader(mixed).iter_rows(["kind", "reasoning"])
                 if r["kind"] == "robot_step" and not r["reasoning"])
    assert hidden > 3  # the 3 hidden frames, seen on several passes
    assert summary["skipped"] == {"robot step without a visible target": hidden}


def test_the_json_loads_with_hf_datasets_as_llamafactory_loads_it(exported) -> None:
    datasets = pytest.importorskip("datasets")
    _, out = exported
    ds = datasets.load_dataset("json", data_files=str(out / "objectvla.json"), split="train")
    assert set(ds.column_names) == {"messages", "images"}
    assert ds[0]["messages"][0]["role"] == "user"


def test_a_non_mixed_set_is_refused(tmp_path: Path) -> None:
    from mix_factories import write_images

    with pytest.raises(ExportError, match="run ovla-data mix first"):
        export(write_images(tmp_path / "vl", 3), "llamafactory", tmp_path / "out")


def test_the_output_folder_is_protected(exported, tmp_path: Path) -> None:
    mixed, out = exported
    with pytest.raises(ExportError, match="--overwrite"):
        export(mixed, "llamafactory", out)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="holds no earlier export"):
        export(mixed, "llamafactory", foreign, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "mine"
    with pytest.raises(ExportError, match="unknown export format 'csv'"):
        export(mixed, "csv", tmp_path / "x")

"""``ovla-data export``: a mixed set in each trainer's format."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from helpers import invoke, run_cli
from mix_factories import make_mixed


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    return make_mixed(tmp_path_factory.mktemp("cli-export"))


def test_help_has_an_example() -> None:
    result = invoke("export", "--help")
    assert result.exit_code == 0 and "Example:" in result.output


@pytest.mark.parametrize(("fmt", "files"), [
    ("llamafactory", ["dataset_info.json", "objectvla.json"]),
    ("qwen-vl", ["annotations.jsonl"]),
    ("dexvla-hdf5", ["episodes.json", "llava.json", "episodes/episode_000000.hdf5"]),
    ("lerobot", ["meta/info.json", "data/chunk-000/file-000.parquet"]),
    ("coco", ["annotations.json"]),
])
def test_export_each_format(mixed, tmp_path: Path, fmt, files) -> None:
    out = tmp_path / fmt
    result = invoke("export", str(mixed), "--format", fmt, "--out", str(out),
                    "--name", "objectvla", "--jsonl")
    assert result.exit_code == 0, result.output
    assert f"({fmt})" in result.output
    for name in files:
        assert (out / name).is_file(), name
    assert json.loads((out / "export.json").read_text())["format"] == fmt
    again = invoke("export", str(mixed), "--format", fmt, "--out", str(out), "--overwrite",
                   "--name", "objectvla", "--jsonl")
    assert again.exit_code == 0, again.output


def test_unknown_format_is_one_line_exit_2(mixed, tmp_path: Path) -> None:
    result = run_cli("export", str(mixed), "--format", "csv", "--out", str(tmp_path / "o"))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert "unknown export format 'csv'; available: llamafactory, qwen-vl" in result.stderr

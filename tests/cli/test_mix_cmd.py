"""``ovla-data mix``: spec file or flags, a plan summary, one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from ovla_data.shards import ShardReader

from helpers import invoke, run_cli
from mix_factories import write_images, write_robot


@pytest.fixture
def sets(tmp_path: Path) -> tuple[Path, Path]:
    return (write_robot(tmp_path / "robot", [10, 8]),
            write_images(tmp_path / "vl", 5, statuses=("accepted", "rejected")))


def test_help_has_an_example() -> None:
    result = invoke("mix", "--help")
    assert result.exit_code == 0 and "Example:" in result.output


def test_mix_a_spec_file(tmp_path: Path, sets) -> None:
    (tmp_path / "mixture.toml").write_text(
        'seed = 1\n[[source]]\nname = "robot"\npath = "robot"\nweight = 10\nanchor = true\n'
        '[[source]]\nname = "vl"\npath = "vl"\nweight = 1\n')
    result = invoke("mix", str(tmp_path / "mixture.toml"), "--out", str(tmp_path / "mixed"),
                    "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "20 samples per epoch" in result.output
    assert "robot: 18 frames from 18 usable rows (1.00 passes, one pass; each seen 1x)" \
        in result.output
    assert "vl: 2 images from 3 usable rows" in result.output
    assert "rows left out (status 2)" in result.output
    assert "wrote 20 rows" in result.output
    assert len(ShardReader(tmp_path / "mixed")) == 20


def test_mix_with_flags_and_overrides(tmp_path: Path, sets) -> None:
    robot, vl = sets
    result = invoke("mix", "--robot", str(robot), "--vl", str(vl), "--ratio", "3:1",
                    "--length", "40", "--seed", "7", "--out", str(tmp_path / "mixed"),
                    "--workers", "1")
    assert result.exit_code == 0, result.output
    info = ShardReader(tmp_path / "mixed").manifest.info["mixture"]
    assert info["counts"] == {"robot": 30, "vl": 10} and info["seed"] == 7


def test_dry_run_writes_nothing(tmp_path: Path, sets) -> None:
    robot, vl = sets
    result = invoke("mix", "--robot", str(robot), "--vl", str(vl), "--dry-run")
    assert result.exit_code == 0, result.output
    assert "worst prefix error 0.455 samples" in result.output
    assert not (tmp_path / "mixed").exists()


@pytest.mark.parametrize(("args", "message"), [
    (["--robot", "{tmp}/robot", "--vl", "{tmp}/missing", "--out", "{tmp}/o"],
     "source 'vl': {tmp}/missing: no such shard set"),
    (["--robot", "{tmp}/robot", "--vl", "{tmp}/vl", "--ratio", "10:0", "--out", "{tmp}/o"],
     "weight must be a positive number, got 0"),
    (["--robot", "{tmp}/robot", "--vl", "{tmp}/vl", "--template", "gpt", "--out", "{tmp}/o"],
     "unknown grounding template 'gpt'"),
    (["--out", "{tmp}/o"], "give a mixture spec file, or --robot and/or --vl"),
    (["--robot", "{tmp}/robot"], "--out is required"),
    (["{tmp}/mixture.toml", "--ratio", "3:1", "--out", "{tmp}/o"],
     "--ratio describe a mixture without a spec file; with {tmp}/mixture.toml set them"),
])
def test_bad_input_is_one_line_exit_2(tmp_path: Path, sets, args, message) -> None:
    (tmp_path / "mixture.toml").write_text('[[source]]\nname = "r"\npath = "robot"\n'
                                           'weight = 1\nanchor = true\n')
    result = run_cli("mix", *(a.format(tmp=tmp_path) for a in args))
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1
    assert result.stderr.startswith("ovla-data: error: ")
    assert message.format(tmp=tmp_path) in result.stderr
    assert not (tmp_path / "o").exists()

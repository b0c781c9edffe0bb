"""The examples/ scripts and TOMLs run as documented (real subprocesses, tiny sizes)."""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from ovla_data.shards import ShardReader
from ovla_data.validate import validate_shard_set

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SCRIPTS = sorted(EXAMPLES.glob("*.py"))


def run(*args: str | Path, cwd: Path) -> str:
    """Run a command; fail with its output unless it exits 0; return its stdout."""
    done = subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, f"{args} exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def ovla_data_cli() -> list[str]:
    console = Path(sys.executable).with_name("ovla-data")
    if console.is_file():
        return [str(console)]
    return [sys.executable, "-c", "from ovla_data.cli.app import main; main()"]


def step_indices(output: str) -> dict[int, list[int]]:
    """``step N ... indices [..]`` lines of train_loop.py -> {N: indices}."""
    return {int(m[1]): json.loads(m[2]) for m in re.finditer(r"^step (\d+) .*?indices (\[[^]]*])",
                                                             output, re.MULTILINE)}


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("examples") / "demo-steps"
    run(sys.executable, EXAMPLES / "demo_steps.py", "--out", out, "--images-per-object", "1",
        "--episodes", "1", "--size", "96x72", "--workers", "1", cwd=out.parent)
    return out


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_first_docstring_line_is_the_command(script: Path) -> None:
    docstring = ast.get_docstring(ast.parse(script.read_text(encoding="utf-8")))
    assert docstring, f"{script.name} has no module docstring"
    first = docstring.splitlines()[0]
    assert first.startswith("Run: "), first
    assert f"examples/{script.name}" in first.split(), first


def test_demo_steps_writes_valid_shard_sets(demo: Path) -> None:
    sets = ["images", "episodes", "annotated-images", "annotated-episodes", "reviewed-images",
            "reviewed-episodes", "mixed"]
    for name in sets:
        report = validate_shard_set(demo / name)
        assert report.ok, f"{name}: {[str(p) for p in report.problems]}"
    assert ShardReader(demo / "images").manifest.num_rows == 4  # 1 per shipped mesh
    assert {row["width"] for row in ShardReader(demo / "images").iter_rows(columns=["width"])} \
        == {96}
    for key in ("images", "episodes"):
        assert (demo / "eval" / key / "eval.json").is_file()
        assert (demo / f"review-{key}.rrd").stat().st_size > 0
    assert (demo / "exports" / "llamafactory" / "dataset_info.json").is_file()


def test_demo_steps_gives_the_same_mixture_as_the_demo(demo: Path, tmp_path: Path) -> None:
    out = tmp_path / "demo"
    run(*ovla_data_cli(), "demo", "--out", out, "--images-per-object", "1", "--episodes", "1",
        "--size", "96x72", "--workers", "1", cwd=tmp_path)
    columns = ["sample_id", "source", "prompt", "answer", "reasoning", "box"]
    assert list(ShardReader(demo / "mixed").iter_rows(columns=columns)) == \
        list(ShardReader(out / "mixed").iter_rows(columns=columns))


def test_train_loop_trains_and_resumes(demo: Path, tmp_path: Path) -> None:
    script, checkpoint = EXAMPLES / "train_loop.py", tmp_path / "ckpt.pt"
    sets = ["--robot", demo / "reviewed-episodes", "--vl", demo / "reviewed-images"]
    first = run(sys.executable, script, *sets, "--steps", "2", "--checkpoint", checkpoint,
                cwd=tmp_path)
    assert re.search(r"^step 2 (loss [0-9.]+|.*skipped)", first, re.MULTILINE), first
    assert checkpoint.is_file()
    resumed = run(sys.executable, script, *sets, "--steps", "3", "--checkpoint", checkpoint,
                  "--resume", cwd=tmp_path)
    assert "resumed at step 2" in resumed, resumed
    before, after = step_indices(first), step_indices(resumed)
    assert sorted(before) == [1, 2] and sorted(after) == [3], (first, resumed)
    assert after[3][0] == before[2][-1] + 1  # the exact next sample of the sequence


def test_train_loop_reads_the_example_mixture_toml(demo: Path, tmp_path: Path) -> None:
    """examples/mixture.toml, its two source paths pointed at the demo's reviewed sets."""
    text = (EXAMPLES / "mixture.toml").read_text(encoding="utf-8")
    for old, new in (("../demo/reviewed-episodes", demo / "reviewed-episodes"),
                     ("../demo/reviewed-images", demo / "reviewed-images")):
        assert f'"{old}"' in text
        text = text.replace(f'"{old}"', json.dumps(str(new)))
    spec = tmp_path / "mixture.toml"
    spec.write_text(text, encoding="utf-8")
    output = run(sys.executable, EXAMPLES / "train_loop.py", spec, "--steps", "1",
                 "--checkpoint", tmp_path / "ckpt.pt", cwd=tmp_path)
    assert sorted(step_indices(output)) == [1], output


def test_rig_toml_captures_with_its_values(tmp_path: Path) -> None:
    out = tmp_path / "rig-images"
    run(*ovla_data_cli(), "capture", "sim", EXAMPLES / "rig.toml", "--out", out,
        "--images-per-object", "1", "--workers", "1", cwd=tmp_path)
    assert validate_shard_set(out).ok
    rows = list(ShardReader(out).iter_rows(columns=["object", "camera", "width", "height"]))
    assert sorted(r["object"] for r in rows) == ["can", "teapot"]
    assert {(r["width"], r["height"]) for r in rows} == {(320, 240)}
    assert {r["camera"] for r in rows} <= {"left", "right"}
    assert ShardReader(out).manifest.info["rig"] == "examples-small"

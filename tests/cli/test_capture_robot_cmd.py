"""``ovla-data capture robot`` in-process (CliRunner) and as a subprocess."""

from __future__ import annotations

import json
import shutil

import pytest

from ovla_data.shards import MANIFEST_NAME, read_manifest
from ovla_data.validate import validate_shard_set

from helpers import invoke, run_cli
from robot_datasets import build_lerobot, read_rows


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_lerobot(tmp_path_factory.mktemp("cli") / "pick_place", "v3.0", codec="av1",
                         lengths=(8, 6, 6))


def test_help_has_an_example():
    result = invoke("capture", "robot", "--help")
    assert result.exit_code == 0 and "Example:" in result.output


def test_capture_writes_a_valid_set_and_says_which_camera_is_annotated(dataset, tmp_path):
    out = tmp_path / "steps"
    result = invoke("capture", "robot", str(dataset.root), "--out", str(out), "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "wrote 20 robot steps of 3 episode(s) (lerobot-v3.0" in result.stdout
    assert "annotating camera 'right' (default" in result.stderr
    assert "1 episode(s) flagged unparsed_instruction" in result.stderr
    assert validate_shard_set(out).ok
    manifest = read_manifest(out)
    assert manifest.info["annotated_camera"] == "right"
    assert manifest.created_by.command.startswith("ovla-data")


def test_cameras_every_and_object_map_options(dataset, tmp_path):
    objects = tmp_path / "objects.json"
    objects.write_text(json.dumps({"episode_000002": "hand"}))
    out = tmp_path / "steps"
    result = invoke("capture", "robot", str(dataset.root), "-o", str(out), "--cameras",
                    "left,right", "--annotate-camera", "left", "--every", "3",
                    "--object-map", str(objects), "-j", "1")
    assert result.exit_code == 0, result.output
    assert "annotating camera" not in result.stderr and "flagged" not in result.stderr
    rows = read_rows(out)
    assert {r["frame_index"] for r in rows} == {0, 3, 6}
    assert {r["annotated_camera"] for r in rows} == {"left"}
    assert {r["object"] for r in rows if r["episode_id"] == "episode_000002"} == {"hand"}


@pytest.mark.parametrize(("args", "message"), [
    (["--cameras", "front"], "unknown camera 'front'"),
    (["--annotate-camera", "wrist"], "unknown annotate camera 'wrist'"),
])
def test_unknown_camera_is_one_line_exit_2(dataset, tmp_path, args, message):
    result = invoke("capture", "robot", str(dataset.root), "--out", str(tmp_path / "o"), *args)
    assert result.exit_code == 2
    assert result.stderr.startswith("ovla-data: error: ") and message in result.stderr
    assert "left, right" in result.stderr and result.stderr.count("\n") == 1


def test_broken_episode_is_quarantined_unless_strict(dataset, tmp_path):
    root = shutil.copytree(dataset.root, tmp_path / "ds")
    (root / "videos/observation.images.left/chunk-000/file-001.mp4").unlink()
    strict = invoke("capture", "robot", str(root), "--out", str(tmp_path / "s"), "--strict")
    assert strict.exit_code == 2 and "strict" in strict.stderr
    assert not (tmp_path / "s" / MANIFEST_NAME).exists()
    result = invoke("capture", "robot", str(root), "--out", str(tmp_path / "q"), "-j", "1")
    assert result.exit_code == 0, result.output
    assert "quarantined" in result.stderr and "file-001.mp4" in result.stderr
    assert len(read_manifest(tmp_path / "q").quarantine) == 1


def test_existing_set_needs_overwrite(dataset, tmp_path):
    out = tmp_path / "steps"
    args = ["capture", "robot", str(dataset.root), "--out", str(out), "--cameras", "right",
            "-j", "1"]
    assert invoke(*args).exit_code == 0
    again = invoke(*args)
    assert again.exit_code == 2 and "--overwrite" in again.stderr
    assert invoke(*args, "--overwrite").exit_code == 0


def test_unsupported_version_as_a_subprocess(dataset, tmp_path):
    root = shutil.copytree(dataset.root, tmp_path / "old")
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.0"}))
    result = run_cli("capture", "robot", str(root), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert "v2.0" in result.stderr and "convert" in result.stderr


def test_capture_then_validate_as_subprocesses(dataset, tmp_path):
    out = tmp_path / "steps"
    result = run_cli("capture", "robot", str(dataset.root), "--out", str(out), "--every", "2",
                     "--workers", "2")
    assert result.returncode == 0, result.stderr
    assert "wrote 10 robot steps of 3 episode(s)" in result.stdout
    checked = run_cli("validate", str(out))
    assert checked.returncode == 0 and checked.stdout.startswith("OK: 10 rows")

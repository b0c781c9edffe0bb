import json

import pytest

from ovla_data.capture.sim.images import capture_sim_images
from ovla_data.capture.sim.rig import load_rig

from helpers import invoke, run_cli


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-annotate") / "captures"
    rig = load_rig()
    rig = rig.model_copy(update={"objects": rig.objects[:2]})
    capture_sim_images(out, rig, images_per_object=3, seed=0, size=(96, 72), workers=1)
    return out


def test_annotate_then_eval_as_subprocesses(captures, tmp_path):
    out = tmp_path / "annotated"
    env_args = ["--cache-dir", str(tmp_path / "cache")]
    result = run_cli("annotate", str(captures), "--out", str(out), "--detector", "border",
                     *env_args)
    assert result.returncode == 0, result.stderr
    assert "detector: border" in result.stdout and "wrote 6 rows" in result.stdout
    report = run_cli("eval", str(out), "--out", str(tmp_path / "eval"))
    assert report.returncode == 0, report.stderr
    assert "recall@0.5: " in report.stdout
    assert json.loads((tmp_path / "eval" / "eval.json").read_text())["evaluated"] == 6
    assert run_cli("validate", str(out)).returncode == 0


def test_auto_says_which_detector(captures, tmp_path, monkeypatch):
    monkeypatch.delenv("DDS_CLOUDAPI_TOKEN", raising=False)
    result = invoke("annotate", str(captures), "--out", str(tmp_path / "a"), "--no-cache",
                    "-j", "1")
    assert result.exit_code == 0, result.output
    assert "detector: border" in result.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--detector", "yolo"], "unknown detector 'yolo'"),
        (["--options", "{nope"], "--options is not JSON"),
        (["--detector", "fixed", "--model", "/nonexistent.json"], "not found"),
        (["--auto-accept", "2"], "auto-accept"),
    ],
)
def test_bad_arguments_are_one_line_errors(captures, tmp_path, args, message):
    result = invoke("annotate", str(captures), "--out", str(tmp_path / "a"), "--no-cache",
                    *args)
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not (tmp_path / "a").exists()


def test_eval_without_truth_is_an_error(shard_set_factory):
    result = invoke("eval", str(shard_set_factory(2, kind="annotated")))
    assert result.exit_code == 2
    assert "no rows with ground truth" in result.output


def test_check_camera_option(captures, tmp_path):
    from ovla_data.capture.sim.episodes import capture_sim_episodes
    from ovla_data.shards import ShardReader

    episodes = tmp_path / "episodes"
    capture_sim_episodes(episodes, load_rig(), episodes=1, steps=4, seed=1, size=(96, 72),
                         workers=1)
    result = invoke("annotate", str(episodes), "--out", str(tmp_path / "cli"), "--detector",
                    "sim-gt", "--check-camera", "wrist", "--no-cache", "--workers", "1")
    assert result.exit_code == 0, result.output
    assert ShardReader(tmp_path / "cli").manifest.info["check_camera"] == "wrist"
    result = invoke("annotate", str(captures), "--out", str(tmp_path / "bad"), "--detector",
                    "border", "--check-camera", "left", "--no-cache")
    assert result.exit_code == 2
    assert "--check-camera applies to robot steps" in result.output
    assert not (tmp_path / "bad").exists()

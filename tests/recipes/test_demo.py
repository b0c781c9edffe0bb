import json

import pytest

from ovla_data.errors import OvlaError
from ovla_data.recipes import DemoConfig, RecipeError, run_demo
from ovla_data.shards import ShardReader
from ovla_data.validate import validate_shard_set

from helpers import invoke, run_cli

SMALL = ["--images-per-object", "2", "--episodes", "1", "--steps", "4", "--size", "96x72",
         "--workers", "1"]
SETS = ["images", "episodes", "annotated-images", "annotated-episodes", "reviewed-images",
        "reviewed-episodes", "mixed"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    result = run_cli("demo", "--out", str(out), *SMALL)
    assert result.returncode == 0, result.stderr
    return out, result.stdout


def test_every_stage_writes_a_valid_set(demo):
    out, _ = demo
    for name in SETS:
        assert validate_shard_set(out / name).ok, name
    assert len(ShardReader(out / "images")) == 8
    assert len(ShardReader(out / "episodes")) == 4
    statuses = {r["status"] for r in ShardReader(out / "reviewed-episodes").iter_rows(
        columns=["status"])}
    assert "needs_review" not in statuses
    mixed = ShardReader(out / "mixed").manifest.info["mixture"]
    assert mixed["spec"]["source"][0]["weight"] == 10 and mixed["spec"]["source"][1][
        "weight"] == 1
    assert mixed["counts"]["robot"] == 4


def test_exports_eval_and_review_logs(demo):
    out, _ = demo
    lf = json.loads((out / "exports" / "llamafactory" / "dataset_info.json").read_text())
    assert lf
    assert list((out / "exports" / "dexvla-hdf5" / "episodes").glob("*.hdf5"))
    for key in ("images", "episodes"):
        report = json.loads((out / "eval" / key / "eval.json").read_text())
        assert report["evaluated"] == len(ShardReader(out / f"annotated-{key}"))
        assert (out / f"review-{key}.rrd").stat().st_size > 0
    summary = json.loads((out / "demo.json").read_text())
    assert [s["name"] for s in summary["stages"]][:2] == ["capture images", "capture episodes"]
    assert set(summary["recall"]) == {"images", "episodes"}
    assert not (out / ".demo-running").exists() and not (out / ".cache").exists()
    assert summary["recipe"] == "demo"


def test_the_rrd_holds_every_reviewed_image_and_its_decision(demo):
    import numpy as np

    from ovla_data.review.viewer import read_rrd, rrd_boxes

    out, _ = demo
    rrd = out / "review-images.rrd"
    human = {r.sample_id: r for r in ShardReader(out / "reviewed-images").iter_records()
             if r.provenance is not None and r.provenance.source == "human"}
    assert human, "the scripted review decided nothing"
    assert len(read_rrd(rrd)["/image"]) >= len(human)
    decided = [d for d in rrd_boxes(rrd, "/image/decision") if len(d.xyxy)]
    finals = sorted(tuple(np.round(r.box.xyxy(), 3)) for r in human.values() if r.box)
    logged = sorted({tuple(np.round(d.xyxy[0], 3)) for d in decided})
    assert set(finals) <= set(logged)


def test_prints_counts_recall_and_one_rendered_pair_and_step(demo):
    _, stdout = demo
    assert "recall@0.5 of the border detector: images" in stdout
    assert "Q: Detecting the bounding box of" in stdout
    assert "<|object_ref_start|>" in stdout and "<|box_start|>" in stdout
    for stage in ("capture images", "annotate episodes", "review images", "mix",
                  "export dexvla"):
        assert stage in stdout


def test_refuses_a_folder_it_did_not_make(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    result = invoke("demo", "--out", str(tmp_path / "mine"), *SMALL)
    assert result.exit_code == 2
    assert "was not made by ovla-data demo" in result.output
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_an_earlier_demo_needs_overwrite(tmp_path):
    out = tmp_path / "demo"
    (out).mkdir()
    (out / ".demo-running").write_text("interrupted")
    (out / "images").mkdir()
    with pytest.raises(RecipeError, match="pass --overwrite"):
        run_demo(out, DemoConfig(images_per_object=1, episodes=1, steps=2, size=(64, 48),
                                 workers=1))
    report = run_demo(out, DemoConfig(images_per_object=1, episodes=1, steps=2, size=(64, 48),
                                      workers=1), overwrite=True)
    assert (out / "demo.json").is_file() and len(report.stages) == 11


@pytest.mark.parametrize("kwargs", [{"images_per_object": 0}, {"episodes": 0},
                                    {"spot_check": 1.5}])
def test_bad_sizes(kwargs):
    with pytest.raises(RecipeError):
        DemoConfig(**kwargs)


def test_contact_sheets_of_the_reviewed_sets(demo):
    import cv2

    out, _ = demo
    for name in ("preview-images.png", "preview-episodes.png"):
        sheet = cv2.imread(str(out / name))
        assert sheet is not None and sheet.shape[0] > 100 and sheet.shape[1] > 400, name
        assert sheet.std() > 20, f"{name} looks blank"


def test_overwrite_never_deletes_what_the_demo_did_not_write(tmp_path):
    config = DemoConfig(images_per_object=1, episodes=1, steps=2, size=(64, 48), workers=1)
    out = tmp_path / "demo"
    out.mkdir()
    (out / ".demo-running").write_text("interrupted")
    (out / "thesis.tex").write_text("mine")
    with pytest.raises(RecipeError, match="holds 'thesis.tex', which ovla-data demo did not"):
        run_demo(out, config, overwrite=True)
    assert (out / "thesis.tex").read_text() == "mine"
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "demo.json").write_text('{"mine": true}')
    with pytest.raises(RecipeError, match="was not made by ovla-data demo"):
        run_demo(stray, config, overwrite=True)
    assert (stray / "demo.json").is_file()
    other = tmp_path / "other"
    other.mkdir()
    (other / ".add-object-running").write_text("interrupted")
    with pytest.raises(RecipeError, match="was not made by ovla-data demo"):
        run_demo(other, config, overwrite=True)


@pytest.mark.parametrize(("kwargs", "message"), [({"ratio": "10:0"}, "ratio"),
                                                 ({"template": "nope"}, "nope")])
def test_bad_ratio_or_template_fail_before_any_work(kwargs, message):
    with pytest.raises(OvlaError, match=message):
        DemoConfig(**kwargs)

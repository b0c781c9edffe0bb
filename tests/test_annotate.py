import json

import numpy as np
import pytest

from ovla_data.annotate import AnnotateError, DecisionRules, annotate, choose_detector, decide
from ovla_data.capture.sim.images import capture_sim_images
from ovla_data.capture.sim.rig import load_rig
from ovla_data.detect import Detections, registry
from ovla_data.errors import ShardSetError
from ovla_data.eval import EvalError, evaluate, write_report
from ovla_data.records import AnnotatedImage
from ovla_data.shards import ShardReader, ShardWriter
from ovla_data.validate import validate_shard_set

from annotate_helpers import calls


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    out = tmp_path_factory.mktemp("annotate") / "captures"
    rig = load_rig()
    rig = rig.model_copy(update={"objects": rig.objects[:2]})
    capture_sim_images(out, rig, images_per_object=6, seed=0, size=(96, 72), workers=1)
    return out


@pytest.fixture
def counting(monkeypatch, tmp_path):
    monkeypatch.setitem(registry.BACKENDS, "counting", "annotate_helpers:CountingDetector")
    return tmp_path / "calls.log"


def _rows(path):
    return list(ShardReader(path).iter_records())


def test_sim_gt_annotates_everything_right(captures, tmp_path):
    out = tmp_path / "annotated"
    summary = annotate(captures, out, detector="sim-gt", use_cache=False, workers=1,
                       command="test")
    assert summary.rows == 12 and summary.detector == "sim-gt"
    assert validate_shard_set(out).ok
    rows = _rows(out)
    assert all(isinstance(r, AnnotatedImage) for r in rows)
    for row in rows:
        assert row.box == row.truth.modal
        assert row.provenance.source == "model" and row.provenance.detector == "sim-gt"
        assert row.provenance.prompt == row.object and row.candidates[0].query == row.object
    report = evaluate(out)
    assert report.recall_50 == 1.0 and report.wrong == 0
    manifest = ShardReader(out).manifest
    assert manifest.parents[0].path == str(captures.resolve())
    assert manifest.info["detector"] == "sim-gt"


def test_border_on_sim_captures_reports_recall(captures, tmp_path):
    out = tmp_path / "border"
    summary = annotate(captures, out, detector="border", use_cache=False, workers=2)
    assert summary.auto + summary.needs_review == 12
    report = evaluate(out)
    assert 0.0 <= report.recall_50 <= 1.0 and report.evaluated == 12
    json_path, png_path = write_report(report, tmp_path / "eval")
    assert json.loads(json_path.read_text())["evaluated"] == 12
    import cv2

    plot = cv2.imread(str(png_path))
    assert plot.shape[0] > 100 and plot.std() > 10


def test_changing_auto_accept_uses_the_cache(captures, tmp_path, counting):
    options = {"log": str(counting), "score": 0.6}
    cache = tmp_path / "cache"
    first = annotate(captures, tmp_path / "a", detector="counting", options=options,
                     cache_dir=cache, auto_accept=0.5, workers=1)
    assert len(calls(counting)) == 12 and first.auto == 12
    second = annotate(captures, tmp_path / "b", detector="counting", options=options,
                      cache_dir=cache, auto_accept=0.9, workers=1)
    assert len(calls(counting)) == 12, "the rerun called the detector again"
    assert second.needs_review == 12 and second.reasons["low_score"] == 12
    third = annotate(captures, tmp_path / "c", detector="counting",
                     options={**options, "score": 0.7}, cache_dir=cache, workers=1)
    assert len(calls(counting)) == 24 and third.rows == 12  # other settings, other key


def test_a_killed_run_resumes_to_the_same_output(captures, tmp_path, counting):
    reader = ShardReader(captures)
    victim = reader[-1]["sample_id"]
    flag = tmp_path / "kill"
    flag.write_text("1")
    options = {"log": str(counting), "fail_on": victim, "fail_flag": str(flag)}
    out = tmp_path / "resumed"
    with pytest.raises(RuntimeError, match="killed"):
        annotate(captures, out, detector="counting", options=options, use_cache=False,
                 workers=1, rows_per_task=5)
    done_before = len(calls(counting))
    flag.unlink()
    annotate(captures, out, detector="counting", options=options, use_cache=False, workers=1,
             rows_per_task=5)
    rerun = calls(counting)[done_before:]
    groups = reader.row_groups()
    assert len(rerun) == groups[-1].rows < 12, "only the unfinished row group ran again"
    clean = tmp_path / "clean"
    annotate(captures, clean, detector="counting", options=options, use_cache=False, workers=1,
             rows_per_task=5)
    assert _parquet(out) == _parquet(clean)


def _parquet(path):
    return {p.name: p.read_bytes() for p in sorted(path.glob("*.parquet"))}


def test_bad_inputs_are_refused(tmp_path, shard_set_factory):
    with pytest.raises(ShardSetError, match="no such shard set"):
        annotate(tmp_path / "none", tmp_path / "o", detector="border")
    captured = shard_set_factory(2, kind="captured")
    with pytest.raises(AnnotateError, match="auto-accept"):
        annotate(captured, tmp_path / "o", detector="border", auto_accept=3)
    with pytest.raises(Exception, match="unknown detector"):
        annotate(captured, tmp_path / "o", detector="yolo")
    assert not (tmp_path / "o").exists()


def test_eval_needs_truth(shard_set_factory, tmp_path):
    annotated = shard_set_factory(3, kind="annotated")
    with pytest.raises(EvalError, match="no rows with ground truth"):
        evaluate(annotated)
    with pytest.raises(EvalError, match="not annotated"):
        evaluate(shard_set_factory(2, kind="captured"))
    reviewed = tmp_path / "reviewed"
    rows = [r.model_copy(update={"status": "accepted"}) for r in ShardReader(annotated)
            .iter_records()]
    with ShardWriter(reviewed, AnnotatedImage) as writer:
        writer.write_many(rows)
    report = evaluate(annotated, truth=reviewed)
    assert report.recall_50 == 1.0 and report.evaluated == 3


def _dets(boxes, scores):
    return Detections(np.asarray(boxes, dtype=float), scores, [0] * len(scores))


@pytest.mark.parametrize(
    ("boxes", "scores", "flags", "status", "reasons"),
    [
        ([[10, 10, 50, 50]], [0.9], [], "auto", []),
        ([], [], [], "needs_review", ["no_detection"]),
        ([[10, 10, 50, 50]], [0.3], [], "needs_review", ["low_score"]),
        ([[10, 10, 50, 50], [60, 10, 90, 50]], [0.9, 0.85], [], "needs_review", ["ambiguous"]),
        ([[10, 10, 50, 50], [12, 12, 50, 50]], [0.9, 0.85], [], "auto", []),
        ([[0, 10, 50, 50]], [0.9], [], "needs_review", ["touches_border"]),
        ([[10, 10, 11, 11]], [0.9], [], "needs_review", ["implausible_area"]),
        ([[10, 10, 50, 50]], [0.9], ["touches_border"], "needs_review", ["touches_border"]),
    ],
)
def test_decision_rules(boxes, scores, flags, status, reasons):
    box, got_status, got_reasons = decide(_dets(boxes, scores), 100, 100, DecisionRules(),
                                          flags)
    assert (got_status, got_reasons) == (status, reasons)
    assert (box is None) == (not boxes)


def test_auto_detector_choice(monkeypatch, tmp_path):
    monkeypatch.delenv("DDS_CLOUDAPI_TOKEN", raising=False)
    assert choose_detector("auto", None) == "border"
    assert choose_detector("auto", str(tmp_path)) == "transformers"
    assert choose_detector("auto", None, tmp_path) == "exemplar"
    assert choose_detector("auto", str(tmp_path), tmp_path) == "exemplar"
    monkeypatch.setenv("DDS_CLOUDAPI_TOKEN", "t")
    assert choose_detector("auto", None) == "dinox"
    assert choose_detector("border", None) == "border"

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from ovla_data.annotate import AnnotateError, annotate
from ovla_data.annotate_robot import KeyframePolicy, propagate
from ovla_data.cli.app import app
from ovla_data.records import RobotStep
from ovla_data.shards import ShardReader, ShardWriter
from ovla_data.validate import validate_shard_set

from factories import make_robot_step


@pytest.mark.parametrize(
    ("text", "steps", "frames"),
    [("every:3", 8, [0, 3, 6, 7]), ("every:10", 5, [0, 4]), ("first", 6, [0, 5]),
     ("every:1", 3, [0, 1, 2])],
)
def test_keyframe_policy(text, steps, frames):
    assert KeyframePolicy.parse(text).initial(steps) == frames


@pytest.mark.parametrize("text", ["every:0", "every", "last", "every:x"])
def test_bad_keyframe_policies(text):
    with pytest.raises(AnnotateError, match="--keyframes"):
        KeyframePolicy.parse(text)


def test_propagate_interpolates_carries_and_never_invents():
    a, b = np.array([0.0, 0, 10, 10]), np.array([10.0, 0, 20, 10])
    steps = propagate(5, {0: a, 4: b})
    assert [o for _, o in steps] == ["detected", "propagated", "propagated", "propagated",
                                     "detected"]
    assert np.allclose(steps[2][0], [5, 0, 15, 10])
    carried = propagate(5, {0: a, 4: b}, interpolate=False)
    assert np.allclose(carried[3][0], a)
    hidden = propagate(4, {0: a, 3: None})
    assert [o for _, o in hidden] == ["detected", "none", "none", "none"]
    assert hidden[1][0] is None
    tail = propagate(3, {0: a})
    assert [o for _, o in tail] == ["detected", "propagated", "propagated"]


@pytest.fixture(scope="module")
def episodes(sim_episodes):
    return sim_episodes


def test_sim_episodes_get_keyframes_and_propagation(episodes, tmp_path):
    out = tmp_path / "annotated"
    summary = annotate(episodes, out, detector="sim-gt", keyframes="every:3", use_cache=False,
                       workers=2)
    assert summary.rows == 16 and summary.needs_review == 0
    assert validate_shard_set(out).ok
    reader = ShardReader(out)
    assert reader.manifest.info["annotated_camera"] == "right"
    rows = list(reader.iter_records())
    source = list(ShardReader(episodes).iter_rows(columns=["sample_id"]))
    assert [r.sample_id for r in rows] == [r["sample_id"] for r in source]
    for row in rows:
        assert row.annotated_camera == "right"
        truth = row.truth[row.cameras.index("right")].modal
        assert row.keyframe == (row.frame_index in (0, 3, 6, 7))
        assert row.box_origin == ("detected" if row.keyframe else "propagated")
        from ovla_data.boxes import box_iou

        assert box_iou(row.box.xyxy(), truth.xyxy())[0, 0] > 0.9
        assert bool(row.candidates) == row.keyframe


def test_other_camera(episodes, tmp_path):
    out = tmp_path / "left"
    annotate(episodes, out, detector="sim-gt", camera="left", use_cache=False, workers=1)
    assert {r["annotated_camera"] for r in ShardReader(out).iter_rows(
        columns=["annotated_camera"])} == {"left"}
    with pytest.raises(AnnotateError, match="camera 'top' is not one of"):
        annotate(episodes, tmp_path / "top", detector="sim-gt", camera="top", use_cache=False,
                 workers=1)


def _steps(tmp_path, frames=9, obj="apple"):
    rows = [make_robot_step(0, f) for f in range(frames)]
    rows = [r.model_copy(update={"object": obj}) for r in rows]
    out = tmp_path / "steps"
    with ShardWriter(out, RobotStep) as writer:
        writer.write_many(rows)
    return out, rows


def _fixed(tmp_path, rows, boxes):
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps({
        r.sample_id: [{"box": boxes[i], "score": 0.9, "query": "apple"}]
        for i, r in enumerate(rows) if boxes[i] is not None}))
    return str(path)


def _annotated(out):
    return sorted(ShardReader(out).iter_records(), key=lambda r: r.frame_index)


def test_a_jump_is_bisected_and_sent_to_review(tmp_path):
    source, rows = _steps(tmp_path)
    a, b = [2.0, 2.0, 10.0, 10.0], [20.0, 12.0, 30.0, 22.0]
    model = _fixed(tmp_path, rows, [a] * 4 + [b] * 5)
    out = tmp_path / "out"
    summary = annotate(source, out, detector="fixed", model=model, keyframes="every:8",
                       use_cache=False, workers=1)
    steps = _annotated(out)
    detected = [s.frame_index for s in steps if s.keyframe]
    assert detected == [0, 2, 3, 4, 8]
    assert all(s.status == "needs_review" and "box_jump" in s.reasons for s in steps)
    assert summary.reasons["box_jump"] == 9
    assert steps[3].box.xyxy() == tuple(a) and steps[4].box.xyxy() == tuple(b)


def test_invisible_steps_are_explicit_and_found_exactly(tmp_path):
    source, rows = _steps(tmp_path)
    box = [2.0, 2.0, 10.0, 10.0]
    model = _fixed(tmp_path, rows, [box] * 5 + [None] * 4)
    out = tmp_path / "out"
    annotate(source, out, detector="fixed", model=model, keyframes="every:8", use_cache=False,
             workers=1)
    steps = _annotated(out)
    assert [s.box_origin for s in steps] == ["detected"] * 5 + ["none"] * 4
    assert all(s.box is None for s in steps[5:])
    assert all(s.status == "needs_review" and "no_detection" in s.reasons for s in steps)


def test_unparsed_target_is_flagged_not_guessed(tmp_path):
    source, _ = _steps(tmp_path, frames=3, obj=None)
    out = tmp_path / "out"
    annotate(source, out, detector="border", use_cache=False, workers=1)
    steps = _annotated(out)
    assert all(s.box is None and s.reasons == ["unparsed_instruction"] for s in steps)


def invoke(*args):
    return CliRunner().invoke(app, list(args))


def test_cli_on_robot_steps(episodes, tmp_path):
    result = invoke("annotate", str(episodes), "--out", str(tmp_path / "a"), "--detector",
                    "sim-gt", "--keyframes", "first", "--propagate", "carry", "--no-cache",
                    "-j", "1")
    assert result.exit_code == 0, result.output
    assert "wrote 16 rows" in result.output
    bad = invoke("annotate", str(episodes), "--out", str(tmp_path / "b"), "--keyframes",
                 "sometimes")
    assert bad.exit_code == 2 and "--keyframes" in bad.output


def test_eval_scores_robot_steps_on_the_annotated_camera(episodes, tmp_path):
    from ovla_data.eval import evaluate

    out = tmp_path / "annotated"
    annotate(episodes, out, detector="sim-gt", keyframes="every:3", use_cache=False, workers=1)
    report = evaluate(out)
    assert report.evaluated == report.rows == 16
    assert report.recall_50 == 1.0
    assert list(report.per_source) == [ShardReader(episodes).row(0)["dataset"]]
    left = tmp_path / "left"
    annotate(episodes, left, detector="fixed", model=_fixed_everywhere(tmp_path, episodes),
             camera="left", use_cache=False, workers=1)
    assert evaluate(left).recall_50 == 0.0


def _fixed_everywhere(tmp_path, episodes):
    path = tmp_path / "far.json"
    path.write_text(json.dumps({
        r["sample_id"]: [{"box": [0, 0, 3, 3], "score": 0.9, "query": r["object"]}]
        for r in ShardReader(episodes).iter_rows(columns=["sample_id", "object"])}))
    return str(path)

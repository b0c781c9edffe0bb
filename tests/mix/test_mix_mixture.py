"""A planned mixture: which rows count, what text they get, the counts, the hash."""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ovla_data.mix import Mixture
from ovla_data.mix.sources import render_answer
from ovla_data.mix.spec import MixSpecError
from ovla_data.templates import get_template, list_templates, quantize_boxes, render_grounding

from mix_factories import spec_dict, write_images, write_robot


@pytest.fixture
def sets(tmp_path: Path) -> tuple[Path, Path]:
    robot = write_robot(tmp_path / "robot", [12, 7, 9], hidden=(2, 3))
    vl = write_images(tmp_path / "vl", 20, statuses=(
        "accepted", "auto", "corrected", "rejected", "needs_review", "not_visible", "captured"))
    return robot, vl


def test_usable_statuses(sets) -> None:
    mixture = Mixture(spec_dict(*sets))
    vl = mixture.source_report()["vl"]
    assert vl["usable"] == 9  # accepted, auto and corrected of 20 rows cycling 7 statuses
    assert vl["excluded"] == {"status": 11}
    assert vl["include_status"] == ["auto", "accepted", "corrected"]
    robot = mixture.source_report()["robot"]
    assert robot["usable"] == 28 and robot["empty_reasoning"] == 6
    only = Mixture(spec_dict(*sets, vl_options={"include_status": ["accepted"]}))
    assert only.source_report()["vl"]["usable"] == 3


def test_anchor_epoch_is_one_pass_over_the_anchor(sets) -> None:
    mixture = Mixture(spec_dict(*sets))
    samples = mixture.samples(np.arange(mixture.length))
    robot_rows = [s["source_row"] for s in samples if s["source"] == "robot"]
    assert sorted(robot_rows) == list(range(28))  # every frame exactly once
    assert samples[-1]["source"] == "robot"
    assert mixture.counts() == {"robot": 28, "vl": 3}
    assert Counter(s["source"] for s in samples) == mixture.counts()


def test_a_short_source_repeats_reshuffled_each_pass(sets) -> None:
    mixture = Mixture(spec_dict(*sets, ratio=(1, 1), length=60))
    samples = mixture.samples(np.arange(60))
    vl = [s for s in samples if s["source"] == "vl"]
    assert len(vl) == 30
    by_pass: dict[int, list[int]] = {}
    for s in vl:
        by_pass.setdefault(s["repeat"], []).append(s["source_row"])
    assert [len(set(rows)) for rows in by_pass.values()] == [9, 9, 9, 3]
    assert by_pass[0] != by_pass[1]
    assert len({s["sample_id"] for s in samples}) == 60  # ids stay unique across passes
    report = mixture.source_report()["vl"]
    assert (report["min_seen"], report["max_seen"]) == (3, 4)


def test_robot_rows_carry_the_box_or_an_explicit_empty_reasoning(sets) -> None:
    mixture = Mixture(spec_dict(*sets))
    samples = mixture.samples(np.arange(mixture.length))
    tpl = get_template("qwen2-vl")
    for s in samples:
        if s["kind"] == "image":
            assert s["prompt"] == f"Detecting the bounding box of {s['object']}."
            box = s["box"]
            assert s["answer"] == render_grounding(tpl, s["object"],
                                                   [box["x1"], box["y1"], box["x2"], box["y2"]],
                                                   s["widths"][0], s["heights"][0])
            assert s["reasoning"] is None and s["action"] == []
        elif s["frame_index"] in (2, 3):
            assert s["reasoning"] == "" and s["box"] is None and s["box_camera"] is None
        else:
            box = s["box"]
            assert s["box_camera"] == "right"
            assert s["reasoning"] == render_grounding(
                tpl, "apple", [box["x1"], box["y1"], box["x2"], box["y2"]], 32, 24)
            assert s["prompt"] == "move to the apple" and len(s["action"]) == 7


BOXES = st.tuples(st.floats(0, 600), st.floats(0, 400), st.floats(1, 40), st.floats(1, 80))


@pytest.mark.parametrize("template", list_templates())
@given(box=BOXES, name=st.sampled_from(["apple", 'the "red" cup', "brown toy cat <3"]))
def test_fast_rendering_is_render_grounding(template, box, name) -> None:
    x, y, w, h = box
    xyxy = [x, y, min(640.0, x + w), min(480.0, y + h)]
    tpl = get_template(template)
    q = quantize_boxes(tpl, np.array([xyxy]), 640, 480)[0]
    assert render_answer(tpl, name, q) == render_grounding(tpl, name, xyxy, 640, 480)


def test_weight_by_episode_balances_episodes(tmp_path: Path) -> None:
    robot = write_robot(tmp_path / "robot", [40, 4, 4])
    vl = write_images(tmp_path / "vl", 5)
    mixture = Mixture(spec_dict(robot, vl, length=66,
                                robot_options={"weight_by": "episode"}))
    samples = mixture.samples(np.arange(66))
    episodes = Counter(s["episode_id"] for s in samples if s["source"] == "robot")
    assert sorted(episodes.values()) == [20, 20, 20]
    assert mixture.source_report()["robot"]["drawn_by"] == "episode"


def test_paraphrased_questions_are_seeded(sets) -> None:
    spec = spec_dict(*sets, ratio=(1, 1), length=40, vl_options={"paraphrase": True})
    first = [s["prompt"] for s in Mixture(spec).samples(np.arange(40)) if s["kind"] == "image"]
    again = [s["prompt"] for s in Mixture(spec).samples(np.arange(40)) if s["kind"] == "image"]
    assert first == again and len(set(first)) > 1


def test_same_seed_same_sequence_other_seed_another(sets) -> None:
    def rows(seed: int) -> list:
        m = Mixture(spec_dict(*sets, seed=seed))
        return [(s["source"], s["source_row"]) for s in m.samples(np.arange(m.length))]

    assert rows(0) == rows(0)
    assert rows(0) != rows(1)


def test_samples_at_any_positions_match_the_sequence(sets) -> None:
    mixture = Mixture(spec_dict(*sets, length=200))
    whole = mixture.samples(np.arange(200))
    picked = [17, 3, 199, 3, 120]
    assert [s["sample_id"] for s in mixture.samples(picked)] == \
        [whole[i]["sample_id"] for i in picked]


def test_the_hash_survives_moving_the_data_not_changing_it(tmp_path: Path, sets) -> None:
    robot, vl = sets
    original = Mixture(spec_dict(robot, vl)).spec_hash
    moved = tmp_path / "moved"
    shutil.copytree(vl, moved)
    assert Mixture(spec_dict(robot, moved)).spec_hash == original
    assert Mixture(spec_dict(robot, vl, seed=5)).spec_hash != original
    changed = write_images(tmp_path / "other", 20)
    assert Mixture(spec_dict(robot, changed)).spec_hash != original


def test_a_source_changed_after_planning_is_refused(tmp_path: Path, sets) -> None:
    robot, vl = sets
    mixture = Mixture(spec_dict(robot, vl))
    shutil.rmtree(vl)
    write_images(vl, 20, objects=("pear",))
    with pytest.raises(MixSpecError, match="changed since the mixture was planned"):
        mixture.samples(np.arange(mixture.length))


def test_mixed_sample_ids_are_make_sample_id() -> None:
    from ovla_data.mix.sources import _sample_ids
    from ovla_data.records import make_sample_id

    assert _sample_ids("vl", ["a1", "b2"], [0, 3]) == [
        make_sample_id("mix", "vl", "a1", "0"), make_sample_id("mix", "vl", "b2", "3")]


def test_robot_boxes_without_an_object_are_left_out(tmp_path: Path) -> None:
    from ovla_data.records import AnnotatedRobotStep
    from ovla_data.shards import ShardWriter

    from mix_factories import robot_step

    with ShardWriter(tmp_path / "robot", AnnotatedRobotStep, command="test") as writer:
        for frame in range(6):
            step = robot_step(0, frame, status="not_visible" if frame == 4 else "auto",
                              origin="none" if frame == 4 else "detected")
            if frame in (1, 4):
                step = step.model_copy(update={"object": None})
            writer.write(step)
    mixture = Mixture(spec_dict(tmp_path / "robot", None))
    report = mixture.source_report()["robot"]
    # frame 1 has a box and no object to name in it; frame 4 has neither (empty reasoning)
    assert report["excluded"] == {"box_without_object": 1}
    assert report["usable"] == 5 and report["empty_reasoning"] == 1
    samples = mixture.samples(np.arange(mixture.length))
    assert sorted(s["frame_index"] for s in samples) == [0, 2, 3, 4, 5]

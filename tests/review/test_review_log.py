import os

import pytest

from ovla_data.records import Box, ReviewDecision
from ovla_data.review import log as log_module
from ovla_data.review.errors import CorrectionsLogError
from ovla_data.review.log import (
    CorrectionsLog,
    changed_by,
    default_log_path,
    final_decisions,
    read_decisions,
    resolve,
)

A = Box(x1=1, y1=2, x2=30, y2=40)
B = Box(x1=5, y1=5, x2=25, y2=35)


def _d(sample_id, action, box=None):
    return ReviewDecision(sample_id=sample_id, action=action, box=box, reviewer="ana",
                          decided_at="2026-01-01T00:00:00+00:00")


def test_each_decision_is_one_fsynced_line_that_reads_back(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(log_module.os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    path = tmp_path / "r.corrections.jsonl"
    with CorrectionsLog(path, reviewer="ana") as log:
        first = log.record("s1", "accept", box=A, replaced=A)
        calls = len(synced)
        log.record("s2", "edit", box=B, replaced=A)
        assert len(synced) == calls + 1, "the second decision was not fsynced on its own"
        log.record("s3", "reject", replaced=A, reason="not an apple")
    lines = path.read_text().splitlines()
    assert len(lines) == 3
    assert read_decisions(path)[0] == first
    assert first.reviewer == "ana" and first.decided_at.endswith("+00:00")
    assert {k: v.action for k, v in final_decisions(path).items()} == {
        "s1": "accept", "s2": "edit", "s3": "reject"}


def test_undo_pops_the_latest_decision_of_its_sample():
    state = resolve([_d("s1", "accept", A), _d("s2", "accept", A), _d("s1", "edit", B),
                     _d("s1", "undo"), _d("s2", "undo"), _d("s2", "undo")])
    assert state.final["s1"].action == "accept" and "s2" not in state.final
    assert [d.sample_id for d in state.in_force] == ["s1"]


def test_undo_last_takes_back_the_newest_decision_in_force(tmp_path):
    with CorrectionsLog(tmp_path / "l.jsonl", reviewer="ana") as log:
        assert log.undo_last() is None
        log.record("s1", "accept", box=A)
        log.record("s2", "not_visible")
        assert log.undo_last().sample_id == "s2"
        assert log.undo_last().sample_id == "s1"
        assert log.final == {}
    assert [d.action for d in read_decisions(tmp_path / "l.jsonl")] == [
        "accept", "not_visible", "undo", "undo"]


def test_a_torn_last_line_is_dropped_and_cut_before_the_next_append(tmp_path):
    path = tmp_path / "l.jsonl"
    with CorrectionsLog(path, reviewer="ana") as log:
        log.record("s1", "accept", box=A)
    with open(path, "ab") as f:
        f.write(b'{"sample_id": "s2", "act')  # killed mid-write
    assert [d.sample_id for d in read_decisions(path)] == ["s1"]
    with CorrectionsLog(path, reviewer="ana") as log:
        assert list(log.final) == ["s1"]
        log.record("s3", "accept", box=B)
    assert [d.sample_id for d in read_decisions(path)] == ["s1", "s3"]


def test_a_corrupt_line_inside_the_log_is_named(tmp_path):
    path = tmp_path / "l.jsonl"
    path.write_text(_d("s1", "accept", A).model_dump_json() + "\nnot json\n"
                    + _d("s2", "accept", A).model_dump_json() + "\n")
    with pytest.raises(CorrectionsLogError, match=r"l.jsonl:2 is not a review decision"):
        read_decisions(path)


def test_one_writer_at_a_time_and_a_reviewer_is_needed(tmp_path):
    path = tmp_path / "l.jsonl"
    with CorrectionsLog(path, reviewer="ana"):
        with pytest.raises(CorrectionsLogError, match="in use by another review"):
            CorrectionsLog(path, reviewer="bo")
    with pytest.raises(CorrectionsLogError, match="reviewer"):
        CorrectionsLog(path, reviewer=" ")
    with pytest.raises(CorrectionsLogError, match="is a directory"):
        CorrectionsLog(tmp_path, reviewer="ana")


def test_the_default_log_lives_beside_reviewed(tmp_path):
    assert default_log_path(tmp_path / "reviewed") == tmp_path / "reviewed.corrections.jsonl"
    assert read_decisions(tmp_path / "missing.jsonl") == []


@pytest.mark.parametrize(("decision", "changed"), [
    (_d("s", "accept", A), False), (_d("s", "edit", A), False), (_d("s", "choose", B), True),
    (_d("s", "reject"), True), (_d("s", "not_visible"), True),
])
def test_changed_by(decision, changed):
    assert changed_by(decision, A) is changed

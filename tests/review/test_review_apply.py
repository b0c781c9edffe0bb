import pytest

from ovla_data.errors import ShardSetError
from ovla_data.records import Box
from ovla_data.review import apply as apply_module
from ovla_data.review.apply import apply_decisions
from ovla_data.review.errors import ReviewError
from ovla_data.review.log import CorrectionsLog
from ovla_data.shards import ShardReader
from ovla_data.validate import validate_shard_set

from review_rows import SECOND, TOP, make_robot_row, standard_rows, write_set

EDITED = Box(x1=10, y1=10, x2=40, y2=30)


def _by_id(path):
    return {r.sample_id: r for r in ShardReader(path).iter_records()}


def _decide(log_path, rows):
    """accept row 0, choose SECOND on row 1, edit row 3, reject row 2, not visible row 5."""
    with CorrectionsLog(log_path, reviewer="ana") as log:
        log.record(rows[0].sample_id, "accept", box=TOP, replaced=TOP)
        log.record(rows[1].sample_id, "choose", box=SECOND, candidate=1, replaced=TOP)
        log.record(rows[3].sample_id, "edit", box=EDITED, replaced=TOP)
        log.record(rows[2].sample_id, "reject", replaced=TOP, reason="not an apple")
        log.record(rows[5].sample_id, "not_visible", replaced=TOP)
    return log_path


def test_reviewed_rows_get_human_boxes_and_statuses(annotated, tmp_path):
    rows = standard_rows()
    log = _decide(tmp_path / "r.jsonl", rows)
    out = tmp_path / "reviewed"
    summary = apply_decisions(annotated, log, out, command="test")
    assert validate_shard_set(out).ok
    got = _by_id(out)
    assert summary.rows_in == 6 and summary.rows_out == 5 and summary.excluded == 1
    assert rows[2].sample_id not in got, "a rejected row was kept"
    accepted, chosen, edited = got[rows[0].sample_id], got[rows[1].sample_id], \
        got[rows[3].sample_id]
    assert accepted.status == "accepted" and accepted.box == TOP
    assert accepted.provenance.source == "human" and accepted.provenance.reviewer == "ana"
    assert accepted.provenance.decided_at and accepted.provenance.replaced == TOP
    assert accepted.provenance.detector == "fixed" and accepted.provenance.score == 0.4
    assert chosen.status == "corrected" and chosen.box == SECOND
    assert chosen.provenance.score == pytest.approx(0.1)  # the chosen candidate's score
    assert edited.status == "corrected" and edited.box == EDITED
    assert edited.provenance.score is None and edited.provenance.replaced == TOP
    hidden = got[rows[5].sample_id]
    assert hidden.status == "not_visible" and hidden.box is None
    untouched = got[rows[4].sample_id]
    assert untouched.status == "needs_review" and untouched.provenance is None
    assert summary.needs_review == 1
    manifest = ShardReader(out).manifest
    assert manifest.parents[0].path == str(annotated.resolve())
    info = manifest.info["review"]
    assert info["decided"] == 5 and info["reviewers"] == ["ana"] and info["log_sha256"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_rejected_rows_can_be_kept_flagged(annotated, tmp_path):
    rows = standard_rows()
    log = _decide(tmp_path / "r.jsonl", rows)
    summary = apply_decisions(annotated, log, tmp_path / "kept", keep_rejected=True)
    kept = _by_id(tmp_path / "kept")[rows[2].sample_id]
    assert summary.rows_out == 6 and summary.excluded == 0
    assert kept.status == "rejected" and kept.box is None
    assert kept.reasons[-1] == "rejected: not an apple"


def test_reannotating_never_overwrites_a_human_decision(annotated, tmp_path):
    rows = standard_rows()
    log = _decide(tmp_path / "r.jsonl", rows)
    moved = Box(x1=0, y1=0, x2=8, y2=8)
    again = [r.model_copy(update={"box": moved, "status": "auto", "reasons": []}) for r in rows]
    reannotated = write_set(tmp_path / "annotated-again", again[::-1])
    apply_decisions(reannotated, log, tmp_path / "reviewed")
    got = _by_id(tmp_path / "reviewed")
    assert got[rows[3].sample_id].box == EDITED
    assert got[rows[0].sample_id].box == TOP, "the accepted box followed the new detector"
    assert got[rows[0].sample_id].status == "corrected"  # it now differs from the model's
    assert got[rows[4].sample_id].box == moved, "an undecided row lost its new model box"


def test_an_apply_rewrites_its_own_output_but_nothing_else(annotated, tmp_path,
                                                           shard_set_factory):
    rows = standard_rows()
    log = _decide(tmp_path / "r.jsonl", rows)
    out = tmp_path / "reviewed"
    apply_decisions(annotated, log, out)
    apply_decisions(annotated, log, out)  # the second run replaces the first
    with pytest.raises(ReviewError, match="is the annotated set itself"):
        apply_decisions(annotated, log, annotated)
    other = shard_set_factory(2)
    with pytest.raises(ShardSetError, match="pass --overwrite"):
        apply_decisions(annotated, log, other)
    apply_decisions(annotated, log, other, overwrite=True)
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "cat.jpg").write_bytes(b"x")
    with pytest.raises(ShardSetError, match="is not a shard set"):
        apply_decisions(annotated, log, foreign, overwrite=True)


def test_a_failed_apply_leaves_the_previous_reviewed_set_whole(annotated, tmp_path,
                                                               monkeypatch):
    rows = standard_rows()
    log = _decide(tmp_path / "r.jsonl", rows)
    out = tmp_path / "reviewed"
    apply_decisions(annotated, log, out)
    before = {p.name: p.read_bytes() for p in out.glob("*.parquet")}
    calls = []

    def failing(record, decision):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("disk full")
        return real(record, decision)

    real = apply_module.decided_row
    monkeypatch.setattr(apply_module, "decided_row", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        apply_decisions(annotated, log, out)
    assert {p.name: p.read_bytes() for p in out.glob("*.parquet")} == before
    assert validate_shard_set(out).ok
    monkeypatch.setattr(apply_module, "decided_row", real)
    apply_decisions(annotated, log, out)  # and the next apply cleans up after it
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_robot_steps_apply_with_box_origin(tmp_path):
    rows = [make_robot_row(0, f) for f in range(2)]
    path = write_set(tmp_path / "robot", rows)
    with CorrectionsLog(tmp_path / "r.jsonl", reviewer="ana") as log:
        log.record(rows[0].sample_id, "not_visible", replaced=rows[0].box)
        log.record(rows[1].sample_id, "edit", box=Box(x1=1, y1=1, x2=9, y2=9))
        log.record("not-in-this-set", "accept", box=TOP)
    summary = apply_decisions(path, tmp_path / "r.jsonl", tmp_path / "reviewed")
    got = _by_id(tmp_path / "reviewed")
    assert got[rows[0].sample_id].box_origin == "none" and got[rows[0].sample_id].box is None
    assert got[rows[1].sample_id].status == "corrected"
    assert summary.unmatched == 1 and validate_shard_set(tmp_path / "reviewed").ok

"""Robot episodes in review: keyframes first, the keyframe strip, re-propagation at apply."""

import numpy as np
import pytest

from ovla_data.records import Box
from ovla_data.review.apply import apply_decisions
from ovla_data.review.log import CorrectionsLog
from ovla_data.review.queue import QueueSpec, SampleLoader, build_queue, covered
from ovla_data.review.viewer import ReviewViewer, read_rrd, rrd_boxes
from ovla_data.shards import ShardReader

from review_rows import KEYFRAME_BOXES, make_episode, write_set

EDITED = (8.0, 6.0, 16.0, 14.0)
"""The reviewer's box for keyframe 5 (the model's is wrong)."""
EDIT_SCRIPT = "edit 8 6 16 14\naccept\naccept\n"  # the queue shows keyframes 5, 9, 0


def _by_frame(path, episode="episode_000000"):
    return {r.frame_index: r for r in ShardReader(path).iter_records()
            if r.episode_id == episode}


def _xyxy(box):
    return None if box is None else [box.x1, box.y1, box.x2, box.y2]


@pytest.fixture
def episode(tmp_path):
    """Episode 0 to review (keyframes 0, 5, 9; 5 wrong) and an auto-accepted episode 1."""
    rows = make_episode(0) + make_episode(1, status="auto")
    return write_set(tmp_path / "robot", rows)


def test_the_queue_takes_keyframes_first_then_the_steps_between(episode):
    queue = build_queue(ShardReader(episode), QueueSpec())
    assert [it.frame_index for it in queue] == [5, 9, 0, 1, 2, 3, 4, 6, 7, 8]
    assert [it.keyframe for it in queue[:4]] == [True, True, True, False]
    assert queue[0].keyframes.frames == (0, 5, 9)
    assert queue[3].keyframes.around(3) == (0, 1)  # keyframes 0 and 5


def test_episodes_stay_together_in_the_queue(tmp_path):
    rows = make_episode(0) + make_episode(1, scores={0: 0.1, 5: 0.9, 9: 0.9})
    queue = build_queue(ShardReader(write_set(tmp_path / "two", rows)), QueueSpec())
    episodes = [it.episode_id[-1] for it in queue]
    assert episodes == ["1"] * 10 + ["0"] * 10
    assert [it.frame_index for it in queue[:3]] == [0, 5, 9]


def test_a_step_between_is_covered_once_both_keyframes_beside_it_agree(episode, tmp_path):
    queue = build_queue(ShardReader(episode), QueueSpec())
    step3, step7 = (next(it for it in queue if it.frame_index == f) for f in (3, 7))
    ids = {it.frame_index: it.sample_id for it in queue if it.keyframe}
    with CorrectionsLog(tmp_path / "c.jsonl", reviewer="ana") as log:
        log.record(ids[5], "edit", box=Box.from_xyxy(EDITED))
        assert not covered(step3, log.final) and not covered(step7, log.final)
        log.record(ids[9], "not_visible")
        assert not covered(step7, log.final), "visible at 5, not at 9: someone must look"
        log.record(ids[9], "accept", box=Box.from_xyxy(KEYFRAME_BOXES[9]))
        assert covered(step7, log.final) and not covered(step3, log.final)
        log.record(ids[0], "reject")
        assert covered(step3, log.final), "as apply does: a rejected keyframe is not fixed, " \
            "so 5 alone is beside 3 and its box is carried back"


def test_reviewing_the_keyframes_settles_the_episode(episode, run_script):
    summary, _, out = run_script(episode, EDIT_SCRIPT)
    assert summary.decided == summary.queue == 10 and not summary.quit
    assert summary.this_session == 3
    assert "episode episode_000000 · keyframes 0 [5] 9 · 5 is a keyframe" in out
    assert "keyframes 0 5✓ [9]" in out
    assert "[4/10]" not in out, "a propagated step was shown although both keyframes agree"


def test_apply_interpolates_from_the_fixed_keyframe(episode, run_script, tmp_path):
    _, log, _ = run_script(episode, EDIT_SCRIPT)
    summary = apply_decisions(episode, log, tmp_path / "reviewed")
    steps = _by_frame(tmp_path / "reviewed")
    expected = {
        1: [3.2, 2.8, 11.2, 10.8], 2: [4.4, 3.6, 12.4, 11.6], 3: [5.6, 4.4, 13.6, 12.4],
        4: [6.8, 5.2, 14.8, 13.2],  # keyframe 0 (2 2 10 10) to the edited 5 (8 6 16 14)
        6: [9.0, 6.0, 17.0, 14.0], 7: [10.0, 6.0, 18.0, 14.0], 8: [11.0, 6.0, 19.0, 14.0],
    }  # the edited 5 to keyframe 9 (12 6 20 14)
    for t, xyxy in expected.items():
        row = steps[t]
        np.testing.assert_allclose(_xyxy(row.box), xyxy, atol=1e-9, err_msg=f"step {t}")
        assert (row.status, row.box_origin, row.keyframe) == ("auto", "propagated", False)
        assert row.provenance.source == "model" and row.provenance.detector == "propagation"
        assert row.provenance.reviewer == "ana" and row.provenance.replaced is not None
        pair = "0, 5" if t < 5 else "5, 9"
        assert f"propagated from reviewed keyframes {pair}" in row.reasons
    assert _xyxy(steps[5].box) == list(EDITED) and steps[5].status == "corrected"
    assert steps[0].status == steps[9].status == "accepted"
    assert summary.propagated == {"auto": 7} and summary.needs_review == 0


def test_an_episode_nobody_decided_is_written_as_annotated(episode, run_script, tmp_path):
    _, log, _ = run_script(episode, EDIT_SCRIPT)
    apply_decisions(episode, log, tmp_path / "reviewed")
    before = {r.sample_id: r for r in ShardReader(episode).iter_records()}
    for row in ShardReader(tmp_path / "reviewed").iter_records():
        if row.episode_id == "episode_000001":
            assert row == before[row.sample_id]


def test_a_decided_step_between_keyframes_acts_as_a_keyframe(episode, tmp_path):
    rows = {r.frame_index: r for r in make_episode(0)}
    with CorrectionsLog(tmp_path / "c.jsonl", reviewer="ana") as log:
        log.record(rows[2].sample_id, "edit", box=Box(x1=6, y1=4, x2=14, y2=12))
    apply_decisions(episode, tmp_path / "c.jsonl", tmp_path / "reviewed")
    got = _by_frame(tmp_path / "reviewed")
    np.testing.assert_allclose(_xyxy(got[1].box), [4, 3, 12, 11])  # between 0 and 2
    np.testing.assert_allclose(_xyxy(got[3].box), [32 / 3, 22 / 3, 58 / 3, 46 / 3])
    np.testing.assert_allclose(_xyxy(got[4].box), [46 / 3, 32 / 3, 74 / 3, 56 / 3])
    assert {got[t].status for t in (1, 3, 4)} == {"needs_review"}, "0 and 5 are undecided"
    assert got[7] == rows[7], "between two model keyframes nothing changes"


def test_not_visible_keyframes_leave_no_stale_box(episode, run_script, tmp_path):
    # 5 and 9 not visible, 0 accepted; then the steps between 0 and 5 come up (the object
    # leaves somewhere there): 1 and 2 boxed, 3 not visible, which settles 4 (between two
    # not-visible steps, as apply has it); 6-8 are never shown
    script = "n\nn\naccept\nedit 3 3 11 11\nedit 4 4 12 12\nn\n"
    summary, log, out = run_script(episode, script)
    assert summary.decided == 10 and not summary.quit and summary.this_session == 6
    assert "step 1 is propagated from 0 and 5" in out and "step 6 is" not in out
    apply_decisions(episode, log, tmp_path / "reviewed")
    got = _by_frame(tmp_path / "reviewed")
    for t in (3, 4, 5, 6, 7, 8, 9):
        assert got[t].box is None and got[t].box_origin == "none", t
        assert got[t].status == ("not_visible" if t in (3, 5, 9) else "auto"), t
    assert [_xyxy(got[t].box) for t in (0, 1, 2)] == [[2, 2, 10, 10], [3, 3, 11, 11],
                                                      [4, 4, 12, 12]]
    assert got[7].provenance.detector == "propagation" and got[3].provenance.source == "human"


def test_without_the_steps_in_between_the_visibility_change_stays_to_review(episode,
                                                                              tmp_path):
    rows = {r.frame_index: r for r in make_episode(0)}
    with CorrectionsLog(tmp_path / "c.jsonl", reviewer="ana") as log:
        log.record(rows[0].sample_id, "accept", box=rows[0].box)
        log.record(rows[5].sample_id, "not_visible")
        log.record(rows[9].sample_id, "accept", box=rows[9].box)
    summary = apply_decisions(episode, tmp_path / "c.jsonl", tmp_path / "reviewed")
    got = _by_frame(tmp_path / "reviewed")
    for t in (1, 2, 3, 4, 6, 7, 8):
        assert got[t].box is None and got[t].box_origin == "none", t
        assert got[t].status == "needs_review" and "visibility_change" in got[t].reasons, t
    assert summary.propagated == {"needs_review": 7} and summary.needs_review == 7


def test_a_spot_checked_auto_episode_is_corrected_around_the_edit(tmp_path):
    rows = make_episode(0, status="auto")
    path = write_set(tmp_path / "auto", rows)
    with CorrectionsLog(tmp_path / "c.jsonl", reviewer="ana") as log:
        log.record(rows[5].sample_id, "edit", box=Box.from_xyxy(EDITED))
    apply_decisions(path, tmp_path / "c.jsonl", tmp_path / "reviewed")
    got = _by_frame(tmp_path / "reviewed")
    np.testing.assert_allclose(_xyxy(got[7].box), [10, 6, 18, 14])
    assert {got[t].status for t in (1, 2, 3, 4, 6, 7, 8)} == {"auto"}
    assert {got[t].provenance.detector for t in (1, 2, 3, 4, 6, 7, 8)} == {"propagation"}
    assert got[0].status == got[9].status == "auto"


def test_the_viewer_shows_the_episode_keyframes_once_with_their_boxes(episode, run_script,
                                                                       tmp_path):
    rrd = tmp_path / "episode.rrd"
    viewer = ReviewViewer.open("save", save=rrd)
    try:
        run_script(episode, EDIT_SCRIPT, viewer=viewer)
    finally:
        viewer.close()
    rows = read_rrd(rrd)
    for frame in (0, 5, 9):
        images = rows[f"/episode/keyframes/{frame}"]
        assert len(images) == 1, "keyframe images are logged once per episode"
        assert images[0]["EncodedImage:media_type"] == ["image/jpeg"]
        assert images[0]["frame"] == frame
    boxes = rrd_boxes(rrd, "/episode/keyframes/5/box")
    assert [b.labels for b in boxes] == [["5 model"], ["5 edited"], ["5 edited"]]
    np.testing.assert_allclose(boxes[0].xyxy, [KEYFRAME_BOXES[5]])
    np.testing.assert_allclose(boxes[1].xyxy, [EDITED])
    first = rrd_boxes(rrd, "/episode/keyframes/0/box")
    np.testing.assert_allclose(first[0].xyxy, [KEYFRAME_BOXES[0]])
    assert first[-1].labels == ["0 accepted"]
    assert "keyframes 0 **5** 9" in rows["/prompt"][0]["TextDocument:text"][0]


def test_the_loader_reads_the_keyframes_once_per_episode(episode, monkeypatch):
    reader = ShardReader(episode)
    queue = build_queue(reader, QueueSpec(mode="all"))
    loader = SampleLoader(reader, queue)
    reads = []
    real = reader.read_row_group
    monkeypatch.setattr(reader, "read_row_group", lambda f, g, columns=None: reads.append(
        (f, g)) or real(f, g, columns))
    samples = [loader(k) for k in range(len(queue))]
    groups = {reader.locate(i)[:2] for i in range(len(reader))}
    assert sorted(reads) == sorted(groups), "every row group read once, keyframes included"
    by_episode = {}
    for sample in samples:
        by_episode.setdefault(sample.item.episode_id, set()).add(id(sample.keyframes))
    assert len(by_episode) == 2 and all(len(v) == 1 for v in by_episode.values()), \
        "the keyframes are loaded once per episode"
    assert [k.frame_index for k in samples[0].keyframes] == [0, 5, 9]
    kf5 = next(k for k in samples[0].keyframes if k.frame_index == 5)
    assert kf5.view.name == "right" and kf5.view.data[:2] == b"\xff\xd8"
    assert _xyxy(kf5.box) == list(KEYFRAME_BOXES[5])


def test_the_session_skips_exactly_what_apply_settles(episode, tmp_path):
    queue = build_queue(ShardReader(episode), QueueSpec(mode="all"))
    by_frame = {it.frame_index: it for it in queue if it.episode_id.endswith("0")}
    with CorrectionsLog(tmp_path / "c.jsonl", reviewer="ana") as log:
        log.record(by_frame[2].sample_id, "not_visible")
        log.record(by_frame[0].sample_id, "accept", box=Box.from_xyxy(KEYFRAME_BOXES[0]))
        log.record(by_frame[5].sample_id, "accept", box=Box.from_xyxy(KEYFRAME_BOXES[5]))
        skipped = {f for f, it in by_frame.items() if covered(it, log.final)}
    apply_decisions(episode, tmp_path / "c.jsonl", tmp_path / "reviewed")
    got = _by_frame(tmp_path / "reviewed")
    settled = {f for f, row in got.items() if f not in (0, 2, 5) and row.status != "needs_review"}
    assert skipped == settled
    assert {1, 3, 4} & skipped == set(), "visible on one side, not on the other"
    assert got[1].status == got[3].status == "needs_review"

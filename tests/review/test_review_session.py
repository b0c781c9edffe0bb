import io
import os
import sys
from contextlib import ExitStack as DoesNotRaise

import pytest

from ovla_data.records import Box
from ovla_data.review.errors import CommandError
from ovla_data.review.log import CorrectionsLog, read_decisions
from ovla_data.review.queue import QueueSpec, build_queue, load_sample
from ovla_data.review.session import (
    Command,
    KeyDecider,
    ReviewSession,
    TruthDecider,
    parse_command,
)
from ovla_data.shards import ShardReader

from review_rows import SECOND, TOP, TRUTH, make_robot_row, write_set


@pytest.mark.parametrize(("line", "expected", "raises"), [
    ("accept", Command("accept", text="accept"), DoesNotRaise()),
    ("  a  ", Command("accept", text="a"), DoesNotRaise()),
    ("2", Command("choose", candidate=2, text="2"), DoesNotRaise()),
    ("choose 3", Command("choose", candidate=3, text="choose 3"), DoesNotRaise()),
    ("edit 10 20 30.5 40", Command("edit", box=(10, 20, 30.5, 40), text="edit 10 20 30.5 40"),
     DoesNotRaise()),
    ("e 10,20,30,40", Command("edit", box=(10, 20, 30, 40), text="e 10,20,30,40"),
     DoesNotRaise()),
    ("x1-4 y2+3", Command("nudge", nudges=((0, -4), (3, 3)), text="x1-4 y2+3"), DoesNotRaise()),
    ("nudge left -2", Command("nudge", nudges=((0, -2),), text="nudge left -2"), DoesNotRaise()),
    ("reject not an apple", Command("reject", reason="not an apple", text="reject not an apple"),
     DoesNotRaise()),
    ("not-visible", Command("not_visible", text="not-visible"), DoesNotRaise()),
    ("# a comment", None, DoesNotRaise()),
    ("", None, DoesNotRaise()),
    ("zoom", None, pytest.raises(CommandError, match="unknown command 'zoom'")),
    ("choose 0", None, pytest.raises(CommandError, match="candidate number from 1")),
    ("edit 1 2 3", None, pytest.raises(CommandError, match="x1 y1 x2 y2")),
    ("skip 3", None, pytest.raises(CommandError, match="takes no arguments")),
])
def test_parse_command(line, expected, raises):
    with raises:
        assert parse_command(line) == expected


def _actions(log):
    return [(d.sample_id, d.action) for d in read_decisions(log)]


def test_a_scripted_session_logs_every_kind_of_decision(annotated, run_script):
    queue = build_queue(ShardReader(annotated), QueueSpec())
    ids = [item.sample_id for item in queue]  # rows 4 (no detection), 1, 3, 0
    with pytest.raises(CommandError, match="script line 1: nothing to accept"):
        run_script(annotated, "accept")  # row 4 has no box to accept
    summary, log, out = run_script(annotated, "\n".join([
        "edit 10 10 40 30",    # row 4
        "2",                   # row 1: candidate 2
        "x1-2 x2+3",           # row 3: a draft...
        "y1+1",
        "a",                   # ...saved as an edit
        "back",                # row 3 again
        "reject blurry",       # changes its decision
        "undo",                # takes the reject back: row 3 is edited again
        "s",                   # skip row 3 (decided) -> row 0
        "n",                   # row 0 not visible
    ]))
    final = {d.sample_id: d for d in read_decisions(log)}
    assert _actions(log) == [(ids[0], "edit"), (ids[1], "choose"), (ids[2], "edit"),
                             (ids[2], "reject"), (ids[2], "undo"), (ids[3], "not_visible")]
    assert final[ids[0]].box == Box(x1=10, y1=10, x2=40, y2=30) and final[ids[0]].replaced is None
    assert final[ids[1]].candidate == 1 and final[ids[1]].box == SECOND
    edited = read_decisions(log)[2]
    assert edited.box == Box(x1=TOP.x1 - 2, y1=TOP.y1 + 1, x2=TOP.x2 + 3, y2=TOP.y2)
    assert edited.replaced == TOP and edited.reviewer == "ana"
    assert summary.decided == 4 and summary.left == 0 and summary.undone == 1
    assert summary.actions == {"edit": 2, "choose": 1, "reject": 1, "not_visible": 1}
    assert "draft: 14 13 51 36" in out and "[1/4]" in out and "decisions/min" in out
    assert len(summary.latencies) >= 4 and all(t >= 0 for t in summary.latencies)


@pytest.mark.parametrize(("script", "message"), [
    ("choose 3", "script line 1: no candidate 3: this sample has 0"),
    ("edit 0 0 100 10", "script line 1: .* outside the 64x48 image"),
    ("\n# why\nedit 30 10 10 20", "script line 3: .* x1 > x2"),
    ("x1+5", "script line 1: no box to nudge"),
    ("frobnicate", "script line 1: unknown command"),
])
def test_bad_decisions_in_a_script_are_errors_that_name_the_line(annotated, run_script,
                                                                  script, message):
    with pytest.raises(CommandError, match=message):
        run_script(annotated, script)


def test_a_rerun_resumes_after_the_last_decision_and_revisits_skips(annotated, run_script):
    queue = build_queue(ShardReader(annotated), QueueSpec())
    ids = [item.sample_id for item in queue]
    first, log, _ = run_script(annotated, "edit 1 1 9 9\nskip\naccept\nquit\n")
    assert first.quit and first.decided == 2 and first.skipped == 1
    second, _, out = run_script(annotated, "accept\naccept\n", log=log)
    assert second.decided_before == 2
    assert out.index("[4/4] apple") < out.index("[2/4] pear"), "did not resume at row 4"
    assert _actions(log)[2:] == [(ids[3], "accept"), (ids[1], "accept")]
    assert second.decided == 4
    third, _, out = run_script(annotated, "accept\n", log=log)
    assert "every sample of the queue is decided" in out and third.this_session == 0


def test_the_truth_decider_accepts_good_boxes_and_fixes_the_rest(annotated, run_script):
    reader = ShardReader(annotated)
    queue = build_queue(reader, QueueSpec(mode="all"))
    decider = TruthDecider()
    commands = {item.index: decider.next_command(load_sample(reader, queue, k))
                for k, item in enumerate(queue)}
    assert commands[0].action == "accept"            # TOP vs TRUTH: IoU 0.9
    assert commands[1].action == "not_visible"       # truth: not in view
    assert commands[3].action == "edit" and commands[3].box == SECOND.xyxy()
    assert commands[4].action == "edit" and commands[4].box == TRUTH.xyxy()  # no detection


def test_the_summary_counts_spot_checks_the_reviewer_changed(tmp_path, run_script):
    from review_rows import make_row

    rows = [make_row(0, score=0.1)] + [make_row(i, status="auto", score=0.9)
                                       for i in range(1, 5)]
    path = write_set(tmp_path / "spot", rows)
    spec = QueueSpec(sample_accepted=0.5, seed=1)
    queue = build_queue(ShardReader(path), spec)
    script = "\n".join("reject" if item.spot_check and k == min(
        j for j, it in enumerate(queue) if it.spot_check) else "accept"
        for k, item in enumerate(queue))
    summary, _, _ = run_script(path, script, spec=spec)
    assert summary.spot_checks == 2 and summary.spot_decided == 2 and summary.spot_changed == 1


def test_robot_steps_are_reviewed_like_images(tmp_path, run_script):
    path = write_set(tmp_path / "robot", [make_robot_row(0, f) for f in range(2)])
    summary, log, out = run_script(path, "accept\nedit 2 2 30 20\n")
    assert summary.decided == 2 and "camera right" in out and "32x24" in out
    assert [d.action for d in read_decisions(log)] == ["accept", "edit"]


def test_keyboard_interrupt_quits_with_every_decision_kept(annotated, tmp_path):
    reader = ShardReader(annotated)
    queue = build_queue(reader, QueueSpec())

    class Impatient(TruthDecider):
        calls = 0

        def next_command(self, sample):
            self.calls += 1
            if self.calls == 3:
                raise KeyboardInterrupt
            return super().next_command(sample)

    with CorrectionsLog(tmp_path / "k.jsonl", reviewer="ana") as log:
        out = io.StringIO()
        summary = ReviewSession(queue, lambda k: load_sample(reader, queue, k), log,
                                Impatient(), out=out).run()
    assert summary.quit and summary.decided == 2 and "interrupted" in out.getvalue()
    assert len(read_decisions(tmp_path / "k.jsonl")) == 2


@pytest.mark.skipif(sys.platform == "win32", reason="needs a pseudo-terminal")
def test_single_keys_on_a_terminal(annotated):
    import pty

    reader = ShardReader(annotated)
    queue = build_queue(reader, QueueSpec())
    sample = load_sample(reader, queue, 1)
    master, slave = pty.openpty()
    out = io.StringIO()
    with os.fdopen(slave, "r", closefd=True) as terminal:
        decider = KeyDecider(terminal, out)
        for keys, expected in [
            (b"a", Command("accept", text="a")),
            (b"2", Command("choose", candidate=2, text="2")),
            (b"z n", Command("not_visible", text="n")),
            (b"e10 20 30 40\n", Command("edit", box=(10, 20, 30, 40), text="edit 10 20 30 40")),
            (b"ex1-3\nq", Command("nudge", nudges=((0, -3),), text="edit x1-3")),
            (b"", Command("quit", text="q")),  # typed ahead
            (b"e1 2 3 45\x7f\x7f4\r", Command("edit", box=(1, 2, 3, 4), text="edit 1 2 3 4")),
        ]:
            if keys:
                os.write(master, keys)
            assert decider.next_command(sample) == expected
        decider.close()
    os.close(master)
    assert "'z' is not a key here" in out.getvalue()


def test_until_boxed_stops_at_the_first_box_and_one_decider_serves_two_passes(annotated,
                                                                              tmp_path):
    from ovla_data.review import review
    from ovla_data.review.log import final_decisions
    from ovla_data.review.session import LineDecider

    decider = LineDecider(io.StringIO("reject\naccept\nreject\nreject\nreject\n"), "script")
    log = tmp_path / "log.jsonl"
    first = review(annotated, tmp_path / "reviewed", log_path=log, decider=decider,
                   apply=False, until_boxed=True, reviewer="ana", stdout=io.StringIO())
    actions = [d.action for d in final_decisions(log).values()]
    assert sorted(actions) == ["accept", "reject"] and first.session.this_session == 2
    second = review(annotated, tmp_path / "reviewed", log_path=log, decider=decider,
                    reviewer="ana", stdout=io.StringIO())
    actions = sorted(d.action for d in final_decisions(log).values())
    assert actions.count("accept") == 1, "the second pass re-read the script from its start"
    assert second.applied is not None and second.session.this_session >= 1

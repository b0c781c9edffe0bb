import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from ovla_data.annotate import annotate
from ovla_data.capture.sim.images import capture_sim_images
from ovla_data.capture.sim.rig import load_rig
from ovla_data.records import AnnotatedImage, Box, Candidate, Provenance
from ovla_data.review.log import read_decisions
from ovla_data.review.viewer import free_port, rrd_boxes
from ovla_data.shards import ShardReader, ShardWriter
from ovla_data.validate import validate_shard_set

from factories import make_captured
from helpers import invoke, run_cli


def invoke_with(*args: str, input: str = ""):
    """``invoke`` with text on stdin (the scripted decisions)."""
    from typer.testing import CliRunner

    from ovla_data.cli.app import app

    return CliRunner().invoke(app, list(args), input=input)


@pytest.fixture(scope="module")
def sim_annotated(tmp_path_factory):
    """capture sim -> annotate --detector border, as a person would run them (tiny)."""
    root = tmp_path_factory.mktemp("cli-review")
    rig = load_rig()
    rig = rig.model_copy(update={"objects": rig.objects[:2]})
    capture_sim_images(root / "captures", rig, images_per_object=2, seed=0, size=(96, 72),
                       workers=1)
    annotate(root / "captures", root / "annotated", detector="border", use_cache=False,
             workers=1, command="test")
    return root / "annotated"


def _review_set(path, n=8):
    box = Box(x1=16, y1=12, x2=48, y2=36)
    rows = []
    for i in range(n):
        base = make_captured(i)
        rows.append(AnnotatedImage(
            **base.model_dump(), candidates=[Candidate(box=box, score=0.1 + i / 100,
                                                       query="apple")],
            box=box, provenance=Provenance(source="model", detector="fixed", score=0.1),
            status="needs_review", reasons=["low_score"]))
    with ShardWriter(path, AnnotatedImage, command="test", row_group_rows=4) as writer:
        writer.write_many(rows)
    return path


def test_review_a_sim_border_set_end_to_end_served_on_localhost(sim_annotated, tmp_path):
    out, rrd = tmp_path / "reviewed", tmp_path / "audit.rrd"
    port, web_port = free_port(), free_port()
    result = invoke("review", str(sim_annotated), "--out", str(out), "--queue", "all",
                    "--scripted", "truth", "--viewer", "serve", "--port", str(port),
                    "--web-port", str(web_port), "--save", str(rrd), "--reviewer", "demo")
    assert result.exit_code == 0, result.output
    assert f"viewer: http://127.0.0.1:{web_port}/?url=" in result.output
    assert "4/4 of the queue decided" in result.output and "wrote 4 rows" in result.output
    assert validate_shard_set(out).ok
    rows = list(ShardReader(out).iter_records())
    assert all(r.status in ("accepted", "corrected", "not_visible") for r in rows)
    assert all(r.provenance.source == "human" and r.provenance.reviewer == "demo" for r in rows)
    for row in rows:  # the truth decider fixed every box the border detector got wrong
        if row.truth.modal is not None:
            assert row.box == row.truth.modal or row.status == "accepted"
    decided = [b for b in rrd_boxes(rrd, "/image/decision") if len(b.xyxy)]
    assert len(decided) == 4
    report = invoke("eval", str(sim_annotated), "--truth", str(out), "--out",
                    str(tmp_path / "eval"))
    assert report.exit_code == 0, report.output


def test_save_writes_the_rrd_beside_reviewed_by_default(tmp_path):
    annotated = _review_set(tmp_path / "annotated", n=2)
    out = tmp_path / "reviewed"
    result = invoke("review", str(annotated), "--out", str(out), "--viewer", "save",
                    "--scripted", "truth")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "reviewed.review.rrd").stat().st_size > 0
    custom = invoke("review", str(annotated), "--out", str(out), "--viewer",
                    f"save={tmp_path / 'mine.rrd'}", "--scripted", "truth")
    assert custom.exit_code == 0 and (tmp_path / "mine.rrd").is_file()


def _robot_episode(path):
    """One robot episode of 6 steps: keyframes 0 (right) and 5 (wrong, reviewed first), 1-4
    propagated."""
    import numpy as np

    from ovla_data.annotate_robot import propagate
    from ovla_data.records import AnnotatedRobotStep

    from factories import make_robot_step

    keys = {0: np.array([2.0, 2.0, 10.0, 10.0]), 5: np.array([20.0, 12.0, 30.0, 22.0])}
    rows = []
    for t, (xyxy, origin) in enumerate(propagate(6, keys)):
        box = Box.from_xyxy(xyxy)
        rows.append(AnnotatedRobotStep(
            **make_robot_step(0, t).model_dump(), box=box, box_origin=origin,
            keyframe=t in keys, status="needs_review", reasons=["box_jump"],
            candidates=[Candidate(box=box, score=0.2 if t else 0.3, query="apple")]
            if t in keys else [],
            provenance=Provenance(source="model", detector="fixed", prompt="apple")))
    with ShardWriter(path, AnnotatedRobotStep, command="test") as writer:
        writer.write_many(rows)
    return path


def test_a_reviewed_keyframe_re_propagates_the_steps_before_it(tmp_path):
    annotated = _robot_episode(tmp_path / "robot")
    out = tmp_path / "reviewed"
    result = invoke_with("review", str(annotated), "--out", str(out), "--scripted", "-",
                         "--viewer", "none", input="edit 7 2 15 10\naccept\n")
    assert result.exit_code == 0, result.output
    assert "keyframes 0 [5] · 5 is a keyframe" in result.output
    assert "6/6 of the queue decided, 0 left" in result.output
    assert "re-propagated 4 robot steps from the reviewed keyframes (auto 4)" in \
        result.output
    boxes = {r.frame_index: r.box for r in ShardReader(out).iter_records()}
    assert [boxes[t].x1 for t in range(6)] == [2, 3, 4, 5, 6, 7]
    assert validate_shard_set(out).ok


def test_help_has_an_example():
    result = invoke("review", "--help")
    assert result.exit_code == 0 and "Example: ovla-data review" in result.output


@pytest.mark.parametrize(("args", "stdin", "message"), [
    (["--queue", "uncertain"], "", "unknown queue 'uncertain'"),
    (["--sample-accepted", "2"], "", "--sample-accepted must be a share"),
    (["--viewer", "window"], "", "unknown viewer 'window'"),
    (["--export", "xml", "q.xml"], "", "unknown export format 'xml'"),
    (["--apply", "--import", "x.csv"], "", "each run alone"),
    (["--scripted", "missing-script.txt"], "", "no such file"),
    (["--scripted", "-"], "accept\nfly away\n", "stdin line 2: unknown command 'fly away'"),
    (["--import", "missing.csv"], "", "no such file"),
])
def test_bad_input_is_a_one_line_error(tmp_path, args, stdin, message):
    annotated = _review_set(tmp_path / "annotated", n=3)
    result = invoke_with("review", str(annotated), "--out", str(tmp_path / "reviewed"),
                         "--viewer", "none", *args, input=stdin)
    assert result.exit_code == 2, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("ovla-data:")]
    assert len(errors) == 1 and message in errors[0], result.output
    assert not (tmp_path / "reviewed").exists()


def test_the_output_must_not_be_the_input_or_missing(tmp_path):
    annotated = _review_set(tmp_path / "annotated", n=2)
    same = invoke("review", str(annotated), "--out", str(annotated), "--scripted", "truth")
    assert same.exit_code == 2 and "is the annotated set itself" in same.output
    missing = invoke("review", str(tmp_path / "nope"), "--out", str(tmp_path / "r"))
    assert missing.exit_code == 2 and "no such shard set" in missing.output


def test_csv_export_fix_import_then_apply(tmp_path):
    annotated = _review_set(tmp_path / "annotated", n=3)
    out, csv_path = tmp_path / "reviewed", tmp_path / "queue.csv"
    exported = invoke("review", str(annotated), "--out", str(out), "--export", "csv",
                      str(csv_path))
    assert exported.exit_code == 0 and "exported 3 queue rows" in exported.output
    lines = csv_path.read_text().splitlines()
    lines[1] = lines[1].replace("16.0,12.0,48.0,36.0", "10,10,40,30")
    assert lines[2].endswith(",")  # the action column, empty
    lines[2] += "reject"
    csv_path.write_text("\n".join(lines) + "\n")
    imported = invoke("review", str(annotated), "--out", str(out), "--import", str(csv_path),
                      "--reviewer", "ana")
    assert imported.exit_code == 0, imported.output
    assert "logged accept 1, edit 1, reject 1" in imported.output
    assert "wrote 2 rows" in imported.output and "1 rejected left out" in imported.output
    kept = invoke("review", str(annotated), "--out", str(out), "--apply", "--keep-rejected")
    assert kept.exit_code == 0 and "wrote 3 rows" in kept.output
    statuses = sorted(r.status for r in ShardReader(out).iter_records())
    assert statuses == ["accepted", "corrected", "rejected"]


def _ovla_command():
    exe = shutil.which("ovla-data", path=os.path.dirname(sys.executable))
    return [exe] if exe else [sys.executable, "-c", "from ovla_data.cli.app import main; main()"]


def _accepts(port: int) -> bool:
    import socket

    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


def _wait_for_lines(path, count, process, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and len(path.read_text().splitlines()) >= count:
            return
        assert process.poll() is None, "the review ended before it was killed"
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {count} decisions")


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
def test_a_killed_review_resumes_where_it_stopped(tmp_path):
    annotated = _review_set(tmp_path / "annotated", n=8)
    out = tmp_path / "reviewed"
    log = tmp_path / "reviewed.corrections.jsonl"
    args = ["review", str(annotated), "--out", str(out), "--scripted", "-", "--viewer", "none",
            "--reviewer", "ana"]
    port, web_port = free_port(), free_port()
    served = ["--viewer", "serve", "--port", str(port), "--web-port", str(web_port)]
    with open(tmp_path / "first.txt", "w") as first_out:
        process = subprocess.Popen(_ovla_command() + args + served, stdin=subprocess.PIPE,
                                   stdout=first_out, stderr=subprocess.STDOUT, text=True)
        try:
            for k in range(1, 4):  # a person deciding slowly
                process.stdin.write("accept\n")
                process.stdin.flush()
                _wait_for_lines(log, k, process)
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=30)
        finally:
            if process.poll() is None:
                process.kill()
    assert process.returncode == -signal.SIGKILL
    assert len(read_decisions(log)) == 3 and not out.exists()
    if sys.platform.startswith("linux"):  # the served viewer went with it
        deadline = time.monotonic() + 10
        while _accepts(port) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _accepts(port), "a killed review left its viewer running"
    rerun = run_cli(*args, input="accept\n" * 5)
    assert rerun.returncode == 0, rerun.stderr
    assert "resuming: 3 of 8 already decided" in rerun.stdout
    assert rerun.stdout.index("[4/8]") < rerun.stdout.index("[8/8]")
    assert "[1/8]" not in rerun.stdout and "[3/8]" not in rerun.stdout
    decisions = read_decisions(log)
    assert len(decisions) == 8 and len({d.sample_id for d in decisions}) == 8
    rows = list(ShardReader(out).iter_records())
    assert len(rows) == 8 and all(r.status == "accepted" for r in rows)

"""``ovla-data preview``: contact sheets of image and robot shard sets, filters and errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ovla_data.report import ReportError, render_preview, sheet_size
from ovla_data.report.preview import (
    CANDIDATE_COLOR,
    KEYFRAME_COLOR,
    PROPAGATED_COLOR,
    STATUS_COLORS,
    TRUTH_COLOR,
    evenly,
)

from helpers import invoke, run_cli
from report_sets import EDIT, ROBOT_BOX, SECOND, TOP


def _read(path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, f"{path} is not a readable PNG"
    return image


def _is(image: np.ndarray, xy: tuple[int, int], color) -> bool:
    x, y = xy
    return tuple(int(v) for v in image[y, x]) == tuple(color)


def _count(image: np.ndarray, color) -> int:
    return int(np.all(image == np.asarray(color, np.uint8), axis=-1).sum())


def _one_line_error(result, text: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    assert lines[0].startswith("ovla-data: error: ") and text in lines[0]


def test_image_sheet_has_one_row_per_object(image_set, tmp_path):
    out = tmp_path / "sheet.png"
    result = invoke("preview", str(image_set), "--out", str(out), "--per-object", "4",
                    "--thumb", "128")
    assert result.exit_code == 0, result.output
    assert "3 rows (objects: apple, banana, pear)" in result.output
    sheet = _read(out)
    # apple has the most rows (3): three columns, one sheet row per object
    assert sheet.shape == (sheet_size(3, 3, 128)[1], sheet_size(3, 3, 128)[0], 3)
    assert sheet.std() > 30
    assert not list(tmp_path.glob(".*.tmp"))


def test_boxes_are_drawn_where_they_are(image_set, tmp_path):
    result = render_preview(image_set, tmp_path / "sheet.png", thumb=256)
    sheet = _read(result.path)
    assert result.groups == ("apple", "banana", "pear")
    assert (result.width, result.height) == sheet_size(3, 3, 256)
    cells = {c.sample_id: c for c in result.cells}
    assert len(cells) == 6 and [c.row for c in result.cells] == [0, 0, 0, 1, 2, 2]
    by_status = {(c.row, c.status): c for c in result.cells}
    auto = by_status[(0, "auto")]
    mid_y = (TOP.y1 + TOP.y2) / 2
    # the chosen box: thick, in its status's colour, on its left and right edges
    assert _is(sheet, auto.to_sheet(TOP.x1, mid_y), STATUS_COLORS["auto"])
    assert _is(sheet, auto.to_sheet(TOP.x2, mid_y), STATUS_COLORS["auto"])
    review = by_status[(0, "needs_review")]
    assert _is(sheet, review.to_sheet(TOP.x1, mid_y), STATUS_COLORS["needs_review"])
    # the second candidate: thin, yellow
    assert _is(sheet, auto.to_sheet(SECOND.x1, (SECOND.y1 + SECOND.y2) / 2), CANDIDATE_COLOR)
    corrected = by_status[(0, "corrected")]
    assert _is(sheet, corrected.to_sheet(EDIT.x2, (EDIT.y1 + EDIT.y2) / 2),
               STATUS_COLORS["corrected"])
    # banana has no box: nothing of a final box's colour in its thumbnail
    banana = by_status[(1, "needs_review")]
    patch = sheet[banana.y:banana.y + 256, banana.x:banana.x + 256]
    assert _count(patch, STATUS_COLORS["needs_review"]) == 0
    assert patch.std() > 30


def test_cli_and_library_draw_the_same_sheet(image_set, tmp_path):
    render_preview(image_set, tmp_path / "lib.png", objects=["pear"], thumb=96)
    result = invoke("preview", str(image_set), "-o", str(tmp_path / "cli.png"),
                    "--object", "pear", "--thumb", "96")
    assert result.exit_code == 0, result.output
    assert np.array_equal(_read(tmp_path / "lib.png"), _read(tmp_path / "cli.png"))


@pytest.mark.parametrize(("args", "groups", "columns"), [
    (["--object", "pear"], ("pear",), 2),
    (["--object", "pear", "--object", "apple"], ("pear", "apple"), 3),
    (["--status", "needs_review"], ("apple", "banana", "pear"), 1),
    (["--status", "needs-review", "--object", "apple"], ("apple",), 1),
    (["--status", "auto", "--status", "corrected"], ("apple", "pear"), 2),
    (["--per-object", "2"], ("apple", "banana", "pear"), 2),
    (["--max-rows", "1"], ("apple",), 3),
])
def test_filters_pick_rows_and_columns(image_set, tmp_path, args, groups, columns):
    out = tmp_path / "sheet.png"
    result = invoke("preview", str(image_set), "--out", str(out), "--thumb", "64", *args)
    assert result.exit_code == 0, result.output
    assert f"({'objects'}: {', '.join(groups)})" in result.output
    width, height = sheet_size(len(groups), columns, 64)
    assert _read(out).shape == (height, width, 3)


def test_status_filter_shows_only_matching_rows(image_set, tmp_path):
    result = render_preview(image_set, tmp_path / "s.png", statuses=["needs_review"])
    assert {c.status for c in result.cells} == {"needs_review"}
    assert result.matched == {"apple": 1, "banana": 1, "pear": 1}


def test_sim_captures_draw_truth_dashed(sim_set, tmp_path):
    result = render_preview(sim_set, tmp_path / "sim.png", thumb=128)
    sheet = _read(result.path)
    assert result.groups == ("bowl", "mug")
    assert (sheet.shape[1], sheet.shape[0]) == sheet_size(2, 2, 128)
    cell = result.cells[0]
    patch = sheet[cell.y:cell.y + 128, cell.x:cell.x + 128]
    top_edge = patch[int(round(cell.offset[1] + TOP.y1 * cell.scale))]
    dashed = np.all(top_edge == np.asarray(TRUTH_COLOR, np.uint8), axis=-1).sum()
    edge = (TOP.x2 - TOP.x1) * cell.scale
    assert 0.3 * edge < dashed < 0.95 * edge  # dashes, not a solid line
    assert {c.status for c in result.cells} == {"captured"}


def test_robot_sheet_one_row_per_episode_keyframes_first(robot_set, tmp_path):
    out = tmp_path / "robot.png"
    result = invoke("preview", str(robot_set), "--out", str(out), "--per-object", "5",
                    "--thumb", "128")
    assert result.exit_code == 0, result.output
    assert "(episodes: episode_000000, episode_000001)" in result.output
    assert _read(out).shape == (sheet_size(2, 5, 128)[1], sheet_size(2, 5, 128)[0], 3)

    lib = render_preview(robot_set, tmp_path / "lib.png", per_object=5, thumb=128)
    assert lib.groups == ("episode_000000", "episode_000001")
    first = [c for c in lib.cells if c.row == 0]
    # keyframes 0, 4, 9, then two propagated steps spread over the other seven
    assert [c.frame_index for c in first] == [0, 1, 4, 8, 9]
    assert [c.keyframe for c in first] == [True, False, True, False, True]
    assert [c.box_origin for c in first] == ["detected", "propagated", "detected",
                                             "propagated", "detected"]
    sheet = _read(lib.path)
    mid_y = (ROBOT_BOX.y1 + ROBOT_BOX.y2) / 2
    for cell in first:
        marker = (cell.x + 4, cell.y + 128 + 8)
        assert _is(sheet, marker, KEYFRAME_COLOR if cell.keyframe else PROPAGATED_COLOR)
        left = cell.to_sheet(ROBOT_BOX.x1, ROBOT_BOX.y1)[0]
        top, bottom = (cell.to_sheet(0, ROBOT_BOX.y1)[1], cell.to_sheet(0, ROBOT_BOX.y2)[1])
        column = sheet[top + 4:bottom - 4, left]
        hits = np.all(column == np.asarray(STATUS_COLORS["auto"], np.uint8), axis=-1).mean()
        # detected: a solid edge; propagated: a dashed one
        assert hits == 1.0 if cell.keyframe else 0.2 < hits < 0.95, (cell, hits)
        assert _is(sheet, cell.to_sheet(ROBOT_BOX.x1, mid_y), STATUS_COLORS["auto"]) or \
            not cell.keyframe


def test_robot_filters(robot_set, tmp_path):
    by_object = render_preview(robot_set, tmp_path / "a.png", objects=["cup"])
    assert by_object.groups == ("episode_000001",)
    assert [c.frame_index for c in by_object.cells] == list(range(6))
    review = render_preview(robot_set, tmp_path / "b.png", statuses=["needs_review"])
    assert review.groups == ("episode_000001",) and [c.frame_index for c in review.cells] == [5]
    sheet = _read(review.path)
    cell = review.cells[0]
    mid_y = (ROBOT_BOX.y1 + ROBOT_BOX.y2) / 2
    assert _is(sheet, cell.to_sheet(ROBOT_BOX.x1, mid_y), STATUS_COLORS["needs_review"])
    episode = invoke("preview", str(robot_set), "-o", str(tmp_path / "c.png"),
                     "--episode", "episode_000000", "--per-object", "3")
    assert episode.exit_code == 0, episode.output
    assert "3 thumbnails in 1 rows" in episode.output


def test_captured_robot_steps(shard_set_factory, tmp_path):
    steps = shard_set_factory(10, kind="robot")
    result = render_preview(steps, tmp_path / "steps.png", per_object=3, thumb=64)
    assert result.groups == ("episode_000000", "episode_000001")
    assert [c.frame_index for c in result.cells] == [0, 2, 4, 0, 2, 4]
    assert _read(result.path).std() > 20


def test_preview_as_a_subprocess(image_set, tmp_path):
    out = tmp_path / "deep" / "sheet.png"
    proc = run_cli("preview", str(image_set), "--out", str(out), "--status", "needs_review")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"wrote {out}")
    assert _read(out).shape[:2] == sheet_size(3, 1, 256)[::-1]


@pytest.mark.parametrize(("args", "text"), [
    (["--object", "kiwi"], "no rows of"),
    (["--object", "apple", "--status", "rejected"], "match --object apple and --status"),
    (["--status", "done"], "unknown status 'done'"),
    (["--episode", "episode_000000"], "--episode applies to robot-step sets"),
])
def test_empty_selection_and_bad_options_fail_in_one_line(image_set, tmp_path, args, text):
    out = tmp_path / "sheet.png"
    result = invoke("preview", str(image_set), "--out", str(out), *args)
    _one_line_error(result, text)
    assert not out.exists()


def test_missing_set_and_bad_out_fail_in_one_line(image_set, tmp_path):
    _one_line_error(invoke("preview", str(tmp_path / "nope"), "--out", str(tmp_path / "s.png")),
                    "no such shard set")
    _one_line_error(invoke("preview", str(image_set), "--out", str(tmp_path / "s.jpg")),
                    "must be a .png file")
    proc = run_cli("preview", str(tmp_path / "nope"), "--out", str(tmp_path / "s.png"))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"ovla-data: error: {tmp_path / 'nope'}: no such shard set"]


def test_robot_empty_selection_names_what_there_is(robot_set, tmp_path):
    with pytest.raises(ReportError, match="objects: apple, cup; statuses: auto, needs_review"):
        render_preview(robot_set, tmp_path / "s.png", objects=["kiwi"])


@pytest.mark.parametrize(("items", "n", "expected"), [
    ([], 3, []),
    ([1, 2], 3, [1, 2]),
    ([1, 2, 3, 4, 5], 1, [1]),
    ([1, 2, 3, 4, 5], 2, [1, 5]),
    ([1, 2, 3, 4, 5], 3, [1, 3, 5]),
    ([1, 2, 3], 0, []),
])
def test_evenly(items, n, expected):
    assert evenly(items, n) == expected


@pytest.mark.parametrize("command", ["preview", "stats"])
def test_help_has_an_example(command):
    result = invoke(command, "--help")
    assert result.exit_code == 0, result.output
    assert f"Example: ovla-data {command}" in result.output


def test_an_out_under_a_file_is_one_line_before_any_work(tmp_path):
    from ovla_data.report import render_preview
    from ovla_data.report.errors import ReportError

    blocker = tmp_path / "somefile"
    blocker.write_text("x")
    with pytest.raises(ReportError, match="is a file, not a folder"):
        render_preview(tmp_path / "missing-set", blocker / "sheet.png")
    folder = tmp_path / "d.png"
    folder.mkdir()
    with pytest.raises(ReportError, match="is a directory"):
        render_preview(tmp_path / "missing-set", folder)

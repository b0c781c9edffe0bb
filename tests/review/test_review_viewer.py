import socket
import sys
from pathlib import Path

import numpy as np
import pytest

from ovla_data.review.errors import ReviewError
from ovla_data.review.viewer import ReviewViewer, free_port, read_rrd, rrd_boxes

from review_rows import SECOND, TOP, make_robot_row, write_set


def _xyxy(box):
    return [box.x1, box.y1, box.x2, box.y2]


def test_a_saved_rrd_holds_images_numbered_candidates_and_decisions(annotated, tmp_path,
                                                                    run_script):
    rrd = tmp_path / "audit.rrd"
    viewer = ReviewViewer.open("save", save=rrd)
    try:
        run_script(annotated, "edit 2 3 30 40\n1\nx2-6\na\nreject\n", viewer=viewer)
    finally:
        viewer.close()
    rows = read_rrd(rrd)
    assert {"/image", "/image/candidates", "/image/decision", "/prompt"} <= set(rows)
    images = rows["/image"]
    assert len(images) == 4 and images[0]["EncodedImage:media_type"] == ["image/jpeg"]
    assert [r["sample"] for r in images] == [0, 1, 2, 3]
    candidates = rrd_boxes(rrd, "/image/candidates")
    second_sample = [c for c in candidates if c.sample == 1][0]
    np.testing.assert_allclose(second_sample.xyxy, [_xyxy(TOP), _xyxy(SECOND)])
    assert second_sample.labels == ["1 0.20", "2 0.10"]
    decisions = [(d.sample, d.labels, d.xyxy.tolist()) for d in rrd_boxes(rrd, "/image/decision")
                 if len(d.xyxy)]
    assert decisions == [
        (0, ["edited"], [[2, 3, 30, 40]]),
        (1, ["chose"], [_xyxy(TOP)]),
        (2, ["draft"], [[16, 12, 42, 36]]),
        (2, ["edited"], [[16, 12, 42, 36]]),
        (3, ["rejected"], [_xyxy(TOP)]),
    ]
    prompts = [r["TextDocument:text"][0] for r in rows["/prompt"]]
    assert prompts[0].startswith("## apple") and "no candidates" in prompts[0]
    assert any("**decision:** edited [2 3 30 40] by ana" in p for p in prompts)
    steps = [r["step"] for r in rows["/prompt"]]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    from rerun.chunk import RrdReader

    assert RrdReader(str(rrd)).blueprints(), "no blueprint in the .rrd"


def test_robot_steps_show_every_camera_with_boxes_on_the_annotated_one(tmp_path, run_script):
    path = write_set(tmp_path / "robot", [make_robot_row(0, f) for f in range(2)])
    rrd = tmp_path / "robot.rrd"
    viewer = ReviewViewer.open("none", save=rrd)
    try:
        run_script(path, "accept\nquit\n", viewer=viewer)
    finally:
        viewer.close()
    entities = set(read_rrd(rrd))
    assert {"/cameras/left", "/cameras/right", "/cameras/right/candidates",
            "/cameras/right/decision", "/prompt"} <= entities
    assert "/cameras/left/candidates" not in entities
    assert "episode `episode_000000`" in read_rrd(rrd)["/prompt"][0]["TextDocument:text"][0]


def test_viewer_options_are_checked(tmp_path):
    with pytest.raises(ReviewError, match="unknown viewer 'window'"):
        ReviewViewer.open("window")
    with pytest.raises(ReviewError, match="needs the .rrd path"):
        ReviewViewer.open("save")
    with pytest.raises(ReviewError, match="is a directory"):
        ReviewViewer.open("save", save=tmp_path)
    assert not ReviewViewer.open("none").enabled


def _listening_addresses(port: int) -> set[str]:
    """Local addresses of LISTEN sockets on ``port``, from /proc/net/tcp{,6}."""
    found = set()
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if state != "0A" or int(hex_port, 16) != port:
                continue
            if len(address) == 8:
                found.add(socket.inet_ntop(socket.AF_INET, bytes.fromhex(address)[::-1]))
            else:
                raw = b"".join(bytes.fromhex(address[k:k + 8])[::-1] for k in range(0, 32, 8))
                found.add(socket.inet_ntop(socket.AF_INET6, raw))
    return found


def _outward_address() -> str | None:
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))  # no packet is sent
            address = s.getsockname()[0]
    except OSError:
        return None
    return None if address.startswith("127.") else address


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/tcp")
def test_serve_listens_on_localhost_only(annotated, tmp_path, run_script, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    port, web_port = free_port(), free_port()
    said = []
    viewer = ReviewViewer.open("spawn", port=port, web_port=web_port, notify=said.append)
    try:
        assert any("no display" in s for s in said), said
        assert viewer.url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp")
        assert _listening_addresses(port) == {"127.0.0.1"}
        assert _listening_addresses(web_port) == {"127.0.0.1"}
        outward = _outward_address()
        if outward is not None:
            for p in (port, web_port):
                with pytest.raises(OSError):
                    socket.create_connection((outward, p), timeout=1).close()
        run_script(annotated, "edit 1 1 9 9\nquit\n", viewer=viewer)
        process = viewer.process.process
    finally:
        viewer.close()
    assert process.poll() is not None, "the viewer was left running"
    assert _listening_addresses(port) == set()

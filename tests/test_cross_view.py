import numpy as np
import pytest

from ovla_data.annotate import AnnotateError, annotate
from ovla_data.capture.sim.camera import PinholeCamera, look_at
from ovla_data.cross_view import Calibration, epipolar_error, views_disagree
from ovla_data.detect import registry
from ovla_data.shards import ShardReader


def _camera(eye):
    return PinholeCamera.from_fov(320, 240, 60.0, look_at(np.array(eye), np.array([0.0, 0.0, 0.0])))


def _box(camera, point, half=8.0):
    (u, v), = camera.project(point)[0]
    return np.array([u - half, v - half, u + half, v + half])


def _calib(camera):
    return Calibration((camera.fx, camera.fy, camera.cx, camera.cy), camera.world_from_camera)


def test_two_views_of_one_point_agree_and_a_moved_box_does_not():
    left, right = _camera([-0.6, -0.8, 0.7]), _camera([0.6, -0.8, 0.7])
    point = [0.05, 0.1, 0.02]
    a, b = _box(left, point), _box(right, point)
    assert epipolar_error(a, _calib(left), b, _calib(right)) < 1e-6
    assert not views_disagree(a, b, _calib(left), _calib(right))
    other = _box(right, [0.3, -0.2, 0.3])
    assert epipolar_error(a, _calib(left), other, _calib(right)) > 0.5
    assert views_disagree(a, other, _calib(left), _calib(right))


def test_presence_and_missing_calibration():
    box = np.array([10.0, 10.0, 30.0, 30.0])
    assert views_disagree(box, None) and views_disagree(None, box)
    assert not views_disagree(None, None)
    assert not views_disagree(box, box + 100)  # no calibration: only presence is compared
    assert Calibration.from_lists([1, 2, 3], [0] * 16) is None
    assert Calibration.from_lists([1, 1, 0, 0], [float("nan")] * 16) is None


@pytest.fixture(scope="module")
def episodes(sim_episodes):
    return sim_episodes


def test_consistent_sim_views_pass_the_check(episodes, tmp_path):
    summary = annotate(episodes, tmp_path / "a", detector="sim-gt", keyframes="every:3",
                       check_camera="left", use_cache=False, workers=1)
    assert summary.needs_review == 0 and "camera_disagreement" not in summary.reasons
    info = ShardReader(tmp_path / "a").manifest.info
    assert info["check_camera"] == "left"


def test_a_wrong_box_in_the_check_camera_sends_the_episode_to_review(
        episodes, tmp_path, monkeypatch):
    monkeypatch.setitem(registry.BACKENDS, "shifted-camera",
                        "annotate_helpers:ShiftedCameraDetector")
    plain = annotate(episodes, tmp_path / "plain", detector="shifted-camera", keyframes="every:3",
                     use_cache=False, workers=1)
    assert plain.needs_review == 0
    checked = annotate(episodes, tmp_path / "checked", detector="shifted-camera",
                       keyframes="every:3", check_camera="left", use_cache=False, workers=1)
    assert checked.needs_review == checked.rows == 16
    assert checked.reasons["camera_disagreement"] == 16
    rows = list(ShardReader(tmp_path / "checked").iter_records())
    assert all(r.annotated_camera == "right" and r.box is not None for r in rows)


def test_the_check_camera_must_be_another_camera(episodes, tmp_path):
    with pytest.raises(AnnotateError, match="--check-camera 'right' must be another"):
        annotate(episodes, tmp_path / "same", detector="sim-gt", check_camera="right",
                 use_cache=False, workers=1)
    with pytest.raises(AnnotateError, match="--check-camera 'top' must be another"):
        annotate(episodes, tmp_path / "top", detector="sim-gt", check_camera="top",
                 use_cache=False, workers=1)



def test_a_ray_that_never_enters_the_other_image():
    from ovla_data.cross_view import ray_enters

    left, right = _camera([-0.6, -0.8, 0.7]), _camera([0.6, -0.8, 0.7])
    a = _box(left, [0.05, 0.1, 0.02])
    assert ray_enters(a, _calib(left), _calib(right), 320, 240)
    behind = PinholeCamera.from_fov(320, 240, 60.0, look_at(np.array([0.0, 3.0, 0.7]),
                                                             np.array([0.0, 6.0, 0.7])))
    assert not ray_enters(a, _calib(left), _calib(behind), 320, 240)

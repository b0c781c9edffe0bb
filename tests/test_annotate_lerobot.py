"""End to end on real robot data: a LeRobot v3.0 dataset (AV1 videos written here) is captured,
then annotated on keyframes with propagation; the Ray engine gives the same rows."""

import pytest

from ovla_data.annotate import annotate
from ovla_data.capture.robot import capture_robot
from ovla_data.shards import ShardReader
from ovla_data.validate import validate_shard_set

from robot_datasets import build_lerobot


def square_x(frame: int) -> tuple[float, float]:
    """The columns of the white square robot_datasets.make_frames draws (it moves 3 px a
    frame; its rows depend on the episode's seed)."""
    x = 2 + (3 * frame) % (64 - 18)
    return x, x + 14


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    built = build_lerobot(root / "pick_place", "v3.0", lengths=(12, 10), codec="av1",
                          videos=("right",))
    out = root / "steps"
    capture_robot(built.root, out, workers=1)
    return out


def _annotate(steps, out, **options):
    return annotate(steps, out, detector="border", keyframes="every:4", use_cache=False,
                    **options)


def test_lerobot_episodes_annotate_with_keyframes_and_propagation(steps, tmp_path):
    out = tmp_path / "annotated"
    summary = _annotate(steps, out, workers=2)
    assert summary.rows == 22
    assert validate_shard_set(out).ok
    rows = list(ShardReader(out).iter_records())
    episodes = sorted({r.episode_id for r in rows})
    for row in rows:
        assert row.annotated_camera == "right"
        assert row.box_origin in ("detected", "propagated")
        assert row.keyframe == (row.box_origin == "detected")
        assert row.status in ("auto", "needs_review")
        assert row.provenance.detector == "border"
        x1, x2 = square_x(row.frame_index)
        assert abs(row.box.x1 - x1) <= 3 and abs(row.box.x2 - x2) <= 3, (row.frame_index,
                                                                       row.box)
    keyframes = sorted(r.frame_index for r in rows if r.keyframe and
                       r.episode_id == episodes[0])
    # the square moves most of its width between every:4 keyframes, so bisection detects
    # every step in between instead of interpolating across the jump
    assert keyframes == list(range(12))


def test_ray_engine_gives_the_same_rows(steps, tmp_path):
    pytest.importorskip("ray", reason="the Ray engine needs the 'ray' extra (in dev)")
    import ray

    from ovla_data.engines import make_engine

    _annotate(steps, tmp_path / "local", workers=1)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    try:
        _annotate(steps, tmp_path / "ray", engine=make_engine("ray", concurrency=2))
    finally:
        ray.shutdown()
    local = list(ShardReader(tmp_path / "local").iter_rows())
    remote = list(ShardReader(tmp_path / "ray").iter_rows())
    assert remote == local

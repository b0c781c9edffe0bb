"""The Ray engine gives the same rows, ids and files as the local engine (local Ray, 2 CPUs)."""

import pytest

ray = pytest.importorskip("ray", reason="the Ray engine needs the 'ray' extra (in dev)")

from ovla_data.annotate import annotate  # noqa: E402
from ovla_data.capture.sim.episodes import capture_sim_episodes  # noqa: E402
from ovla_data.capture.sim.rig import load_rig  # noqa: E402
from ovla_data.engines import make_engine  # noqa: E402
from ovla_data.shards import ShardReader  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    yield
    ray.shutdown()


def _files(path):
    return {p.name: p.read_bytes() for p in sorted(path.glob("*.parquet"))}


def test_sim_capture_and_robot_annotation_match_the_local_engine(local_ray, tmp_path):
    rig = load_rig()
    engine = make_engine("ray", concurrency=2)
    common = dict(episodes=2, steps=4, seed=2, size=(64, 48))
    capture_sim_episodes(tmp_path / "local", rig, workers=1, **common)
    capture_sim_episodes(tmp_path / "ray", rig, engine=engine, **common)
    assert _files(tmp_path / "local") == _files(tmp_path / "ray")

    options = dict(detector="sim-gt", keyframes="every:2", use_cache=False)
    annotate(tmp_path / "local", tmp_path / "local-a", workers=2, **options)
    annotate(tmp_path / "local", tmp_path / "ray-a", engine=engine, **options)
    local_rows = list(ShardReader(tmp_path / "local-a").iter_rows())
    ray_rows = list(ShardReader(tmp_path / "ray-a").iter_rows())
    assert [r["sample_id"] for r in ray_rows] == [r["sample_id"] for r in local_rows]
    assert ray_rows == local_rows
    assert _files(tmp_path / "local-a") == _files(tmp_path / "ray-a")


def test_unknown_engine():
    from ovla_data.errors import OvlaError

    with pytest.raises(OvlaError, match="unknown engine"):
        make_engine("spark")

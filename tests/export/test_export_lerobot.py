"""LeRobot v3.0 export, checked as LeRobotDataset loads it: metadata, features, rows, timing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ovla_data.export import export
from ovla_data.export.common import ExportError
from ovla_data.shards import ShardReader

from mix_factories import make_mixed, spec_dict, write_images

datasets = pytest.importorskip("datasets")


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("lerobot")
    mixed = make_mixed(root)
    out = root / "out"
    export(mixed, "lerobot", out)
    return mixed, out


def hf_features(features: dict) -> datasets.Features:
    """LeRobot's ``get_hf_features_from_features`` (v3.0)."""
    out = {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif shape == (1,):
            out[key] = datasets.Value(dtype=ft["dtype"])
        elif len(shape) == 1:
            out[key] = datasets.Sequence(length=shape[0],
                                         feature=datasets.Value(dtype=ft["dtype"]))
    return datasets.Features(out)


def test_metadata_is_a_v3_dataset(exported) -> None:
    _, out = exported
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 28, 1)
    assert info["fps"] == 10 and info["video_path"] is None
    assert info["splits"] == {"train": "0:3"}
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][key]["shape"] == [1]
    assert info["features"]["observation.images.right"] == {
        "dtype": "image", "shape": [24, 32, 3], "names": ["height", "width", "channels"]}
    assert info["features"]["reasoning"]["dtype"] == "string"
    assert info["features"]["target_box"]["shape"] == [4]
    assert not any("/" in key for key in info["features"])  # LeRobot refuses '/' in names
    stats = json.loads((out / "meta" / "stats.json").read_text())
    for key, ft in info["features"].items():
        if ft["dtype"] != "string":
            assert {"min", "max", "mean", "std", "count"} <= set(stats[key]), key
    assert np.array(stats["observation.images.left"]["mean"]).shape == (3, 1, 1)
    import pandas as pd

    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    assert tasks.loc["move to the apple"].task_index == 0


def test_rows_load_as_lerobot_loads_them(exported) -> None:
    mixed, out = exported
    info = json.loads((out / "meta" / "info.json").read_text())
    episodes = datasets.Dataset.from_parquet(
        sorted(str(p) for p in (out / "meta" / "episodes").glob("*/*.parquet")))
    files = sorted(str(p) for p in (out / "data").glob("*/*.parquet"))
    data = datasets.Dataset.from_parquet(files, features=hf_features(info["features"]))
    assert len(data) == info["total_frames"]
    robot = {(r["episode_id"], r["reasoning"]) for r in ShardReader(mixed).iter_rows(
        ["episode_id", "reasoning", "kind"]) if r["kind"] == "robot_step"}
    assert len(robot) > 0
    for ep in episodes:
        assert ep["data/chunk_index"] == 0 and ep["data/file_index"] == 0
        rows = data.select(range(ep["dataset_from_index"], ep["dataset_to_index"]))
        assert len(rows) == ep["length"]
        assert set(rows["episode_index"]) == {ep["episode_index"]}
        assert rows["frame_index"] == list(range(ep["length"]))
        steps = np.diff(np.array(rows["timestamp"], dtype=np.float64))
        assert np.abs(steps - 1 / info["fps"]).max() < 1e-4  # check_timestamps_sync
        assert rows["index"] == list(range(ep["dataset_from_index"], ep["dataset_to_index"]))
    row = data[0]
    assert row["observation.images.left"].size == (32, 24)  # decoded as PIL images
    assert len(row["observation.state"]) == 7 and len(row["target_box"]) == 4
    assert isinstance(row["reasoning"], str) and isinstance(row["target_visible"], bool)
    hidden = [r for r in data if not r["target_visible"]]
    assert len(hidden) == 3 and all(r["reasoning"] == "" for r in hidden)
    assert all(r["target_box"] == [0.0] * 4 for r in hidden)


def test_the_dataset_reads_back_with_the_lerobot_capture_reader(exported) -> None:
    from types import SimpleNamespace

    from ovla_data.capture.robot.lerobot import iter_steps, open_dataset

    _, out = exported
    source = open_dataset(out)
    assert sorted(source.cameras) == ["left", "right"] and len(source.episodes) == 3
    first = source.episodes[0]
    # the fields of a capture task that the LeRobot reader uses
    task = SimpleNamespace(payload=first.payload, root=source.root, cameras=("left", "right"),
                           every=1, decoder="opencv")
    steps = list(iter_steps(task))
    assert len(steps) == 12 and steps[0].instruction == "move to the apple"
    assert len(steps[0].action) == 7


def test_a_set_without_robot_steps_is_refused(tmp_path: Path) -> None:
    from ovla_data.mix import mix

    vl = write_images(tmp_path / "vl", 4)
    mix(spec_dict(None, vl), tmp_path / "mixed", workers=1)
    with pytest.raises(ExportError, match="holds no robot steps"):
        export(tmp_path / "mixed", "lerobot", tmp_path / "out")

"""DexVLA HDF5 export, checked as DexVLA's EpisodicDataset and get_norm_stats read it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ovla_data.export import export
from ovla_data.shards import ShardReader

from mix_factories import make_mixed

h5py = pytest.importorskip("h5py")


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("dexvla")
    mixed = make_mixed(root)
    out = root / "out"
    export(mixed, "dexvla-hdf5", out)
    return mixed, out


def find_all_hdf5(folder: Path) -> list[Path]:
    """DexVLA's file discovery: every *.hdf5 but 'features' and 'mirror' files."""
    return sorted(p for p in folder.rglob("*.hdf5")
                  if "features" not in p.name and "mirror" not in p.name)


def test_episodes_read_as_dexvla_reads_them(exported) -> None:
    mixed, out = exported
    files = find_all_hdf5(out)
    assert len(files) == 3
    rows = list(ShardReader(mixed).iter_rows(["kind", "episode_id", "frame_index",
                                              "reasoning", "action", "prompt"]))
    robot = {(r["episode_id"], r["frame_index"]): r for r in rows if r["kind"] == "robot_step"}
    index = json.loads((out / "episodes.json").read_text())
    for entry, path in zip(index, files, strict=True):
        assert (out / entry["file"]) == path
        with h5py.File(path, "r") as root:
            assert not root.attrs.get("compress", False) and not root.attrs["sim"]
            raw_lang = root["language_raw"][0].decode("utf-8")
            assert raw_lang == "move to the apple"
            action = root["/action"][()]
            qpos, qvel = root["/observations/qpos"][()], root["/observations/qvel"][()]
            t = action.shape[0]
            assert action.ndim == 2 and qpos.shape == qvel.shape == (t, 7)
            assert entry["frames"] == t
            for camera in ("left", "right"):
                images = root[f"/observations/images/{camera}"]
                assert images.shape == (t, 24, 32, 3) and images.dtype == np.uint8
            reasonings = [root["substep_reasonings"][i].decode("utf-8") for i in range(t)]
            frames = root["frame_index"][()].tolist()
            assert frames == sorted(frames)
            for i, frame in enumerate(frames):
                row = robot[(entry["episode_id"], frame)]
                assert reasonings[i] == row["reasoning"]
                assert action[i] == pytest.approx(row["action"])
                assert "Next action" not in reasonings[i]
            assert reasonings[2] == ""  # hidden frame: explicit empty reasoning
            assert reasonings[0].startswith("<|object_ref_start|>apple")
            assert root.attrs["fps"] == 10.0


def test_episodes_read_back_with_the_act_reader(exported) -> None:
    from types import SimpleNamespace

    from ovla_data.capture.robot.hdf5 import iter_steps, open_dataset

    _, out = exported
    source = open_dataset(out / "episodes")
    assert source.cameras == ["left", "right"] and len(source.episodes) == 3
    first = source.episodes[0]
    # the fields of a capture task that the ACT reader uses
    task = SimpleNamespace(payload=first.payload, cameras=("left", "right"), every=1)
    steps = list(iter_steps(task))
    assert len(steps) == 12 and steps[0].instruction == "move to the apple"


def test_image_text_pairs_are_llava_json_once_each(exported) -> None:
    _, out = exported
    records = json.loads((out / "llava.json").read_text())
    assert len(records) == len({r["image"] for r in records})
    for record in records:
        human, gpt = record["conversations"]
        assert (human["from"], gpt["from"]) == ("human", "gpt")
        assert human["value"].count("<image>") == 1
        assert human["value"].startswith("<image>\nDetecting the bounding box of ")
        assert not gpt["value"].endswith("Next action:")
        assert (out / record["image"]).is_file()

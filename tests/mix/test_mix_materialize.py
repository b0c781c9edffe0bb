"""Materialised mixed shards: a valid set in sequence order, a manifest with the counts, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ovla_data.errors import ShardSetError
from ovla_data.mix import MixedSample, Mixture, MixtureDataset, mix
from ovla_data.mix.materialize import MixTask
from ovla_data.shards import ShardReader
from ovla_data.validate import validate_shard_set

from mix_factories import spec_dict, write_images, write_robot


@pytest.fixture
def spec(tmp_path: Path) -> dict:
    robot = write_robot(tmp_path / "robot", [15, 12, 10], hidden=(0, 1))
    vl = write_images(tmp_path / "vl", 6, statuses=("accepted", "needs_review"))
    return spec_dict(robot, vl)


def test_mix_writes_the_sequence_as_a_valid_shard_set(tmp_path: Path, spec) -> None:
    result = mix(spec, tmp_path / "mixed", workers=1, task_rows=10)
    report = validate_shard_set(tmp_path / "mixed")
    assert report.ok, report.problems
    reader = ShardReader(tmp_path / "mixed")
    assert reader.model is MixedSample and reader.kind == "mixed"
    rows = list(reader.iter_rows())
    assert [r["index"] for r in rows] == list(range(result.rows))
    dataset = MixtureDataset(spec, decode="bytes")
    streamed = list(dataset)
    assert [r["sample_id"] for r in rows] == [s["sample_id"] for s in streamed]
    assert rows[3]["images"][0]["bytes"] == streamed[3]["images"][0]
    assert {p.path for p in reader.manifest.parents} == {
        str(Path(s["path"]).resolve()) for s in spec["source"]}


def test_the_manifest_states_spec_hash_counts_and_passes(tmp_path: Path, spec) -> None:
    result = mix(spec, tmp_path / "mixed", workers=1)
    info = ShardReader(tmp_path / "mixed").manifest.info["mixture"]
    mixture = Mixture(spec)
    assert info["spec_hash"] == result.spec_hash == mixture.spec_hash
    assert info["counts"] == {"robot": 37, "vl": 4} == result.counts
    assert info["length"] == 41 and info["weights"] == {"robot": 10, "vl": 1}
    assert info["max_prefix_error"] < 1
    assert info["count_unit"].startswith("samples")
    robot, vl = info["sources"]["robot"], info["sources"]["vl"]
    assert (robot["unit"], robot["passes"], robot["min_seen"], robot["max_seen"]) == \
        ("frame", 1.0, 1, 1)
    assert (vl["unit"], vl["usable"], vl["samples"]) == ("image", 3, 4)
    assert (vl["min_seen"], vl["max_seen"]) == (1, 2)
    assert robot["empty_reasoning"] == 6
    assert info["spec"]["source"][0]["name"] == "robot"


def test_any_number_of_workers_writes_the_same_rows(tmp_path: Path, spec) -> None:
    mix(spec, tmp_path / "one", workers=1, task_rows=8)
    mix(spec, tmp_path / "two", workers=2, task_rows=8)
    one = [r["sample_id"] for r in ShardReader(tmp_path / "one").iter_rows(["sample_id"])]
    two = [r["sample_id"] for r in ShardReader(tmp_path / "two").iter_rows(["sample_id"])]
    assert one == two


def test_a_killed_run_resumes_where_it_stopped(tmp_path: Path, spec, monkeypatch) -> None:
    calls = []
    original = MixTask.__call__

    def dying(self, task):
        calls.append(task)
        if task[0] >= 20:
            raise KeyboardInterrupt("killed")
        yield from original(self, task)

    monkeypatch.setattr(MixTask, "__call__", dying)
    with pytest.raises(KeyboardInterrupt):
        mix(spec, tmp_path / "mixed", workers=1, task_rows=10)
    assert not (tmp_path / "mixed" / "manifest.json").exists()
    monkeypatch.setattr(MixTask, "__call__", original)
    result = mix(spec, tmp_path / "mixed", workers=1, task_rows=10)
    assert result.tasks_skipped == 2 and result.tasks_run == 3
    mix(spec, tmp_path / "clean", workers=1, task_rows=10)
    resumed = [r["sample_id"] for r in ShardReader(tmp_path / "mixed").iter_rows(["sample_id"])]
    clean = [r["sample_id"] for r in ShardReader(tmp_path / "clean").iter_rows(["sample_id"])]
    assert resumed == clean


def test_an_existing_set_needs_overwrite(tmp_path: Path, spec) -> None:
    mix(spec, tmp_path / "mixed", workers=1)
    with pytest.raises(ShardSetError, match="--overwrite"):
        mix(spec, tmp_path / "mixed", workers=1)
    assert mix(spec, tmp_path / "mixed", workers=1, overwrite=True).rows == 41


def test_a_numbered_length_and_the_samples_of_a_planned_mixture(tmp_path: Path, spec) -> None:
    mixture = Mixture({**spec, "length": 100})
    result = mix(mixture.spec, tmp_path / "mixed", workers=1, mixture=mixture)
    assert result.rows == 100 and sum(result.counts.values()) == 100
    rows = ShardReader(tmp_path / "mixed").iter_rows(["source"])
    sources = np.array([r["source"] == "vl" for r in rows], dtype=np.int64)
    prefix = np.cumsum(sources)
    assert np.abs(prefix - np.arange(1, 101) / 11).max() < 1


def test_mixed_shards_load_in_hf_datasets_with_decoded_images(tmp_path: Path, spec) -> None:
    datasets = pytest.importorskip("datasets")
    mix(spec, tmp_path / "mixed", workers=1)
    ds = datasets.load_dataset("parquet", data_files=str(tmp_path / "mixed" / "*.parquet"),
                               split="train")
    assert len(ds) == 41
    first = ds[0]
    assert first["images"][0].size == (32, 24)  # PIL images, decoded from the HF metadata
    assert first["prompt"] == "move to the apple"

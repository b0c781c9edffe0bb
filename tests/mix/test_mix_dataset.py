"""MixtureDataset: the same sequence for any workers and ranks, exact resume, lazy decoding."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from ovla_data.mix import Mixture, MixtureDataset, collate
from ovla_data.mix.spec import MixSpecError

from mix_factories import spec_dict, write_images, write_robot


@pytest.fixture(scope="module")
def spec(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("sets")
    robot = write_robot(root / "robot", [14, 9, 11, 6], hidden=(1,))
    vl = write_images(root / "vl", 7, statuses=("accepted", "auto", "rejected"))
    return spec_dict(robot, vl, length=103)


@pytest.fixture(scope="module")
def mixture(spec) -> Mixture:
    return Mixture(spec)


def keys(samples) -> list[tuple]:
    return [(int(s["index"]), s["source"], s["source_row"], s["repeat"]) for s in samples]


def reference(mixture: Mixture, epoch: int = 0) -> list[tuple]:
    base = epoch * mixture.length
    return keys(mixture.samples(np.arange(base, base + mixture.length)))


def loader_keys(loader) -> list[tuple]:
    out = []
    for batch in loader:
        for i in range(len(batch["index"])):
            out.append((int(batch["index"][i]), batch["source"][i], batch["source_row"][i],
                        batch["repeat"][i]))
    return out


@pytest.mark.parametrize("workers", [0, 1, 2])
def test_a_loader_yields_the_global_sequence_for_any_number_of_workers(mixture, workers) -> None:
    dataset = MixtureDataset(mixture.spec, block_size=8, decode="bytes", mixture=mixture)
    loader = DataLoader(dataset, batch_size=8, num_workers=workers, collate_fn=collate)
    assert loader_keys(loader) == reference(mixture)


def test_ranks_and_workers_split_the_sequence_into_fixed_blocks(mixture) -> None:
    ref = reference(mixture)
    got: dict[int, tuple] = {}
    for rank in range(2):
        dataset = MixtureDataset(mixture.spec, block_size=4, rank=rank, world_size=2,
                                 decode="bytes", mixture=mixture)
        assert len(dataset) == sum(1 for i in range(mixture.length) if (i // 4) % 2 == rank)
        loader = DataLoader(dataset, batch_size=4, num_workers=2, collate_fn=collate)
        for k in loader_keys(loader):
            assert (k[0] // 4) % 2 == rank
            got[k[0]] = k
    assert [got[i] for i in range(mixture.length)] == ref


def test_rank_and_world_size_come_from_the_environment(mixture, monkeypatch) -> None:
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "3")
    dataset = MixtureDataset(mixture.spec, mixture=mixture)
    assert (dataset.rank, dataset.world_size) == (1, 3)
    monkeypatch.setenv("RANK", "3")
    with pytest.raises(MixSpecError, match="rank 3 is not in a world of 3"):
        MixtureDataset(mixture.spec, mixture=mixture)


def test_resume_mid_epoch_at_the_exact_next_sample(mixture) -> None:
    ref = reference(mixture)
    dataset = MixtureDataset(mixture.spec, decode="bytes", mixture=mixture)
    it = iter(dataset)
    head = keys([next(it) for _ in range(37)])
    state = dataset.state_dict()
    assert state["position"] == 37 and state["offset"] == 0
    resumed = MixtureDataset(mixture.spec, decode="bytes", mixture=Mixture(mixture.spec))
    resumed.load_state_dict(state)
    assert head + keys(resumed) == ref
    assert resumed.state_dict()["epoch"] == 1 and resumed.state_dict()["position"] == 0


def test_resume_in_lockstep_ranks_mid_block(mixture) -> None:
    ref = reference(mixture)
    seen: dict[int, tuple] = {}
    states = []
    for rank in range(2):
        dataset = MixtureDataset(mixture.spec, block_size=5, rank=rank, world_size=2,
                                 decode="bytes", mixture=mixture)
        it = iter(dataset)
        for k in keys([next(it) for _ in range(13)]):  # 2 blocks and 3 samples each
            seen[k[0]] = k
        states.append(dataset.state_dict())
    assert states[0] == {**states[1]}
    assert (states[0]["position"], states[0]["offset"]) == (20, 3)
    for rank in range(2):
        dataset = MixtureDataset(mixture.spec, block_size=5, rank=rank, world_size=2,
                                 decode="bytes", mixture=mixture)
        dataset.load_state_dict(states[rank])
        for k in keys(dataset):
            assert k[0] not in seen
            seen[k[0]] = k
    assert [seen[i] for i in range(mixture.length)] == ref


def test_state_at_samples_seen_resumes_a_loader_with_workers(mixture) -> None:
    ref = reference(mixture) + reference(mixture, epoch=1)
    dataset = MixtureDataset(mixture.spec, block_size=6, decode="bytes", mixture=mixture)
    dataset.load_state_dict(dataset.state_at(mixture.length + 30))  # epoch 1, sample 30
    loader = DataLoader(dataset, batch_size=6, num_workers=2, collate_fn=collate)
    assert loader_keys(loader) == ref[mixture.length + 30:]


def test_states_of_another_mixture_are_refused(mixture, spec, tmp_path: Path) -> None:
    dataset = MixtureDataset(mixture.spec, mixture=mixture)
    state = dataset.state_dict()
    other = MixtureDataset({**spec, "seed": 4})
    with pytest.raises(MixSpecError, match="the spec or a source set changed"):
        other.load_state_dict(state)
    mid = {**state, "offset": 2, "block_size": 64, "consumers": 2}
    with pytest.raises(MixSpecError, match="same block_size"):
        dataset.load_state_dict(mid)


def test_epochs_continue_the_sequence(mixture) -> None:
    dataset = MixtureDataset(mixture.spec, decode="bytes", mixture=mixture)
    first = keys(dataset)
    second = keys(dataset)  # iterating again is the next epoch
    assert first == reference(mixture)
    assert second == reference(mixture, epoch=1)
    assert [k[1:] for k in first] != [k[1:] for k in second]
    dataset.set_epoch(0)
    assert keys(dataset) == first


@pytest.mark.parametrize("decode", ["tensor", "numpy", "bytes"])
def test_images_decode_lazily_as_asked(mixture, decode) -> None:
    dataset = MixtureDataset(mixture.spec, block_size=4, decode=decode, mixture=mixture)
    batch = next(iter(DataLoader(dataset, batch_size=4, collate_fn=collate)))
    image = batch["images"][0][0]
    if decode == "tensor":
        assert isinstance(image, torch.Tensor) and image.dtype == torch.uint8
        assert tuple(image.shape) == (3, batch["heights"][0][0], batch["widths"][0][0])
    elif decode == "numpy":
        assert image.shape == (batch["heights"][0][0], batch["widths"][0][0], 3)
    else:
        assert isinstance(image, bytes) and image[:2] == b"\xff\xd8"
    assert batch["index"].dtype == torch.int64
    assert all(a.dtype == torch.float32 for a in batch["action"])
    for box in batch["box"]:
        assert box is None or len(box) == 4


def test_importing_mix_does_not_import_torch() -> None:
    code = ("import sys, ovla_data.mix, ovla_data.mix.materialize, ovla_data.export\n"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"

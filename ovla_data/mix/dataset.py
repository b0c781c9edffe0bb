"""``MixtureDataset``: the mixed sequence as a ``torch.utils.data.IterableDataset``.

Nothing is materialised: each consumer (a DataLoader worker of a distributed rank) computes its
positions of the global sequence and reads only their rows, one row group at a time. The
global sequence is fixed first, then cut into blocks of ``block_size`` positions dealt round
robin: block ``i`` goes to rank ``i mod world_size`` and, within the rank, to worker
``(i div world_size) mod num_workers``. With ``block_size`` equal to the DataLoader's batch
size each batch is one block, the loader yields a rank's blocks in order (workers take turns),
and the union over ranks of a training step is a contiguous window of the sequence. The
sequence is the same for any number of workers and ranks.

Resuming is O(1): ``state_dict()`` is ``{spec_hash, seed, epoch, position, offset, ...}`` and
``load_state_dict`` continues at the exact next sample. ``position`` is a prefix of the epoch
that every consumer has passed; ``offset`` counts the samples each consumer has already taken
from its next block (data-parallel ranks step in lockstep). A dataset iterated in the main
process tracks its own state; with DataLoader workers (whose copies are not the main one) use
torchdata's ``StatefulDataLoader``, which saves each worker's ``state_dict()``, or save
``state_at(samples_seen)`` with the number of samples the whole job has consumed (``step *
batch_size * world_size``).

Only this module imports torch; ``import ovla_data.mix`` does not.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ovla_data.mix.mixture import Mixture, check_state
from ovla_data.mix.spec import MixSpecError, MixtureSpec

__all__ = ["MixtureDataset", "collate", "decode_image"]

FETCH = 256
"""Positions fetched and rendered together (several blocks of one consumer)."""

Decode = Literal["tensor", "numpy", "bytes"]


def decode_image(data: bytes, as_tensor: bool = True):
    """JPEG/PNG bytes -> RGB ``uint8`` array ``(H, W, 3)``, or a ``(3, H, W)`` tensor."""
    import cv2

    pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if pixels is None:
        raise MixSpecError("an image of the mixture cannot be decoded (not a JPEG or PNG)")
    pixels = cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(pixels).permute(2, 0, 1).contiguous() if as_tensor else pixels


def _world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    if world_size is None:
        if "WORLD_SIZE" in os.environ:
            world_size = int(os.environ["WORLD_SIZE"])
        elif torch.distributed.is_available() and torch.distributed.is_initialized():
            world_size = torch.distributed.get_world_size()
        else:
            world_size = 1
    if rank is None:
        if "RANK" in os.environ:
            rank = int(os.environ["RANK"])
        elif torch.distributed.is_available() and torch.distributed.is_initialized():
            rank = torch.distributed.get_rank()
        else:
            rank = 0
    if world_size < 1 or not 0 <= rank < world_size:
        raise MixSpecError(f"rank {rank} is not in a world of {world_size}")
    return rank, world_size


class MixtureDataset(IterableDataset):
    """The mixture of ``spec`` as an iterable of sample dicts (see the module docstring).

    Args:
        spec: a ``MixtureSpec``, a path to ``mixture.toml`` or a dict of its keys.
        block_size: positions dealt to a consumer at a time (use the DataLoader batch size).
        rank, world_size: this process's place in a distributed job (default: ``RANK`` and
            ``WORLD_SIZE``, else ``torch.distributed``, else 0 of 1).
        epoch: which epoch to iterate (``set_epoch`` changes it).
        decode: ``"tensor"`` (``uint8`` ``(3, H, W)`` RGB), ``"numpy"`` (``(H, W, 3)``) or
            ``"bytes"`` (the stored JPEG/PNG, decode it yourself). Decoding happens per
            yielded sample, in the worker.

    Each sample is a ``MixedSample`` dict whose ``images`` are decoded as asked and whose
    ``box`` is ``[x1, y1, x2, y2]`` pixels on camera ``box_camera`` (or None). Use
    ``collate`` as the DataLoader's ``collate_fn`` (images stay lists: their sizes differ).

    Examples:
        >>> dataset = MixtureDataset("mixture.toml", block_size=32)
        >>> loader = DataLoader(dataset, batch_size=32, num_workers=4, collate_fn=collate)
    """

    def __init__(self, spec: MixtureSpec | str | Path | dict, *, block_size: int = 64,
                 rank: int | None = None, world_size: int | None = None, epoch: int = 0,
                 decode: Decode = "tensor", mixture: Mixture | None = None) -> None:
        super().__init__()
        if block_size < 1:
            raise MixSpecError(f"block_size must be at least 1, got {block_size}")
        if decode not in ("tensor", "numpy", "bytes"):
            raise MixSpecError(f"decode must be tensor, numpy or bytes, got {decode!r}")
        self.mixture = mixture or Mixture(spec)
        self.block_size = block_size
        self.rank, self.world_size = _world(rank, world_size)
        self.decode = decode
        self.epoch = epoch
        self._start = 0  # epoch-relative prefix every consumer has passed
        self._offset = 0  # samples each consumer already took from its next block
        self._next: int | None = None  # epoch-relative next position of this consumer

    # ---- layout -------------------------------------------------------------------------

    @property
    def length(self) -> int:
        """Positions in one epoch (all consumers together)."""
        return self.mixture.length

    def _consumer(self) -> tuple[int, int]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        return self.rank + self.world_size * worker, self.world_size * workers

    def _blocks(self, consumer: int, consumers: int) -> Iterator[tuple[int, int]]:
        """This consumer's (start, stop) position ranges from the current state on.

        The block grid starts at the state's position (0 at an epoch's start), so a resumed
        loader deals from there in the same order; a mid-block state's position is a round
        boundary of the grid it was saved in, so the grid continues unchanged.
        """
        n, b = self.length, self.block_size
        j = 0
        while True:
            start = self._start + (j * consumers + consumer) * b
            if start >= n:
                return
            stop = min(start + b, n)
            lo = start + (self._offset if j == 0 else 0)
            if lo < stop:
                yield lo, stop
            j += 1

    def positions(self, consumer: int = 0, consumers: int = 1) -> np.ndarray:
        """Epoch-relative positions consumer ``consumer`` of ``consumers`` yields, in order."""
        ranges = list(self._blocks(consumer, consumers))
        if not ranges:
            return np.empty(0, dtype=np.int64)
        return np.concatenate([np.arange(a, b) for a, b in ranges])

    def __len__(self) -> int:
        """Samples this rank yields in the epoch (all its workers together)."""
        return sum(b - a for a, b in self._blocks(self.rank, self.world_size))

    # ---- iteration ----------------------------------------------------------------------

    def _convert(self, sample: dict) -> dict:
        images = [image["bytes"] for image in sample["images"]]
        if self.decode != "bytes":
            images = [decode_image(data, self.decode == "tensor") for data in images]
        sample["images"] = images
        box = sample["box"]
        sample["box"] = None if box is None else [box["x1"], box["y1"], box["x2"], box["y2"]]
        sample["epoch"] = self.epoch
        return sample

    def __iter__(self) -> Iterator[dict]:
        consumer, consumers = self._consumer()
        base = self.epoch * self.length
        pending: list[int] = []

        def flush() -> Iterator[dict]:
            samples = self.mixture.samples(np.asarray(pending, dtype=np.int64) + base)
            for position, sample in zip(pending, samples, strict=True):
                self._next = position + 1
                yield self._convert(sample)
            pending.clear()

        for a, b in self._blocks(consumer, consumers):
            for position in range(a, b):
                pending.append(position)
                if len(pending) >= FETCH:
                    yield from flush()
        if pending:
            yield from flush()
        self.mixture.close()
        self.set_epoch(self.epoch + 1)

    # ---- state --------------------------------------------------------------------------

    def set_epoch(self, epoch: int) -> None:
        """Iterate epoch ``epoch`` from its start."""
        self.epoch = epoch
        self._start = self._offset = 0
        self._next = None

    def state_dict(self) -> dict[str, Any]:
        """Where this consumer is: load it to continue at the exact next sample."""
        _, consumers = self._consumer()
        position, offset = self._start, self._offset
        if self._next is not None:
            if consumers == 1:
                position, offset = self._next, 0
            else:
                b = self.block_size
                rel = self._next - self._start
                block, offset = divmod(rel, b)
                if offset == 0:  # that block is finished: the next round starts
                    block, offset = block - 1, b
                position = self._start + (block // consumers) * b * consumers
                if offset == b:
                    position, offset = position + b * consumers, 0
        return {"spec_hash": self.mixture.spec_hash, "seed": self.mixture.spec.seed,
                "epoch": self.epoch, "position": int(position), "offset": int(offset),
                "block_size": self.block_size, "consumers": consumers}

    def state_at(self, samples_seen: int) -> dict[str, Any]:
        """The state after the whole job consumed ``samples_seen`` samples (all ranks and
        epochs together), e.g. ``step * batch_size * world_size``."""
        epoch, position = divmod(int(samples_seen), self.length)
        return {"spec_hash": self.mixture.spec_hash, "seed": self.mixture.spec.seed,
                "epoch": epoch, "position": position, "offset": 0,
                "block_size": self.block_size, "consumers": None}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from a ``state_dict()`` (or ``state_at``) of the same mixture."""
        check_state(self.mixture, state)
        offset = int(state.get("offset", 0))
        if offset:
            _, consumers = self._consumer()
            if state.get("block_size") != self.block_size or state.get("consumers") != consumers:
                raise MixSpecError(
                    "this state is in the middle of a block: resume it with the same "
                    f"block_size ({state.get('block_size')}) and workers x ranks "
                    f"({state.get('consumers')})")
        self.epoch = int(state["epoch"])
        self._start = int(state["position"])
        self._offset = offset
        self._next = None


def collate(batch: list[dict]) -> dict[str, Any]:
    """Batch sample dicts: ``index`` becomes a tensor, ``state``/``action`` lists of float32
    tensors, everything else (images included, whose sizes differ) a list."""
    out: dict[str, Any] = {key: [sample[key] for sample in batch] for key in batch[0]}
    out["index"] = torch.tensor(out["index"], dtype=torch.int64)
    for key in ("state", "action"):
        out[key] = [torch.tensor(v, dtype=torch.float32) for v in out[key]]
    return out

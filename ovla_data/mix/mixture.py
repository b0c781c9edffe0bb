"""A planned mixture: its checked sources, the exact interleaving, and the samples at any position.

``Mixture(spec)`` scans every source first (so a bad spec fails before any work, with one line),
then answers, for any global position, which sample sits there: ``samples(positions)``. The
same ``Mixture`` backs the materialised shards (``ovla_data.mix.materialize``) and the PyTorch
loader (``ovla_data.mix.dataset``), so both give the same sequence. Epoch ``e`` of a mixture of
length ``N`` is positions ``[e N, (e + 1) N)`` of one endless sequence.

The state that identifies a point of training is ``(spec_hash, seed, position)``: the spec
hash covers the spec (without its paths, so moving the data keeps it) and each source's
manifest checksum, so a changed source cannot be resumed by mistake.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.mix.sequence import (
    EpisodeOrder,
    Interleave,
    SampleOrder,
    integer_weights,
    source_key,
)
from ovla_data.mix.sources import SourcePlan, SourceReader, _Text, build_samples, scan_source
from ovla_data.mix.spec import ANCHOR_EPOCH, MixSpecError, MixtureSpec, load_spec, spec_from_dict

__all__ = ["ALGORITHM", "Mixture", "as_spec"]

ALGORITHM = "ovla-mix/1"
"""Version of the sequence algorithms; part of the spec hash, so states of another stay apart."""

EPISODE_CACHE_ROWS = 2048
"""Rows of row groups kept by an episode-weighted source (its reads are scattered)."""


def as_spec(spec: MixtureSpec | str | Path | dict) -> MixtureSpec:
    """A ``MixtureSpec`` from a spec, a path to ``mixture.toml`` or a dict of its keys."""
    if isinstance(spec, MixtureSpec):
        return spec
    if isinstance(spec, dict):
        return spec_from_dict(spec)
    return load_spec(spec)


class Mixture:
    """The planned mixture of ``spec`` (checked on construction; see the module docstring)."""

    def __init__(self, spec: MixtureSpec | str | Path | dict) -> None:
        self.spec = as_spec(spec)
        self.plans: list[SourcePlan] = [scan_source(s, i, self.spec)
                                        for i, s in enumerate(self.spec.sources)]
        self.weights = integer_weights([s.weight for s in self.spec.sources])
        self.interleave = Interleave(self.weights)
        self.orders = []
        for plan in self.plans:
            key = source_key(plan.name)
            if plan.weight_by == "episode":
                self.orders.append(EpisodeOrder(plan.episodes, seed=self.spec.seed, key=key))
            else:
                self.orders.append(SampleOrder(plan.group_sizes, seed=self.spec.seed, key=key,
                                               shuffle_block=plan.shuffle_block,
                                               group_files=plan.group_locations[:, 0]))
        self.length = self._length()
        self.spec_hash = self._hash()
        self._readers: list[SourceReader] | None = None
        self._texts: list[_Text] | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_readers"] = state["_texts"] = None
        return state

    # ---- shape --------------------------------------------------------------------------

    def _length(self) -> int:
        if self.spec.length != ANCHOR_EPOCH:
            return int(self.spec.length)
        anchor = next(p for p in self.plans if self.spec.sources[p.index].anchor)
        return self.interleave.position_of(anchor.index, anchor.usable - 1) + 1

    def _hash(self) -> str:
        spec = self.spec.canonical()
        for source in spec["source"]:
            source.pop("path")
        content = {"algorithm": ALGORITHM, "spec": spec,
                   "sources": [[p.name, p.manifest_sha256] for p in self.plans]}
        text = json.dumps(content, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.plans]

    def counts(self, n: int | None = None) -> dict[str, int]:
        """Samples of each source among the first ``n`` positions (default: one epoch)."""
        counts = self.interleave.counts(self.length if n is None else n)
        return dict(zip(self.names, (int(c) for c in counts), strict=True))

    # ---- samples ------------------------------------------------------------------------

    def _ensure_readers(self) -> None:
        if self._readers is None:
            readers = []
            for plan in self.plans:
                sizes = np.diff(plan.group_starts)
                largest = int(sizes.max()) if len(sizes) else 1
                # a shuffle block is whole row groups starting within shuffle_block rows
                rows = plan.shuffle_block + largest
                if plan.weight_by == "episode":
                    rows = EPISODE_CACHE_ROWS
                readers.append(SourceReader(plan, cache_rows=rows))
            self._readers = readers
            self._texts = [_Text(plan, self.spec.seed) for plan in self.plans]

    def close(self) -> None:
        """Drop open files and cached row groups (they are reopened when needed)."""
        for reader in self._readers or ():
            reader.close()
        self._readers = self._texts = None

    def locate(self, positions: Sequence[int] | np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(source, usable row, pass over the source) of each global position."""
        positions = np.asarray(positions, dtype=np.int64)
        sources, occurrences = self.interleave.sources_at(positions)
        usable = np.empty(len(positions), dtype=np.int64)
        passes = np.empty(len(positions), dtype=np.int64)
        for s in np.unique(sources):
            sel = np.flatnonzero(sources == s)
            usable[sel], passes[sel] = self.orders[int(s)].rows(occurrences[sel])
        return sources, usable, passes

    def samples(self, positions: Sequence[int] | np.ndarray) -> list[dict]:
        """The ``MixedSample`` dicts at ``positions`` (global, any order), in that order."""
        self._ensure_readers()
        assert self._readers is not None and self._texts is not None
        positions = np.asarray(positions, dtype=np.int64)
        sources, usable, passes = self.locate(positions)
        out: list[dict | None] = [None] * len(positions)
        for s in np.unique(sources):
            sel = np.flatnonzero(sources == s)
            plan = self.plans[int(s)]
            rows = self._readers[int(s)].fetch(usable[sel])
            built = build_samples(plan, self._texts[int(s)], rows, positions[sel].tolist(),
                                  usable[sel].tolist(), passes[sel].tolist())
            for i, sample in zip(sel.tolist(), built, strict=True):
                out[i] = sample
        return out  # type: ignore[return-value]

    # ---- reports ------------------------------------------------------------------------

    def source_report(self, n: int | None = None) -> dict[str, dict[str, Any]]:
        """Per source: rows, usable rows, samples in ``n`` positions and how often rows repeat."""
        counts = self.counts(n)
        total_weight = sum(self.weights)
        report = {}
        for plan, order, w in zip(self.plans, self.orders, self.weights, strict=True):
            count = counts[plan.name]
            distinct, fewest, most = order.seen(count)
            report[plan.name] = {
                "path": plan.path, "kind": plan.kind, "unit": plan.unit,
                "drawn_by": "episode" if plan.weight_by == "episode" else "row",
                "weight": plan.weight, "share": w / total_weight,
                "anchor": self.spec.sources[plan.index].anchor,
                "rows": plan.total_rows, "usable": plan.usable,
                "include_status": list(plan.include_status),
                "statuses": plan.statuses, "excluded": plan.excluded,
                "empty_reasoning": plan.empty_reasoning,
                "samples": count, "passes": count / plan.usable,
                "shuffle_block": plan.shuffle_block,
                "distinct": distinct, "min_seen": fewest, "max_seen": most,
                "template": plan.template, "manifest_sha256": plan.manifest_sha256,
                **plan.info,
            }
        return report

    def info(self) -> dict[str, Any]:
        """What a mixed shard set's manifest records about the mixture (``info.mixture``)."""
        return {
            "algorithm": ALGORITHM,
            "spec": self.spec.canonical(),
            "spec_hash": self.spec_hash,
            "seed": self.spec.seed,
            "length": self.length,
            "count_unit": "samples (one image-text pair, or one robot frame)",
            "weights": dict(zip(self.names, self.weights, strict=True)),
            "period": self.interleave.period,
            "max_prefix_error": self.interleave.max_error,
            "counts": self.counts(),
            "sources": self.source_report(),
        }


def check_state(mixture: Mixture, state: dict[str, Any]) -> None:
    """Refuse a saved state that belongs to another mixture (spec, data or seed)."""
    if state.get("spec_hash") != mixture.spec_hash:
        raise MixSpecError(
            f"the saved state is of mixture {state.get('spec_hash')}, this one is "
            f"{mixture.spec_hash}: the spec or a source set changed since it was saved")
    if state.get("seed") != mixture.spec.seed:
        raise MixSpecError(f"the saved state has seed {state.get('seed')}, this mixture "
                           f"{mixture.spec.seed}")

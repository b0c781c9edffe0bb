"""Mix image-text grounding pairs and robot episodes at an exact ratio, reproducibly.

- ``spec``: the mixture spec (``mixture.toml``, pydantic-validated) and the simple-case flags.
- ``sequence``: the exact interleaving and the seeded, row-group-aware row choice.
- ``sources``: the checks run before any work, and reading rows row group by row group.
- ``mixture``: ``Mixture``, the planned mixture: the sample at any position, the counts.
- ``materialize``: ``mix``, one epoch written as a shard set of ``MixedSample`` rows.
- ``dataset``: ``MixtureDataset``, a PyTorch ``IterableDataset`` over the same sequence (the only
  module that imports torch; ``MixtureDataset`` and ``collate`` are imported from it on first
  use).
"""

from __future__ import annotations

from typing import Any

from ovla_data.mix.materialize import MixResult, mix
from ovla_data.mix.mixture import Mixture
from ovla_data.mix.sample import MixedSample
from ovla_data.mix.spec import MixSpecError, MixtureSpec, SourceSpec, load_spec, spec_from_flags

__all__ = [
    "MixResult",
    "MixSpecError",
    "MixedSample",
    "Mixture",
    "MixtureDataset",
    "MixtureSpec",
    "SourceSpec",
    "collate",
    "load_spec",
    "mix",
    "spec_from_flags",
]


def __getattr__(name: str) -> Any:
    if name in ("MixtureDataset", "collate"):
        from ovla_data.mix import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module 'ovla_data.mix' has no attribute {name!r}")

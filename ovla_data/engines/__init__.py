"""How a stage's work is scheduled. A stage is a list of picklable tasks and one function
``task -> rows``; engines run them and write each task's rows into its own shard files, so the
output is the same (same rows, same ids, same order) whatever runs it and however many workers.

``LocalEngine`` runs a process per core; ``RayEngine`` (extra ``ray``) runs the same tasks on
a Ray cluster. Stage functions take ``engine=`` and never know which one runs them.
"""

from __future__ import annotations

from typing import Any

from ovla_data.engines.base import Stage, StageResult
from ovla_data.engines.local import LocalEngine, run_local
from ovla_data.errors import OvlaError


def make_engine(name: str = "local", *, workers: int | None = None,
                address: str | None = None, concurrency: int | None = None) -> Any:
    """An engine by name: ``local`` (``workers`` processes) or ``ray`` (``address`` of a
    cluster, or a local one; ``concurrency`` actors)."""
    if name == "local":
        return LocalEngine(workers)
    if name == "ray":
        from ovla_data.engines.ray import RayEngine

        return RayEngine(address=address, concurrency=concurrency or workers,
                         num_cpus=workers if address is None else None)
    raise OvlaError(f"unknown engine {name!r}: choose local or ray")


def run_stage(stage: Stage, directory, *, engine: Any = None, workers: int | None = None,
              **options: Any) -> StageResult:
    """Run ``stage`` with ``engine`` (default: the local engine with ``workers``)."""
    return (engine or LocalEngine(workers)).run(stage, directory, **options)


__all__ = ["LocalEngine", "Stage", "StageResult", "make_engine", "run_local", "run_stage"]

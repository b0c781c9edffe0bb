"""The Ray engine: the same tasks and per-task function as the local engine, on a Ray cluster.

Tasks become a Ray Dataset; ``map_batches`` runs them on a pool of actors (one detector or
renderer loaded per actor, one GPU per actor when the cluster has GPUs), and each actor writes
its task's files through the shard store, with the same names as the local engine, so the
output is the same rows with the same ids in the same files. The actors read their input
shards themselves (the task says which row groups or episodes), so the output layout never
depends on how Ray splits blocks. The driver writes the manifest when every task is done.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ovla_data.engines.base import (
    Stage,
    StageResult,
    begin_run,
    finish_run,
    run_task,
)
from ovla_data.errors import MissingDependencyError
from ovla_data.records import ParentRef, QuarantineEntry


def _ray():
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError:
        raise MissingDependencyError(
            "the Ray engine needs Ray Data: pip install 'ovla-data[ray]'") from None
    return ray


class _TaskActor:
    """Runs whole tasks; constructed once per actor, so per-process caches (detectors, readers,
    meshes) load once per actor."""

    def __init__(self, stage: Stage, directory: str) -> None:
        self.stage = stage
        self.directory = directory

    def __call__(self, batch: dict) -> dict:
        rows = [run_task(self.stage, int(i), Path(self.directory)) for i in batch["task"]]
        return {"task": batch["task"], "rows": rows}


@dataclass(frozen=True)
class RayEngine:
    """Where and how wide to run: ``address`` of a running cluster (None starts a local one,
    limited to ``num_cpus``), ``concurrency`` actors (default: one per CPU)."""

    address: str | None = None
    concurrency: int | None = None
    num_cpus: int | None = None

    def run(
        self,
        stage: Stage,
        directory: str | Path,
        *,
        resume: bool = False,
        overwrite: bool = False,
        run_key: str | None = None,
        parents: Sequence[ParentRef] = (),
        command: str | None = None,
        info: dict[str, Any] | None = None,
        quarantine: Sequence[QuarantineEntry] = (),
        progress: Callable[[int], None] | None = None,
    ) -> StageResult:
        ray = _ray()
        directory = Path(directory).resolve()
        todo = begin_run(stage, directory, resume=resume, overwrite=overwrite,
                         run_key=run_key, progress=progress)
        if todo:
            started_here = not ray.is_initialized()
            if started_here:
                ray.init(address=self.address, num_cpus=self.num_cpus if not self.address
                         else None, include_dashboard=False, log_to_driver=False,
                         configure_logging=False)
            try:
                resources = ray.cluster_resources()
                gpus = 1 if resources.get("GPU", 0) >= 1 else 0
                actors = self.concurrency or max(1, int(resources.get("CPU", 1)))
                actors = max(1, min(actors, len(todo)))
                context = ray.data.DataContext.get_current()
                context.enable_progress_bars = False
                dataset = ray.data.from_items([{"task": i} for i in todo],
                                              override_num_blocks=len(todo))
                done = dataset.map_batches(
                    _TaskActor, fn_constructor_args=(stage, str(directory)), batch_size=1,
                    concurrency=actors, num_cpus=1, num_gpus=gpus, batch_format="numpy")
                for _ in done.iter_rows():
                    if progress is not None:
                        progress(1)
            finally:
                if started_here:
                    ray.shutdown()
        return finish_run(stage, directory, todo, parents=parents, command=command,
                          info=info, quarantine=quarantine)

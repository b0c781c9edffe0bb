"""Materialised mixtures: the mixed sequence written as a shard set of ``MixedSample`` rows.

The sequence is cut into tasks of consecutive positions; an engine runs them (each into its own
files, named by task, so the files in name order are the sequence in order) and a killed run,
rerun with the same spec, finishes only the unfinished tasks (the run key is the spec hash and
the length). The manifest's ``info.mixture`` holds the spec, its hash, the achieved counts, the
worst prefix error and, per source, how many times its rows were seen.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.mix.mixture import Mixture, as_spec
from ovla_data.mix.sample import MixedSample
from ovla_data.mix.spec import MixtureSpec

__all__ = ["MixResult", "MixTask", "mix", "mix_tasks"]

TASK_ROWS = 8192
"""Positions per task: the unit of parallel work and of resuming."""

CHUNK = 512
"""Positions fetched and rendered together inside a task."""


@dataclass(frozen=True)
class MixResult:
    """What ``mix`` wrote: where, how many rows, and the mixture's report."""

    out: Path
    rows: int
    tasks_run: int
    tasks_skipped: int
    spec_hash: str
    counts: dict[str, int]
    sources: dict[str, dict[str, Any]]
    max_prefix_error: float


class MixTask:
    """The per-task function of the mix stage: positions ``[start, stop)`` -> rows."""

    def __init__(self, mixture: Mixture) -> None:
        self.mixture = mixture

    def __call__(self, task: tuple[int, int]) -> Iterator[dict]:
        start, stop = task
        try:
            for a in range(start, stop, CHUNK):
                yield from self.mixture.samples(np.arange(a, min(stop, a + CHUNK)))
        finally:
            self.mixture.close()


def mix_tasks(length: int, task_rows: int = TASK_ROWS) -> list[tuple[int, int]]:
    """Consecutive position ranges covering one epoch."""
    return [(a, min(length, a + task_rows)) for a in range(0, length, task_rows)]


def mix(
    spec: MixtureSpec | str | Path | dict,
    out: str | Path,
    *,
    engine: Any = None,
    workers: int | None = None,
    overwrite: bool = False,
    task_rows: int = TASK_ROWS,
    command: str | None = None,
    progress: Callable[[int], None] | None = None,
    mixture: Mixture | None = None,
) -> MixResult:
    """Write one epoch of the mixture ``spec`` as a shard set at ``out``.

    Every problem of the spec or its sources is raised (one line) before anything is written;
    an existing set at ``out`` needs ``overwrite``. Rerunning an interrupted run with the same
    spec resumes it. ``mixture`` reuses an already planned ``Mixture`` of ``spec``.
    """
    from ovla_data.engines import Stage, run_stage
    from ovla_data.shards import check_output

    out = Path(out)
    check_output(out, overwrite=overwrite)
    mixture = mixture or Mixture(as_spec(spec))
    stage = Stage(tasks=mix_tasks(mixture.length, task_rows), process=MixTask(mixture),
                  model=MixedSample,
                  writer_options={"validate": False, "row_group_rows": 64})
    info = {"mixture": mixture.info()}
    result = run_stage(stage, out, engine=engine, workers=workers, overwrite=overwrite,
                       run_key=f"mix-{mixture.spec_hash}-{mixture.length}",
                       parents=[p.parent for p in mixture.plans], command=command,
                       info=info, progress=progress)
    return MixResult(out=out, rows=result.rows, tasks_run=result.tasks_run,
                     tasks_skipped=result.tasks_skipped, spec_hash=mixture.spec_hash,
                     counts=info["mixture"]["counts"], sources=info["mixture"]["sources"],
                     max_prefix_error=mixture.interleave.max_error)

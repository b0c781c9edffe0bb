"""The local engine: one process per core, each task written to its own files, resumable."""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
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
from ovla_data.records import ParentRef, QuarantineEntry


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _single_threaded_worker() -> None:
    """Each worker is one core's worth of work: its libraries use one thread, so the pool never
    oversubscribes the machine (BLAS threads that busy-wait for a core make that very slow).
    Pools already started (OpenBLAS loaded by numpy in the forkserver) are limited through
    threadpoolctl; libraries loaded later read the environment variables."""
    from threadpoolctl import threadpool_limits

    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    threadpool_limits(1)
    if "cv2" in sys.modules:
        sys.modules["cv2"].setNumThreads(1)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


@dataclass(frozen=True)
class LocalEngine:
    """One process per core (or ``workers``) on this machine."""

    workers: int | None = None

    def run(self, stage: Stage, directory: str | Path, **options: Any) -> StageResult:
        return run_local(stage, directory, workers=self.workers, **options)


def _pool_context():
    """Fresh ``forkserver`` workers on Linux: a fork of a process that has rendered or detected
    would inherit Embree's or torch's thread pools without their threads and can hang. Like any
    multiprocessing code, a script that runs more than one worker needs the
    ``if __name__ == "__main__":`` guard. Code given on stdin or ``-c`` (which a fresh process
    cannot re-import) falls back to fork."""
    if not sys.platform.startswith("linux"):
        return multiprocessing.get_context()
    main_path = getattr(sys.modules.get("__main__"), "__file__", None)
    if main_path is not None and not os.path.exists(main_path):
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context("forkserver")


def run_local(
    stage: Stage,
    directory: str | Path,
    *,
    workers: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    run_key: str | None = None,
    parents: Sequence[ParentRef] = (),
    command: str | None = None,
    info: dict[str, Any] | None = None,
    quarantine: Sequence[QuarantineEntry] = (),
    progress: Callable[[int], None] | None = None,
) -> StageResult:
    """Run every task of ``stage`` into the shard set at ``directory`` and write its manifest.

    ``workers=1`` runs in this process (no pickling, easy to debug); more uses a pool of fresh
    single-threaded worker processes (one core each; see ``_pool_context``).
    With ``resume`` the completed tasks of an unfinished run are kept and skipped; with a
    ``run_key`` (a hash of everything that decides the output) an unfinished run of the same
    key resumes by itself, so rerunning the same command finishes the job. ``progress`` is
    called with the number of tasks just finished (for a progress bar).
    """
    directory = Path(directory)
    todo = begin_run(stage, directory, resume=resume, overwrite=overwrite, run_key=run_key,
                     progress=progress)
    workers = default_workers() if workers is None else max(1, workers)
    if workers == 1 or len(todo) <= 1:
        for index in todo:
            run_task(stage, index, directory)
            if progress is not None:
                progress(1)
    else:
        context = _pool_context()
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=context,
                                 initializer=_single_threaded_worker) as pool:
            futures = [pool.submit(run_task, stage, index, directory) for index in todo]
            for future in as_completed(futures):
                future.result()
                if progress is not None:
                    progress(1)
    return finish_run(stage, directory, todo, parents=parents, command=command, info=info,
                      quarantine=quarantine)

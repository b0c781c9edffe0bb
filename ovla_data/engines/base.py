"""The contract between a stage and the engine that runs it.

A ``Stage`` has picklable ``tasks`` and a picklable ``process(task) -> Iterable[row]``; the
engine does not know what a task means (an episode, a slice of renders, an input shard) and the
stage does not know how it is scheduled (processes here, Ray on a cluster). Each task's rows go
to its own files ``part-<task>-<n>.parquet`` and a task marker is written when they are complete:
a rerun skips completed tasks, so a killed run loses at most the tasks in flight.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ovla_data.records import ParentRef, QuarantineEntry, Record
from ovla_data.shards import MARKERS_DIR, ShardWriter, prepare_output, write_atomic, write_manifest


@dataclass
class Stage:
    """What to run: tasks, the function that turns one task into rows, and the row model.

    ``process`` must be picklable (a module-level function or a picklable object); it may
    return a generator, so rows stream to disk instead of piling up in memory.
    """

    tasks: Sequence[Any]
    process: Callable[[Any], Iterable[Record]]
    model: type[Record]
    writer_options: dict[str, Any] = field(default_factory=dict)


@dataclass
class StageResult:
    rows: int
    tasks_run: int
    tasks_skipped: int
    quarantine: list[QuarantineEntry] = field(default_factory=list)


def task_marker(directory: Path, task_index: int) -> Path:
    return Path(directory) / MARKERS_DIR / f"task-{task_index:05d}.done"


def run_task(stage: Stage, task_index: int, directory: Path) -> int:
    """Run one task and write its rows to its own files; return the row count.

    Any earlier, unfinished files of the same task are removed first, so a resumed task starts
    clean; the task marker is written only after its files are complete.
    """
    directory = Path(directory)
    for stale in directory.glob(f"part-{task_index:05d}-*.parquet"):
        stale.unlink()
        (directory / MARKERS_DIR / f"{stale.name}.json").unlink(missing_ok=True)
    for stale in directory.glob(f".part-{task_index:05d}-*.tmp"):
        stale.unlink()
    options = {"row_group_rows": 64, **stage.writer_options}
    writer = ShardWriter(directory, stage.model, worker=task_index, write_manifest=False,
                         prepare=False, **options)
    with writer:
        for row in stage.process(stage.tasks[task_index]):
            writer.write(row)
    write_atomic(task_marker(directory, task_index), str(writer.rows_written))
    return writer.rows_written


def pending_tasks(directory: Path, n_tasks: int) -> list[int]:
    """Indices of the tasks without a completion marker."""
    return [i for i in range(n_tasks) if not task_marker(directory, i).exists()]


def remove_task_markers(directory: Path) -> None:
    """Drop the task markers and the run key (after a manifest makes them moot)."""
    for marker in (Path(directory) / MARKERS_DIR).glob("task-*.done"):
        marker.unlink()
    (Path(directory) / MARKERS_DIR / RUN_KEY).unlink(missing_ok=True)


RUN_KEY = "task-run.key"


def read_run_key(directory: Path) -> str | None:
    """The key of the unfinished run in ``directory``, if one left its markers."""
    path = Path(directory) / MARKERS_DIR / RUN_KEY
    try:
        return path.read_text(encoding="utf-8").strip()
    except OSError:
        return None


def write_run_key(directory: Path, key: str) -> None:
    (Path(directory) / MARKERS_DIR).mkdir(parents=True, exist_ok=True)
    write_atomic(Path(directory) / MARKERS_DIR / RUN_KEY, key)


def begin_run(stage: Stage, directory: Path, *, resume: bool, overwrite: bool,
              run_key: str | None, progress: Callable[[int], None] | None) -> list[int]:
    """Prepare ``directory`` for a run (resuming an unfinished one of the same ``run_key``)
    and return the indices of the tasks still to do; every engine starts here."""
    resume = resume or (run_key is not None and read_run_key(directory) == run_key)
    prepare_output(directory, overwrite=overwrite, resume=resume)
    if not resume:
        remove_task_markers(directory)
    if run_key is not None:
        write_run_key(directory, run_key)
    todo = pending_tasks(directory, len(stage.tasks))
    if progress is not None and len(todo) < len(stage.tasks):
        progress(len(stage.tasks) - len(todo))
    return todo


def finish_run(stage: Stage, directory: Path, todo: Sequence[int], *,
               parents: Sequence[ParentRef] = (), command: str | None = None,
               info: dict[str, Any] | None = None,
               quarantine: Sequence[QuarantineEntry] = ()) -> StageResult:
    """Write the manifest from the tasks' completed files; every engine ends here."""
    manifest = write_manifest(directory, stage.model, parents=parents, command=command,
                              info=info, quarantine=quarantine)
    remove_task_markers(directory)
    return StageResult(rows=manifest.num_rows, tasks_run=len(todo),
                       tasks_skipped=len(stage.tasks) - len(todo), quarantine=list(quarantine))

import os

import pytest

from ovla_data.engines import Stage, run_local
from ovla_data.engines.base import pending_tasks
from ovla_data.records import CapturedImage
from ovla_data.shards import MANIFEST_NAME, ShardReader

from factories import make_captured


def rows_of(task):
    for i in range(task * 3, task * 3 + 3):
        yield make_captured(i)


class CrashOnce:
    """Fails on task 2 while ``flag`` exists (a run killed mid-way), like a dying worker."""

    def __init__(self, flag):
        self.flag = str(flag)

    def __call__(self, task):
        if task == 2 and os.path.exists(self.flag):
            raise RuntimeError("worker died")
        yield from rows_of(task)


def _parquet_bytes(directory):
    return {p.name: p.read_bytes() for p in sorted(directory.glob("*.parquet"))}


@pytest.mark.parametrize("workers", [1, 2])
def test_output_is_the_same_for_any_worker_count(tmp_path, workers):
    stage = Stage(tasks=list(range(5)), process=rows_of, model=CapturedImage)
    run_local(stage, tmp_path / "one", workers=1, command="t")
    result = run_local(stage, tmp_path / "many", workers=workers, command="t")
    assert result.rows == 15
    assert _parquet_bytes(tmp_path / "one") == _parquet_bytes(tmp_path / "many")
    ids = [r["sample_id"] for r in ShardReader(tmp_path / "many").iter_rows()]
    assert ids == [make_captured(i).sample_id for i in range(15)]


def test_resume_after_a_crash_equals_an_uninterrupted_run(tmp_path):
    flag = tmp_path / "crash"
    flag.write_text("1")
    out = tmp_path / "out"
    stage = Stage(tasks=list(range(5)), process=CrashOnce(flag), model=CapturedImage)
    with pytest.raises(RuntimeError, match="worker died"):
        run_local(stage, out, workers=1, command="t")
    assert not (out / MANIFEST_NAME).exists()
    assert pending_tasks(out, 5) == [2, 3, 4]
    flag.unlink()
    calls = []

    def counting(task):
        calls.append(task)
        yield from rows_of(task)

    result = run_local(Stage(list(range(5)), counting, CapturedImage), out, workers=1,
                       resume=True, command="t")
    assert calls == [2, 3, 4]
    assert (result.tasks_run, result.tasks_skipped) == (3, 2)
    run_local(Stage(list(range(5)), rows_of, CapturedImage), tmp_path / "clean", workers=1,
              command="t")
    assert _parquet_bytes(out) == _parquet_bytes(tmp_path / "clean")
    assert not list((out / "_markers").glob("task-*"))


def test_without_resume_an_unfinished_run_starts_over(tmp_path):
    flag = tmp_path / "crash"
    flag.write_text("1")
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        run_local(Stage(list(range(4)), CrashOnce(flag), CapturedImage), out, workers=1)
    calls = []

    def counting(task):
        calls.append(task)
        yield from rows_of(task)

    run_local(Stage(list(range(4)), counting, CapturedImage), out, workers=1)
    assert calls == [0, 1, 2, 3]
    assert len(ShardReader(out)) == 12

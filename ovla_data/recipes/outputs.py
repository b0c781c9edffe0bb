"""What the recipes share: their output folder's life cycle, stage reports, progress bars.

A recipe writes several shard sets under one folder. While it runs the folder holds
``.recipe-running``; its summary JSON (``demo.json``, ``add-object.json``) is written last, so a
folder without it is an interrupted run. Only such folders are ever deleted (``overwrite``).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ovla_data.errors import OvlaError

RUNNING = ".recipe-running"

ProgressFactory = Callable[[str, int | None], AbstractContextManager[Callable[[int], None]]]
"""``(description, total) -> context manager yielding advance(n)``: how a caller shows bars."""


class RecipeError(OvlaError):
    """A recipe cannot run as asked (an output folder it must not touch, bad sizes)."""


@dataclass
class StageReport:
    """One stage: its name, rows written, wall seconds, output path and a one-line detail."""

    name: str
    rows: int
    seconds: float
    out: str
    detail: str = ""


def no_progress(description: str, total: int | None) -> AbstractContextManager:
    """A ``ProgressFactory`` that draws nothing."""

    @contextmanager
    def bar() -> Iterator[Callable[[int], None]]:
        yield lambda n=1: None

    return bar()


def start_recipe_dir(out: Path, marker: str, command: str, *, overwrite: bool) -> None:
    """Use an absent or empty folder; replace one this recipe made (finished or not) with
    ``overwrite``; refuse anything else, so a recipe never deletes a user's files."""
    if out.exists() and not out.is_dir():
        raise RecipeError(f"{out} exists and is not a directory")
    if out.exists() and any(out.iterdir()):
        if not ((out / marker).is_file() or (out / RUNNING).is_file()):
            raise RecipeError(f"{out} is not empty and was not made by ovla-data {command}: "
                              "choose a new or empty folder")
        if not overwrite:
            raise RecipeError(f"{out} holds an earlier {command} run: pass --overwrite to "
                              "replace it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / RUNNING).write_text(f"ovla-data {command} is running or was interrupted\n")


def finish_recipe_dir(out: Path, marker: str, report: Any) -> Path:
    """Write the summary (a dataclass) atomically and drop the running marker."""
    from ovla_data.shards import write_atomic

    shutil.rmtree(out / ".cache", ignore_errors=True)
    write_atomic(out / marker, json.dumps(asdict(report), indent=2) + "\n")
    (out / RUNNING).unlink(missing_ok=True)
    return out / marker

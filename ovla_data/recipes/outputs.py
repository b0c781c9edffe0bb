"""What the recipes share: their output folder's life cycle, stage reports, progress bars.

A recipe writes several shard sets under one folder. While it runs the folder holds
``.<recipe>-running``; its summary JSON (``demo.json``, ``add-object.json``, with ``recipe``
naming it) is written last, so a folder without it is an interrupted run. ``overwrite``
replaces only such a folder of the same recipe, and only when every entry in it is one the
recipe writes; entries named in ``keep`` (add-object's corrections log) survive it.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ovla_data.errors import OvlaError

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


def running_marker(recipe: str) -> str:
    return f".{recipe}-running"


def _made_by(out: Path, marker: str, recipe: str) -> bool:
    """Whether ``out`` holds a run of ``recipe``: its running marker, or its summary naming it."""
    if (out / running_marker(recipe)).is_file():
        return True
    try:
        return json.loads((out / marker).read_text(encoding="utf-8")).get("recipe") == recipe
    except (OSError, ValueError, AttributeError):
        return False


def start_recipe_dir(out: Path, marker: str, recipe: str, entries: set[str], *,
                     overwrite: bool, keep: tuple[str, ...] = ()) -> None:
    """Use an absent or empty folder; replace an earlier run of ``recipe`` (finished or not)
    with ``overwrite`` when it holds nothing but ``entries`` (what the recipe writes), keeping
    ``keep``; refuse anything else, so a recipe never deletes a user's files."""
    if out.exists() and not out.is_dir():
        raise RecipeError(f"{out} exists and is not a directory")
    present = sorted(os.listdir(out)) if out.exists() else []
    if present:
        if not _made_by(out, marker, recipe):
            raise RecipeError(f"{out} is not empty and was not made by ovla-data {recipe}: "
                              "choose a new or empty folder")
        ours = entries | {marker, running_marker(recipe), ".cache", *keep}
        foreign = [name for name in present if name not in ours]
        if foreign:
            raise RecipeError(f"{out} holds {foreign[0]!r}, which ovla-data {recipe} did not "
                              "write: move it away, or choose another folder")
        if not overwrite:
            state = "an interrupted" if not (out / marker).is_file() else "an earlier"
            raise RecipeError(f"{out} holds {state} ovla-data {recipe} run: pass --overwrite "
                              "to redo it" + (f" ({', '.join(keep)} is kept)" if keep else ""))
        for name in present:
            if name in keep:
                continue
            path = out / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    (out / running_marker(recipe)).write_text(
        f"ovla-data {recipe} is running or was interrupted\n")


def finish_recipe_dir(out: Path, marker: str, recipe: str, report: Any) -> Path:
    """Write the summary (a dataclass, plus ``recipe``) atomically; drop the running marker."""
    from ovla_data.shards import write_atomic

    shutil.rmtree(out / ".cache", ignore_errors=True)
    data = {"recipe": recipe, **asdict(report)}
    write_atomic(out / marker, json.dumps(data, indent=2) + "\n")
    (out / running_marker(recipe)).unlink(missing_ok=True)
    return out / marker

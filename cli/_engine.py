"""The ``--engine`` options shared by the commands whose work an engine schedules."""

from __future__ import annotations

from typing import Any

import typer

ENGINE = typer.Option("local", "--engine", help="local (one process per core) or ray.")
RAY_ADDRESS = typer.Option(None, "--ray-address",
                           help="A running Ray cluster (default: start a local one).")
CONCURRENCY = typer.Option(None, "--concurrency", help="Ray actors (default: one per CPU).")


def engine_from(name: str, workers: int | None, address: str | None,
                concurrency: int | None) -> Any:
    from ovla_data.engines import make_engine

    return make_engine(name, workers=workers, address=address, concurrency=concurrency)

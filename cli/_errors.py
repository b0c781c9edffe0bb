"""One table that turns known errors into one-line messages and exit codes.

Anything not in the table is a bug: it keeps its traceback. ``--debug`` (or ``OVLA_DEBUG=1``)
shows the traceback of mapped errors too.
"""

from __future__ import annotations

import os

import typer
from typer.core import TyperGroup

from ovla_data.errors import OvlaError

CLI_ERROR_MAPPINGS: dict[type[BaseException], int] = {
    OvlaError: 2,
    FileNotFoundError: 2,
    IsADirectoryError: 2,
    NotADirectoryError: 2,
    PermissionError: 2,
}
"""Exception type -> exit code; the most specific matching type wins (checked in MRO order)."""


def exit_code_for(err: BaseException) -> int | None:
    for cls in type(err).__mro__:
        if cls in CLI_ERROR_MAPPINGS:
            return CLI_ERROR_MAPPINGS[cls]
    return None


def one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.strerror:
        text = f"{err.strerror}: {err.filename}" if err.filename else err.strerror
    else:
        text = str(err) or type(err).__name__
    return " ".join(text.split())


def debug_enabled(ctx: typer.Context) -> bool:
    return bool(ctx.meta.get("ovla_debug")) or os.environ.get("OVLA_DEBUG", "") not in ("", "0")


class OvlaGroup(TyperGroup):
    """The root command group: maps known errors at the one place every command passes."""

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except Exception as err:
            code = exit_code_for(err)
            if code is None or debug_enabled(ctx):
                raise
            typer.echo(f"ovla-data: error: {one_line(err)}", err=True)
            raise typer.Exit(code) from None

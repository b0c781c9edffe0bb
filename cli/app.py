"""The ``ovla-data`` command: one Typer app composed from one module per command."""

from __future__ import annotations

import typer

from ovla_data import __version__
from ovla_data.cli import (
    add_object_cmd,
    annotate_cmd,
    capture,
    demo_cmd,
    eval_cmd,
    export_cmd,
    inspect_cmd,
    mix_cmd,
    preview_cmd,
    review_cmd,
    stats_cmd,
    templates_cmd,
    validate_cmd,
)
from ovla_data.cli._errors import OvlaGroup

app = typer.Typer(
    name="ovla-data",
    cls=OvlaGroup,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"ovla-data {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    ctx: typer.Context,
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks of known errors too."),
) -> None:
    """Build ObjectVLA-style grounding data: capture -> annotate -> review -> mix.

    Example: ovla-data templates render --object apple --box 64,48,320,240 --size 640x480
    """
    ctx.meta["ovla_debug"] = debug


app.command("demo")(demo_cmd.demo)
app.add_typer(capture.app, name="capture")
app.command("annotate")(annotate_cmd.annotate)
app.command("eval")(eval_cmd.evaluate)
app.command("review")(review_cmd.review)
app.add_typer(templates_cmd.app, name="templates")
app.command("inspect")(inspect_cmd.inspect)
app.command("validate")(validate_cmd.validate)
app.command("mix")(mix_cmd.mix)
app.command("export")(export_cmd.export)
app.command("add-object")(add_object_cmd.add_object)
app.command("preview")(preview_cmd.preview)
app.command("stats")(stats_cmd.stats)


def main() -> None:
    app()

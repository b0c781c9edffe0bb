"""``ovla-data templates``: list the grounding templates and render an answer."""

from __future__ import annotations

import typer

from ovla_data import templates
from ovla_data.cli._parsing import parse_box, parse_size

app = typer.Typer(help="Grounding templates: how a pixel box becomes text for a VLM.",
                  no_args_is_help=True)


@app.command("list")
def list_templates() -> None:
    """List the grounding templates that ship with ovla-data.

    Example: ovla-data templates list
    """
    for name in templates.list_templates():
        template = templates.get_template(name)
        marker = " (default)" if name == templates.DEFAULT_TEMPLATE else ""
        typer.echo(f"{name}{marker}\t{template.description}")


@app.command("render")
def render(
    object_name: str = typer.Option(..., "--object", help="The object's name."),
    box: str = typer.Option(..., "--box", help="x1,y1,x2,y2 in pixels on the original image."),
    size: str = typer.Option(..., "--size", help="The image's WIDTHxHEIGHT in pixels."),
    template: str = typer.Option(templates.DEFAULT_TEMPLATE, "--template", "-t",
                                 help="Template name (see `ovla-data templates list`)."),
    min_pixels: int | None = typer.Option(None, "--min-pixels",
                                          help="qwen2.5-vl: smart_resize min_pixels."),
    max_pixels: int | None = typer.Option(None, "--max-pixels",
                                          help="qwen2.5-vl: smart_resize max_pixels."),
    question: bool = typer.Option(False, "--question", help="Print the question line first."),
) -> None:
    """Render the grounding answer for one box.

    Example: ovla-data templates render --template qwen2-vl --object apple
    --box 64,48,320,240 --size 640x480
    """
    xyxy = parse_box(box)
    width, height = parse_size(size)
    answer = templates.render_grounding(template, object_name, xyxy, width, height,
                                        min_pixels=min_pixels, max_pixels=max_pixels)
    if question:
        typer.echo(templates.render_question(object_name))
    typer.echo(answer)

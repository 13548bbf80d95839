"""The `stbtools` command."""

from __future__ import annotations

import typer

from stbtools import __version__
from stbtools.cli.annotate import app as annotate_app
from stbtools.cli.cad import app as cad_app
from stbtools.cli.capture import app as capture_app
from stbtools.cli.complete import app as complete_app
from stbtools.cli.dataset import app as dataset_app
from stbtools.cli.demo import demo
from stbtools.cli.denoise import denoise
from stbtools.cli.plan import app as plan_app
from stbtools.cli.report import report
from stbtools.cli.run import run
from stbtools.cli.segment import segment
from stbtools.cli.synth import app as synth_app

app = typer.Typer(
    name="stbtools",
    help="Dataset tooling for robotic strawberry harvesting under occlusion: RGB-D frames to clean "
    "per-berry point clouds, completed berries and evaluation.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.command()(demo)
app.command()(denoise)
app.command()(segment)
app.command()(run)
app.command()(report)
app.add_typer(dataset_app, name="dataset")
app.add_typer(capture_app, name="capture")
app.add_typer(complete_app, name="complete")
app.add_typer(plan_app, name="plan")
app.add_typer(cad_app, name="cad")
app.add_typer(annotate_app, name="annotate")
app.add_typer(synth_app, name="synth")


def _version(value: bool) -> None:
    if value:
        print(f"stbtools {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """Dataset tooling for robotic strawberry harvesting under occlusion."""

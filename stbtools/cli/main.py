"""The `stbtools` command: every command group is imported only when it runs, so that
``stbtools --help`` answers at once (no scipy, Open3D or torch is loaded for it).

No command takes a default subcommand: a path can never be mistaken for one, and a command name
can never be mistaken for a path.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING

import typer
from typer.core import TyperGroup

from stbtools import __version__
from stbtools.batch import DEBUG_ENV
from stbtools.cli.common import SETTINGS

if TYPE_CHECKING:
    # typer vendors click as typer._click and TyperGroup's methods take its types; click itself is
    # not a dependency (annotations are never evaluated, so this import is for mypy alone).
    from typer import _click as click

# name -> (module, one-line help), in the order of the pipeline.
COMMANDS = {
    "demo": ("stbtools.cli.demo", "Run every stage on built-in synthetic data and write a report."),
    "capture": (
        "stbtools.cli.capture",
        "Captures (folders, TUM, RealSense, ROS bags, Isaac Sim, image sets) to frames folders.",
    ),
    "denoise": ("stbtools.cli.denoise", "Depth frames to clean scene clouds (median blur, voxel density filter)."),
    "segment": ("stbtools.cli.segment", "Per-berry clouds from masks (or colour) and denoised depth."),
    "fuse": ("stbtools.cli.fuse", "Fuse the registered views of each scene (several views of one plant)."),
    "annotate": ("stbtools.cli.annotate", "Label partial clouds with the CAD template, and review labels."),
    "complete": ("stbtools.cli.complete", "Complete partial berry clouds (learned, template, geometric)."),
    "train": ("stbtools.cli.train", "Train the learned completion on published-format pairs."),
    "plan": ("stbtools.cli.plan", "Grasp plans for the Unitree Z1: target, occupancy, grasp, IK, path."),
    "evaluate": ("stbtools.cli.evaluate", "Offline grasp evaluation on scenes of known geometry."),
    "run": ("stbtools.cli.run", "Denoise, segment, complete and plan captured frames, from one TOML config."),
    "synth": ("stbtools.cli.synth", "Synthetic scenes seen by a simulated D435i, clusters, extra occlusion."),
    "cad": ("stbtools.cli.cad", "Strawberry CAD templates: generate, import, check."),
    "dataset": ("stbtools.cli.dataset", "Dataset folders: validate, split by berry, statistics, export."),
    "view": ("stbtools.cli.view", "Pictures of partials, completions and their truth, errors coloured."),
    "report": ("stbtools.cli.report", "HTML, Markdown and JSON reports of a results folder."),
}


class LazyGroup(TyperGroup):
    """The top-level group: its commands are listed from :data:`COMMANDS` and imported when used."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        module = importlib.import_module(COMMANDS[cmd_name][0])
        command = typer.main.get_command(module.app)
        command.name = cmd_name
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        with formatter.section("Commands"):
            formatter.write_dl([(name, text) for name, (_, text) in COMMANDS.items()])


app = typer.Typer(
    cls=LazyGroup,
    name="stbtools",
    no_args_is_help=True,
    rich_markup_mode=None,
    add_completion=True,
    pretty_exceptions_enable=False,
    context_settings=SETTINGS,
    help="Dataset tooling for robotic strawberry harvesting under occlusion: RGB-D frames to clean "
    "per-berry point clouds, completed berries, grasp plans and evaluation reports.",
)


def _version(value: bool) -> None:
    if value:
        print(f"stbtools {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
    debug: bool = typer.Option(
        False, "--debug", help="Show the traceback of an unexpected error (e.g. to report a bug)."
    ),
) -> None:
    """Dataset tooling for robotic strawberry harvesting under occlusion."""
    if debug:
        os.environ[DEBUG_ENV] = "1"  # worker processes inherit it
    from stbtools.batch import keep_freed_memory

    keep_freed_memory()  # a setting of the whole process, so the command sets it; forked workers inherit it

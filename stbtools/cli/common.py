"""What every command shares: error reporting, the options of every batch, progress and the
closing summary.

Typed errors from the library become one red line and exit status 2 here, and only here; a sample
that failed makes the exit status 1; an unexpected exception is one line too (``--debug`` shows its
traceback) and exit status 3.
"""

from __future__ import annotations

import functools
import json
import os
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, Task, TextColumn, TimeRemainingColumn
from rich.text import Text

from stbtools.batch import DEBUG_ENV, ExecutionConfig, Outcome, execution
from stbtools.errors import StbError
from stbtools.io.paths import outside_reads

# No markup: what is printed holds paths and names, and a "[/]" in one is text, not a tag.
console = Console(stderr=True, highlight=False, markup=False)
out = Console(highlight=False, markup=False)
SETTINGS = {"help_option_names": ["-h", "--help"]}


def printable(text: object) -> str:
    """``text`` safe for a terminal: every character that is not printable (ESC, BEL, other control
    characters, bidirectional overrides) as its Python escape, so that a name cannot move the
    cursor, set the title or clear the screen. Every line that shows a name or a path uses it."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in str(text))


def typer_app(help: str, **kwargs: Any) -> typer.Typer:
    """A command group as every group of stbtools is made: -h, help text shown as written (no rich
    markup, so that "[segment]" stays), no shell-completion commands, no pretty tracebacks."""
    return typer.Typer(
        help=help,
        no_args_is_help=True,
        rich_markup_mode=None,
        add_completion=False,
        pretty_exceptions_enable=False,
        context_settings=SETTINGS,
        **kwargs,
    )


@dataclass(frozen=True)
class OutputOptions:
    """How a command treats its output folder and the paths written inside its inputs."""

    overwrite: bool = False
    """Replace this stage's earlier results in OUT (made with another config or other inputs);
    nothing else in OUT is touched, and a folder of another stage is refused."""
    allow_outside: bool = False
    """Read the paths written inside input files (scene.json clouds, TUM lists, split files) even
    where they point outside their folder."""


JSON_OPTION = typer.Option(False, "--json", help="Print the result as JSON on stdout (messages go to stderr).")


def print_json(doc: object) -> None:
    """Machine output: one JSON document on stdout."""
    print(json.dumps(doc, indent=2, sort_keys=True))


def error_line(message: str) -> None:
    """One unwrapped line on stderr, so that a long path stays greppable."""
    console.print(Text("error: ", style="bold red") + Text(printable(message)), soft_wrap=True)


def reports_errors(fn: Callable) -> Callable:
    """Turn a typed stbtools error into one line on stderr and exit status 2; Ctrl-C into one line
    and 130; anything else into one line and 3 (with the traceback under ``--debug``)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except StbError as exc:
            error_line(str(exc))
            raise typer.Exit(exc.exit_code) from None
        except OSError as exc:  # the file system refused: a full disk, a read-only folder, a name too long
            where = f"{exc.filename}: " if exc.filename else ""
            error_line(f"{where}{exc.strerror or exc}")
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            error_line("interrupted; what was written is complete, and the same command resumes")
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - the one place an unforeseen error becomes a line
            if os.environ.get(DEBUG_ENV):
                traceback.print_exc()
            text = " ".join(str(exc).split())[:300]
            error_line(f"unexpected {type(exc).__name__}{': ' + text if text else ''} (--debug shows the traceback)")
            raise typer.Exit(3) from None

    return wrapper


class _RateColumn(ProgressColumn):
    def render(self, task: Task) -> Text:
        return Text(f"{task.speed:.1f}/s" if task.speed else "", style="cyan")


class _Advance:
    """The per-sample callback of a progress bar: each outcome advances it; ``expect`` (called by
    a batch with its number of samples) grows its total, so that chained stages add up."""

    def __init__(self, progress: Progress, task: Any) -> None:
        self.progress, self.task, self.failures, self.expected = progress, task, 0, 0

    def expect(self, count: int) -> None:
        self.expected += count
        self.progress.update(self.task, total=self.expected)

    def step(self, description: str, total: int) -> None:
        """Start a new bar (a multi-step command's next step)."""
        self.task = self.progress.add_task(description, total=total or None, failed="")
        self.failures, self.expected = 0, 0

    def __call__(self, outcome: Outcome) -> None:
        self.failures += outcome.status == "failed"
        self.progress.update(self.task, advance=1, failed=f"{self.failures} failed" if self.failures else "")


@contextmanager
def batch_progress(description: str | None) -> Iterator[_Advance]:
    """A rich progress bar (count, rate, time left); yields the per-sample callback. With no
    description, bars start with the callback's ``step``."""
    columns = (
        TextColumn("{task.description}", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        _RateColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[failed]}", style="red"),
    )
    with Progress(*columns, console=console, transient=False) as progress:
        yield _Advance(progress, None if description is None else progress.add_task(description, total=None, failed=""))


R = TypeVar("R")


def run_stage(
    description: str,
    runner: Callable[..., R],
    src: Path | None,
    out_dir: Path,
    config: Any,
    run: ExecutionConfig,
    options: OutputOptions,
) -> R:
    """Run one stage's folder runner (its outcomes, or a :class:`~stbtools.stage.StageRun`) as every command does: its execution settings, the path
    rule, a progress bar."""
    with execution(run), outside_reads(options.allow_outside), batch_progress(description) as advance:
        args = (out_dir,) if src is None else (src, out_dir)
        return runner(*args, config, overwrite=options.overwrite, on_outcome=advance)


def summarise(
    outcomes: Sequence[Outcome],
    out_dir: Path,
    what: str,
    lines: Sequence[str] = (),
    *,
    next_step: str = "",
    quiet: bool = False,
) -> None:
    """Print what happened (done, resumed and failed counts, then ``lines``: the stage's own
    summary; on stderr when ``quiet``, for a command whose stdout is JSON), where to look next,
    and each failure's one-line reason; exit 1 if any failed."""
    shown = console if quiet else out
    counts = {s: sum(o.status == s for o in outcomes) for s in ("done", "skipped", "failed")}
    shown.print(
        f"{what}: {counts['done']} done"
        + (f", {counts['skipped']} already done (resumed)" if counts["skipped"] else "")
        + (", " if counts["failed"] else ""),
        Text(f"{counts['failed']} failed", style="red") if counts["failed"] else "",
        sep="",
        soft_wrap=True,
    )
    for line in lines:
        shown.print(Text(f"  {printable(line)}"), soft_wrap=True)
    shown.print(Text(f"output: {printable(out_dir)}"), soft_wrap=True)
    if next_step:
        shown.print(Text(f"next: {printable(next_step)}"), soft_wrap=True)
    for outcome in outcomes:
        if outcome.status == "failed":
            error_line(f"{outcome.sample}: {outcome.message}")
    if counts["failed"]:
        raise typer.Exit(1)

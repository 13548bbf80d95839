"""What every command shares: error reporting, batch progress and the closing summary.

Typed errors from the library become one red line and exit status 2 here, and only here.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import typer
from rich.console import Console
from typer.core import TyperGroup
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, Task, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from stbtools.batch import Outcome
from stbtools.errors import StbError

console = Console(stderr=True, highlight=False)
out = Console(highlight=False)


class DefaultCommandGroup(TyperGroup):
    """A command group whose arguments go to its ``run`` command unless they name another one:
    ``stbtools complete IN OUT`` runs, ``stbtools complete train ...`` trains."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            args = ["run", *args]
        return super().parse_args(ctx, args)


def error_line(message: str) -> None:
    """One unwrapped line on stderr, so that a long path stays greppable."""
    console.print(Text("error: ", style="bold red") + Text(message), soft_wrap=True)


def reports_errors(fn: Callable) -> Callable:
    """Turn a typed stbtools error into one line on stderr and a non-zero exit status."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except StbError as exc:
            error_line(str(exc))
            raise typer.Exit(exc.exit_code) from None

    return wrapper


class _RateColumn(ProgressColumn):
    def render(self, task: Task) -> Text:
        return Text(f"{task.speed:.1f}/s" if task.speed else "", style="cyan")


@contextmanager
def batch_progress(description: str, total: int) -> Iterator[Callable[[Outcome], None]]:
    """A rich progress bar (count, rate, time left); yields the per-sample callback (an Outcome,
    or None for a step that is not a batch sample)."""
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), _RateColumn(),
               TimeRemainingColumn(), TextColumn("{task.fields[failed]}", style="red"))  # fmt: skip
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(description, total=total, failed="")
        failures = 0

        def advance(outcome: Outcome | None) -> None:
            nonlocal failures
            failures += outcome is not None and outcome.status == "failed"
            progress.update(task, advance=1, failed=f"{failures} failed" if failures else "")

        yield advance


def summarise(outcomes: Sequence[Outcome], out_dir: Path, what: str) -> None:
    """Print done/skipped/failed counts and each failure's one-line reason; exit 1 if any failed."""
    counts = {s: sum(o.status == s for o in outcomes) for s in ("done", "skipped", "failed")}
    table = Table(show_header=False, box=None, pad_edge=False)
    table.add_row("written", f"{counts['done']} {what}")
    if counts["skipped"]:
        table.add_row("already done", f"{counts['skipped']} (resumed)")
    if counts["failed"]:
        table.add_row("failed", Text(str(counts["failed"]), style="red"))
    table.add_row("output", str(out_dir))
    out.print(table)
    for outcome in outcomes:
        if outcome.status == "failed":
            error_line(f"{outcome.sample}: {outcome.message}")
    if counts["failed"]:
        raise typer.Exit(1)

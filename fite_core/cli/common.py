"""Shared CLI helpers: error display, progress bars."""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from typing import Any

import typer
from rich.console import Console
from rich.progress import BarColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.progress import Progress as RichProgress

from fite_core.errors import FiteError
from fite_core.progress import Progress, ProgressEvent

err_console = Console(stderr=True)


def fail(message: str, code: int = 2) -> None:
    """Print an error to stderr and exit with ``code``."""
    err_console.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


@contextlib.contextmanager
def library_errors() -> Iterator[None]:
    """Turn fite_core's typed errors into a clean message and exit code 2."""
    try:
        yield
    except FiteError as err:
        fail(str(err))


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, sort_keys=False) + "\n")


@contextlib.contextmanager
def progress_bar(enabled: bool = True) -> Iterator[Progress]:
    """A :class:`Progress` that drives a rich progress bar on stderr (one bar per stage)."""
    if not enabled:
        yield Progress()
        return
    bar = RichProgress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
    )
    tasks: dict[str, Any] = {}

    def on_event(ev: ProgressEvent) -> None:
        if ev.stage not in tasks:
            tasks[ev.stage] = bar.add_task(ev.stage, total=ev.total, info="")
        info = f"loss {ev.loss:.4g}" if ev.loss is not None else ev.message
        bar.update(tasks[ev.stage], completed=ev.step, total=ev.total, info=info)

    with bar:
        yield Progress(callback=on_event, min_interval_s=0.1)

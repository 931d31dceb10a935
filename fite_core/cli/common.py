"""Shared CLI helpers: error display, the catch-all for unexpected errors, progress bars.

Exit codes of every ``fite`` command: 0 success; 1 an input found invalid by ``fite data check``;
2 a usage error (unknown option or value), an input refused by fite_core (its typed error, one
line), or an unexpected error: one line naming it with a hint to report it; the traceback is only
shown with the global ``--debug`` option (``fite --debug COMMAND ...``) or ``FITE_DEBUG=1``.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.progress import Progress as RichProgress
from typer.core import TyperGroup

from fite_core.errors import FiteError
from fite_core.progress import Progress, ProgressEvent

if TYPE_CHECKING:
    from fite_core.body.model import BodyModel
    from fite_core.data.pose_sequence import PoseSequence

err_console = Console(stderr=True)
EXIT_ERROR = 2
DEBUG_ENVVAR = "FITE_DEBUG"
DEBUG_HELP = f"show the full traceback of an unexpected error (also {DEBUG_ENVVAR}=1)"
REPORT_HINT = (
    f"this is a bug in fite: please report it with the command you ran and the traceback that "
    f"`fite --debug ...` (or {DEBUG_ENVVAR}=1) prints"
)
_MAX_MESSAGE_CHARS = 300
# typer's own exceptions (its click) carry exit codes and usage messages: not errors to catch here.
_CLI_FLOW = (typer.Exit, typer.Abort, typer.TyperException)


def load_motion(poses: Path) -> PoseSequence:
    """The ``--poses`` of a command: a built-in motion's name (``dance``) that is not also a file or
    folder here, else a pose sequence file (any format of ``fite data``)."""
    from fite_core.data import load_pose_sequence
    from fite_core.data.poses import BUILTIN_MOTIONS, builtin_motion

    if str(poses) in BUILTIN_MOTIONS and not poses.exists():
        return builtin_motion(str(poses))
    return load_pose_sequence(poses)


BETAS_HELP = "the body's shape: comma-separated betas (the built-in body: up to 10, each in ±2; `fite body info`)"


def parse_betas(text: str | None) -> list[float] | None:
    """``"0.5,-1,0"`` as floats (``None`` stays ``None``); InvalidInputError when an item is not a number."""
    from fite_core.errors import InvalidInputError

    if text is None:
        return None
    try:
        return [float(t.strip()) for t in text.split(",")]
    except ValueError:
        raise InvalidInputError(
            f"--betas {text!r} is not a list of numbers", "comma-separated numbers, e.g. 1.5,-0.5"
        ) from None


def load_shaped_body(spec: str | Path, betas: str | None) -> BodyModel:
    """The body ``spec`` (``default`` or a model file), shaped by ``--betas`` when given."""
    from fite_core.body import load_body

    model = load_body(spec)
    shape = parse_betas(betas)
    return model if shape is None else model.shaped(shape)


def fail(message: str, code: int = EXIT_ERROR) -> None:
    """Print an error to stderr (one line, never wrapped) and exit with ``code``."""
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, markup=True, soft_wrap=True)
    raise typer.Exit(code)


def debug_enabled(ctx: typer.Context | None = None) -> bool:
    """Whether ``--debug`` (or ``FITE_DEBUG=1``) was given to the ``fite`` command of ``ctx``."""
    if ctx is not None and ctx.find_root().params.get("debug"):
        return True
    return os.environ.get(DEBUG_ENVVAR, "").strip().lower() in ("1", "true", "yes", "on")


def unexpected_message(err: BaseException) -> str:
    """One line for an unexpected error: its type, the first line of its message, and :data:`REPORT_HINT`."""
    text = " ".join(str(err).split())
    if len(text) > _MAX_MESSAGE_CHARS:
        text = text[: _MAX_MESSAGE_CHARS - 3] + "..."
    name = type(err).__name__
    return f"unexpected error: {name}: {text}; {REPORT_HINT}" if text else f"unexpected error: {name}; {REPORT_HINT}"


def handle_error(err: Exception, ctx: typer.Context | None = None) -> None:
    """Exit with code 2 and one line for ``err`` (a typed fite_core error or an unexpected one); with
    ``--debug``, an unexpected error is re-raised (its traceback shown). typer's exceptions pass through."""
    if isinstance(err, _CLI_FLOW):
        raise err
    if isinstance(err, FiteError):
        fail(str(err))
    if debug_enabled(ctx):
        raise err
    fail(unexpected_message(err))


@contextlib.contextmanager
def library_errors() -> Iterator[None]:
    """Turn fite_core's typed errors into a clean message and exit code 2; any other error goes on to
    the catch-all of the ``fite`` group (:class:`FiteGroup`)."""
    try:
        yield
    except FiteError as err:
        fail(str(err))


class FiteGroup(TyperGroup):
    """The ``fite`` command group, the CLI's catch-all: whatever a command raises goes through
    :func:`handle_error` (one line, exit code 2), so no command ends in a traceback unless ``--debug``
    (or ``FITE_DEBUG=1``) is given."""

    def invoke(self, ctx: typer.Context) -> Any:
        try:
            return super().invoke(ctx)
        except Exception as err:  # the catch-all, see the class docstring
            handle_error(err, ctx)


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

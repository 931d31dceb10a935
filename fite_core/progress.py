"""The one progress and cancellation interface of fite_core.

Every long computation takes a :class:`Progress` (default: :data:`NULL_PROGRESS`). It calls
:meth:`Progress.update` as it goes and :meth:`Progress.check_cancelled` at safe points
(between iterations, before writing artefacts). The CLI adapts it to a progress bar, the
worker to a job row and Celery state.

Example::

    def long_job(..., progress: Progress = NULL_PROGRESS):
        for step in range(total):
            progress.check_cancelled()
            ...
            progress.update("solve", step + 1, total, loss=loss)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from fite_core.errors import CancelledError


@dataclass(frozen=True)
class ProgressEvent:
    """One progress report.

    Attributes:
        stage: name of the current stage, e.g. ``"skinning.solve"``.
        step: steps done in this stage.
        total: steps in this stage, or ``None`` when unknown.
        loss: current loss, if the stage optimises something.
        eta_s: estimated seconds left in this stage, when it can be estimated.
        metrics: other figures worth showing (name -> value).
        message: free text for humans.
    """

    stage: str
    step: int
    total: int | None
    loss: float | None = None
    eta_s: float | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    message: str = ""

    @property
    def fraction(self) -> float | None:
        """Fraction of the stage done in [0, 1], or ``None`` when the total is unknown."""
        if not self.total:
            return None
        return min(max(self.step / self.total, 0.0), 1.0)


ProgressCallback = Callable[[ProgressEvent], None]


class Progress:
    """Progress reporting with cooperative cancellation.

    Args:
        callback: called with every :class:`ProgressEvent` (``None``: reports are dropped).
        cancel_requested: polled by :meth:`check_cancelled`; return ``True`` to stop the work.
        min_interval_s: reports closer together than this are dropped, except the last step
            of a stage and the first report of a new stage.
    """

    def __init__(
        self,
        callback: ProgressCallback | None = None,
        cancel_requested: Callable[[], bool] | None = None,
        min_interval_s: float = 0.0,
    ) -> None:
        self._callback = callback
        self._cancel_requested = cancel_requested
        self._min_interval_s = min_interval_s
        self._last_emit = 0.0
        self._stage: str | None = None
        self._stage_start = 0.0
        self._stage_first_step = 0

    def update(
        self,
        stage: str,
        step: int,
        total: int | None = None,
        *,
        loss: float | None = None,
        message: str = "",
        **metrics: float,
    ) -> None:
        """Report that ``step`` of ``total`` steps of ``stage`` are done."""
        now = time.monotonic()
        if stage != self._stage:
            self._stage, self._stage_start, self._stage_first_step = stage, now, step
            self._last_emit = 0.0
        is_last = total is not None and step >= total
        if self._callback is None:
            return
        if not is_last and now - self._last_emit < self._min_interval_s:
            return
        self._last_emit = now
        eta = None
        done = step - self._stage_first_step
        if total is not None and done > 0:
            eta = (now - self._stage_start) / done * max(total - step, 0)
        self._callback(ProgressEvent(stage, step, total, loss=loss, eta_s=eta, metrics=dict(metrics), message=message))

    def cancelled(self) -> bool:
        """Whether cancellation has been requested."""
        return bool(self._cancel_requested and self._cancel_requested())

    def check_cancelled(self) -> None:
        """Raise :class:`CancelledError` when cancellation has been requested."""
        if self.cancelled():
            raise CancelledError(f"cancelled during stage {self._stage or '(none)'}")


class CancelToken:
    """A thread-safe flag usable as ``Progress(cancel_requested=token.is_set)``."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()


NULL_PROGRESS = Progress()
"""A progress that reports nothing and is never cancelled."""

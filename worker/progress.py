"""fite_core's Progress adapted to a job row: throttled progress writes, a heartbeat, the log tail,
and cancellation read back from the row.

One background thread does every database write of a running job: at most one write per
``progress_interval_s`` (progress, log lines, heartbeat), and on each it reads
``cancel_requested`` and, when set, trips the job's :class:`CancelToken`, which fite_core polls at
its safe points. The worker's solo pool cannot answer Celery's revoke while a task runs, so the
row is how a cancel reaches it.

With the delivery's ``attempt``, each write is fenced: it changes the row only while the row is
``running`` under that attempt. When it is not (the reaper re-queued the job, or another worker took
it over), :attr:`JobReporter.superseded` is set and the token trips: a late zombie stops working
instead of writing over the newer attempt. The last flush (on exit) is tried again on a database
error (:data:`LAST_FLUSH_DELAYS_S`).

The job's time limit (``FITE_TIME_LIMIT_<KIND>_S``) is enforced the same cooperative way: at each
safe point, once the run is over its limit, the token trips and :attr:`JobReporter.over_time`
says why (the runner then fails the job naming the limit). The solo pool has no signal-based
time limits (Celery's ``time_limit`` is not applied by it), so a computation that reaches no safe
point runs on until it does.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.exc import SQLAlchemyError

from api.core.db.models import Job, JobState, utcnow
from api.core.db.session import Database
from api.core.logcontext import ContextFilter
from fite_core.progress import CancelToken, Progress, ProgressEvent

log = logging.getLogger(__name__)

HEARTBEAT_MIN_S = 5.0
LAST_FLUSH_DELAYS_S = (0.5, 1.0, 2.0, 4.0)  # waits between tries of the last flush on a database error
FAILURE_LOG_EVERY_S = 30.0  # while progress writes keep failing (a database outage), one warning this often


def clock() -> float:
    """The time limits' clock (monotonic seconds)."""
    return time.monotonic()


@dataclass(frozen=True)
class TimeLimit:
    """A job's time limit: seconds, and the setting that sets it (named in the job's error)."""

    seconds: float
    setting: str


@dataclass(frozen=True)
class OverTime:
    """Why a job was stopped by its time limit."""

    limit: TimeLimit
    elapsed_s: float
    stage: str

    @property
    def why(self) -> str:
        return (
            f"it ran for {self.elapsed_s:.1f} s (stage {self.stage or '(none)'}), over its limit of "
            f"{self.limit.seconds:g} s; raise {self.limit.setting} to let such jobs run longer"
        )


@dataclass
class WriteFailures:
    """The failed progress writes of one outage: the first is logged, then one in every
    :data:`FAILURE_LOG_EVERY_S` seconds (each tick tries again, and a database outage must not write a
    warning per progress interval), and the recovery once."""

    since: float | None = None
    count: int = 0
    logged_at: float = 0.0

    def failed(self, now: float) -> bool:
        """Count a failed write at ``now``; whether to log it."""
        self.count += 1
        if self.since is None:
            self.since = self.logged_at = now
            return True
        if now - self.logged_at >= FAILURE_LOG_EVERY_S:
            self.logged_at = now
            return True
        return False

    def recovered(self, now: float) -> tuple[float, int] | None:
        """A write worked at ``now``: (seconds failing, writes failed) when it ends an outage, else ``None``."""
        if self.since is None:
            return None
        out = (now - self.since, self.count)
        self.since, self.count = None, 0
        return out


class _TailFormatter(logging.Formatter):
    """A record's line without its traceback or stack: those stay in the operator's log, the tenant's
    ``log_tail`` says what failed and why. The worker's folders (``redact``: text -> its name, e.g. the
    data dir -> ``$FITE_DATA_DIR``) are written by name, so that the tail shows no server path."""

    def __init__(self, fmt: str, datefmt: str, redact: dict[str, str]) -> None:
        super().__init__(fmt, datefmt)
        self.redact = sorted(((k, v) for k, v in redact.items() if k), key=lambda kv: -len(kv[0]))

    def format(self, record: logging.LogRecord) -> str:
        record.message = record.getMessage()
        if self.usesTime():
            record.asctime = self.formatTime(record, self.datefmt)
        line = self.formatMessage(record)
        for text, name in self.redact:
            line = line.replace(text, name)
        return line


class _TailHandler(logging.Handler):
    def __init__(self, sink: JobReporter, redact: dict[str, str]) -> None:
        super().__init__(logging.INFO)
        self.sink = sink
        self.setFormatter(
            _TailFormatter("%(asctime)s %(levelname)s [job %(job_id)s] %(name)s: %(message)s", "%H:%M:%S", redact)
        )
        self.addFilter(ContextFilter())  # job_id on records made before api.core.logcontext was installed

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.sink.add_line(self.format(record))
        except Exception:  # a log line must never break the job
            self.handleError(record)


class JobReporter:
    """Collects progress and log lines of one job and writes them to its row from a thread."""

    def __init__(
        self,
        db: Database,
        job_id: str,
        interval_s: float,
        tail_lines: int,
        lease_timeout_s: float,
        time_limit: TimeLimit | None = None,
        attempt: int | None = None,
        redact: dict[str, str] | None = None,
    ) -> None:
        """``redact``: texts of the log tail's lines replaced by names (the worker's data dir by
        ``$FITE_DATA_DIR``)."""
        self.db = db
        self.job_id = job_id
        self.attempt = attempt  # the delivery's attempt: writes are fenced by it (None: unfenced)
        self.superseded = False
        self.interval_s = max(interval_s, 0.05)
        self.heartbeat_s = min(HEARTBEAT_MIN_S, lease_timeout_s / 3)
        self.token = CancelToken()
        self.progress = Progress(callback=self._on_event, cancel_requested=self._stop_requested)
        self.time_limit = time_limit
        self.over_time: OverTime | None = None
        self._started = clock()
        self._lock = threading.Lock()
        self._event: ProgressEvent | None = None
        self._dirty = False
        self._tail: collections.deque[str] = collections.deque(maxlen=tail_lines)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"job-{job_id}", daemon=True)
        self._handler = _TailHandler(self, dict(redact or {}))
        self.writes = 0

    def _stop_requested(self) -> bool:
        """Polled by fite_core at its safe points: a cancel, or the time limit passed."""
        if self.time_limit is not None and not self.token.is_set():  # a user's cancel comes first
            elapsed = clock() - self._started
            if elapsed > self.time_limit.seconds:
                with self._lock:
                    stage = self._event.stage if self._event is not None else ""
                self.over_time = OverTime(self.time_limit, elapsed, stage)
                self.token.cancel()
                log.warning("job %s is over its time limit: %s", self.job_id, self.over_time.why)
        return self.token.is_set()

    def load_tail(self, text: str) -> None:
        for line in text.splitlines():
            self._tail.append(line)

    def add_line(self, line: str) -> None:
        with self._lock:
            self._tail.append(line[:1000])
            self._dirty = True

    def _on_event(self, event: ProgressEvent) -> None:
        with self._lock:
            if self._event is None or self._event.stage != event.stage:
                self._tail.append(f"stage {event.stage}" + (f" ({event.total} steps)" if event.total else ""))
            self._event = event
            self._dirty = True

    def __enter__(self) -> JobReporter:
        logging.getLogger().addHandler(self._handler)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        logging.getLogger().removeHandler(self._handler)
        for wait in (*LAST_FLUSH_DELAYS_S, None):
            try:
                self.flush()
                return
            except SQLAlchemyError as err:
                if wait is None:  # the runner's final write carries the tail and is tried again too
                    log.warning("last progress write of %s failed: %s", self.job_id, err)
                    return
                log.warning("last progress write of %s failed (%s); trying again in %g s", self.job_id, err, wait)
                time.sleep(wait)

    def _run(self) -> None:
        last = clock()
        failures = WriteFailures()
        while not self._stop.wait(self.interval_s):
            # wall time, not counted waits: a thread that was starved (the GIL held by a long native call)
            # beats as soon as it runs again
            if self._dirty or clock() - last >= self.heartbeat_s:
                last = clock()
                try:
                    self.flush()
                except Exception as err:  # the DB may blip or restart; the next tick tries again
                    if failures.failed(clock()):
                        log.warning(
                            "progress write of %s failed (%d in a row; tried again every tick): %s",
                            self.job_id,
                            failures.count,
                            err,
                        )
                    continue
                back = failures.recovered(clock())
                if back is not None:
                    log.info("progress writes of %s work again after %.1f s (%d failed)", self.job_id, *back)

    def flush(self) -> None:
        """One write: progress, tail and heartbeat; reads the cancel flag."""
        with self._lock:
            event, self._dirty = self._event, False
            tail = "\n".join(self._tail)
        values: dict[str, Any] = {"log_tail": tail, "heartbeat_at": utcnow()}
        if event is not None:
            values.update(stage=event.stage, step=event.step, total=event.total, fraction=event.fraction)
            values.update(loss=event.loss, eta_s=event.eta_s, message=event.message or None)
        where = Job.id == self.job_id
        if self.attempt is not None:
            where = where & (Job.attempts == self.attempt) & (Job.state == JobState.RUNNING.value)
        with self.db.transaction() as s:
            written = s.execute(update(Job).where(where).values(**values).execution_options(synchronize_session=False))
            cancel = s.scalar(select(Job.cancel_requested).where(Job.id == self.job_id))
        if cancel is None:
            self.token.cancel()  # the job was deleted: stop working on it
            return
        if written.rowcount == 0:  # fenced out: another attempt owns the row now
            if not self.superseded:
                log.warning("job %s: attempt %s is no longer the job's; stopping it", self.job_id, self.attempt)
            self.superseded = True
            self.token.cancel()
            return
        if cancel:
            self.token.cancel()
        self.writes += 1

    @property
    def tail(self) -> str:
        with self._lock:
            return "\n".join(self._tail)

"""fite_core's Progress adapted to a job row: throttled progress writes, a heartbeat, the log tail,
and cancellation read back from the row.

One background thread does every database write of a running job: at most one write per
``progress_interval_s`` (progress, log lines, heartbeat), and on each it reads
``cancel_requested`` and, when set, trips the job's :class:`CancelToken`, which fite_core polls at
its safe points. The worker's solo pool cannot answer Celery's revoke while a task runs, so the
row is how a cancel reaches it.
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Any

from api.db.models import Job, utcnow
from api.db.session import Database
from fite_core.progress import CancelToken, Progress, ProgressEvent

log = logging.getLogger(__name__)

HEARTBEAT_MIN_S = 5.0


class _TailHandler(logging.Handler):
    def __init__(self, sink: JobReporter) -> None:
        super().__init__(logging.INFO)
        self.sink = sink
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.sink.add_line(self.format(record))
        except Exception:  # a log line must never break the job
            self.handleError(record)


class JobReporter:
    """Collects progress and log lines of one job and writes them to its row from a thread."""

    def __init__(self, db: Database, job_id: str, interval_s: float, tail_lines: int, lease_timeout_s: float) -> None:
        self.db = db
        self.job_id = job_id
        self.interval_s = max(interval_s, 0.05)
        self.heartbeat_s = min(HEARTBEAT_MIN_S, lease_timeout_s / 3)
        self.token = CancelToken()
        self.progress = Progress(callback=self._on_event, cancel_requested=self.token.is_set)
        self._lock = threading.Lock()
        self._event: ProgressEvent | None = None
        self._dirty = False
        self._tail: collections.deque[str] = collections.deque(maxlen=tail_lines)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"job-{job_id}", daemon=True)
        self._handler = _TailHandler(self)
        self.writes = 0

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
        self.flush()

    def _run(self) -> None:
        waited = 0.0
        while not self._stop.wait(self.interval_s):
            waited += self.interval_s
            if self._dirty or waited >= self.heartbeat_s:
                waited = 0.0
                try:
                    self.flush()
                except Exception as err:  # the DB may blip; the next tick tries again
                    log.warning("progress write of %s failed: %s", self.job_id, err)

    def flush(self) -> None:
        """One write: progress, tail and heartbeat; reads the cancel flag."""
        with self._lock:
            event, self._dirty = self._event, False
            tail = "\n".join(self._tail)
        with self.db.transaction() as s:
            job = s.get(Job, self.job_id)
            if job is None:
                self.token.cancel()  # the job was deleted: stop working on it
                return
            if event is not None:
                job.stage, job.step, job.total = event.stage, event.step, event.total
                job.fraction, job.loss, job.eta_s = event.fraction, event.loss, event.eta_s
                job.message = event.message or None
            job.log_tail = tail
            job.heartbeat_at = utcnow()
            if job.cancel_requested:
                self.token.cancel()
        self.writes += 1

    @property
    def tail(self) -> str:
        with self._lock:
            return "\n".join(self._tail)

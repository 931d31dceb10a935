"""The life of a job inside a worker: claim the row, run the fite_core work with a reporter, and
record the outcome (succeeded, failed with what and why, cancelled), then call the webhook.

A job whose worker died is re-queued by the reaper (api/core/reaper.py) once its heartbeat is older than
the lease; the next delivery claims it with the next attempt number and resumes from the checkpoint
in the job's scratch folder (a delivery that finds the row ``running`` with a stale heartbeat takes
it over the same way). A delivery that finds the job terminal, or running under a live worker (a
duplicate delivery), does nothing.

Every write of a delivery to its job row is fenced by the delivery's attempt number: it changes the
row only while the row is ``running`` under that attempt, so a late zombie (a worker presumed dead
that wakes up) changes nothing once the job was re-queued or taken over; its reporter then stops
the work, and it neither records an outcome nor removes the scratch folder the new attempt uses.
The final row write and the reporter's last flush are retried on a database error
(:data:`FINAL_WRITE_DELAYS_S`); a row they could not write stays ``running`` with its heartbeat
ageing, and the reaper sends it again (the scratch folder, checkpoint included, is kept).

A training (train-queue) job whose tenant already runs as many training jobs as its limit allows
stays ``queued`` with a message saying so, and its task is sent again with a countdown: it starts
when a slot frees. Claims of one tenant's training jobs take the tenant's row lock first, so two
workers never both fill the last slot (PostgreSQL: a row lock; SQLite: the database write lock).
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import func, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session
from sqlalchemy.sql.elements import ColumnElement

from api.core.auth import effective_limit, touch_tenant
from api.core.db.models import Job, JobKind, JobState, Tenant, utcnow
from api.core.logcontext import job_context
from api.core.queue import TRAIN_QUEUE
from api.core.reaper import MAX_ATTEMPTS
from api.core.services import Services
from api.core.settings import Settings
from fite_core.errors import is_disk_full
from fite_core.progress import Progress
from worker.progress import JobReporter, TimeLimit

log = logging.getLogger(__name__)
T = TypeVar("T")

WAIT_RETRY_S = 5.0  # a job waiting for its tenant's training limit is looked at again after this long
WORKER_NAME = f"{socket.gethostname()}:{os.getpid()}"
FINAL_WRITE_DELAYS_S = (0.5, 1.0, 2.0, 4.0, 8.0, 15.0)  # waits between tries of a write that must land (~30 s)
CLAIM_DELAYS_S = (0.5, 1.0, 2.0)


def retried(what: str, fn: Callable[[], T], delays: tuple[float, ...]) -> T:
    """``fn()``, tried again after each of ``delays`` seconds while it raises a database error."""
    for wait in (*delays, None):
        try:
            return fn()
        except SQLAlchemyError as err:
            if wait is None:
                raise
            log.warning("%s failed (%s: %s); trying again in %g s", what, type(err).__name__, err, wait)
            time.sleep(wait)
    raise AssertionError("unreachable")


def fenced(job_id: str, attempt: int) -> ColumnElement[bool]:
    """The row of ``job_id`` while it is ``running`` under ``attempt`` (the fence of a delivery's writes)."""
    return (Job.id == job_id) & (Job.attempts == attempt) & (Job.state == JobState.RUNNING.value)


class InputMissingError(Exception):
    """An input of the job (a row or a stored file) no longer exists."""


@dataclass
class JobContext:
    """What a task's body gets: the job's id and parameters, services, progress and scratch space."""

    services: Services
    job_id: str
    kind: str
    target_id: str
    params: dict[str, Any]
    reporter: JobReporter
    scratch: Path
    tenant_id: str
    attempt: int = 0
    resumed_from: int | None = field(default=None)

    @property
    def progress(self) -> Progress:
        return self.reporter.progress

    def checkpoint(self, name: str = "train.ckpt.pt") -> tuple[Path, Path | None]:
        """The checkpoint path of this job, and the same path when a previous delivery left one."""
        from fite_core.train import checkpoint_step

        path = self.scratch / name
        if not path.is_file():
            return path, None
        step = checkpoint_step(path)
        self.resumed_from = step
        with self.services.db.transaction() as s:
            s.execute(
                update(Job)
                .where(fenced(self.job_id, self.attempt))
                .values(resumed_from_step=step)
                .execution_options(synchronize_session=False)
            )
        log.info("job %s resumes from step %d (checkpoint of an earlier delivery)", self.job_id, step)
        return path, path


def _now_minus(seconds: float) -> datetime:
    return utcnow() - timedelta(seconds=seconds)


def _aware(dt: datetime | None) -> datetime | None:
    """``dt`` with UTC as its zone when it has none (SQLite gives naive datetimes back)."""
    return dt if dt is None or dt.tzinfo else dt.replace(tzinfo=UTC)


@dataclass(frozen=True)
class Waiting:
    """The job stays queued: its tenant's running training jobs fill the tenant's limit."""

    running: int
    limit: int

    @property
    def message(self) -> str:
        return f"waiting: {self.running} of {self.limit} training jobs of this tenant are running"


def running_training_jobs(session: Session, tenant_id: str, lease_timeout_s: float, exclude: str) -> int:
    """The tenant's train-queue jobs that run under a live worker (a silent one's job does not hold a slot)."""
    kinds = [k.value for k in JobKind if k.queue == TRAIN_QUEUE]
    return (
        session.scalar(
            select(func.count()).where(
                Job.tenant_id == tenant_id,
                Job.kind.in_(kinds),
                Job.state == JobState.RUNNING.value,
                Job.heartbeat_at > _now_minus(lease_timeout_s),
                Job.id != exclude,
            )
        )
        or 0
    )


def _training_slot(services: Services, s: Session, job: Job) -> Waiting | None:
    """With the tenant's row locked: ``None`` when the job may start, else how it waits."""
    touch_tenant(s, job.tenant_id)
    s.refresh(job)  # SQLite read the row before the lock: read it again under it
    if JobState(job.state) is not JobState.QUEUED or job.cancel_requested:
        return None  # the checks of claim() see the new state
    tenant = s.get(Tenant, job.tenant_id)
    limit = effective_limit(tenant, services.settings.tenant_max_training_jobs) if tenant else 1
    running = running_training_jobs(s, job.tenant_id, services.settings.lease_timeout_s, exclude=job.id)
    return Waiting(running, limit) if running >= limit else None


def send_later(services: Services, job_id: str, kind: JobKind, countdown_s: float) -> None:
    """Send the job's task again, to be run in ``countdown_s`` seconds. On a broker error the job stays
    ``queued`` (its row was touched at this delivery): the reaper sends it again after its grace period."""
    try:
        services.celery.send_task(
            kind.task_name, args=[job_id], queue=kind.queue, task_id=job_id, countdown=countdown_s
        )
    except Exception as err:  # kombu/redis raise many kinds
        log.warning(
            "job %s: its task could not be sent again (%s: %s); the reaper will", job_id, type(err).__name__, err
        )


def claim(services: Services, job_id: str) -> Job | None:
    """Mark the job running under this worker; ``None`` when there is nothing to do now (a training job
    over its tenant's limit stays queued, and its task comes back after :data:`WAIT_RETRY_S`).
    Tried again on a database error (a claim that never lands leaves the row queued for the reaper)."""
    return retried(f"claim of job {job_id}", lambda: _claim(services, job_id), CLAIM_DELAYS_S)


def _claim(services: Services, job_id: str) -> Job | None:
    settings = services.settings
    waiting: tuple[JobKind, Waiting] | None = None
    with services.db.transaction() as s:
        job = s.get(Job, job_id, with_for_update=True)
        if job is not None and job.state == JobState.QUEUED.value and JobKind(job.kind).queue == TRAIN_QUEUE:
            slot = _training_slot(services, s, job)  # locks the tenant's row until the end of this transaction
            if slot is not None:
                job.message = slot.message
                job.heartbeat_at = utcnow()  # this delivery was handled: the reaper leaves the job alone
                waiting = (JobKind(job.kind), slot)
        if waiting is None:
            return _claim_row(settings, s, job_id, job)
    log.info("job %s %s", job_id, waiting[1].message)
    send_later(services, job_id, waiting[0], WAIT_RETRY_S)
    return None


def _claim_row(settings: Settings, s: Session, job_id: str, job: Job | None) -> Job | None:
    if job is None:
        log.warning("job %s does not exist (deleted?); task dropped", job_id)
        return None
    state = JobState(job.state)
    if state.is_terminal():
        log.info("job %s is already %s; delivery ignored", job_id, state.value)
        return None
    if job.cancel_requested:
        job.state, job.finished_at, job.message = JobState.CANCELLED.value, utcnow(), "cancelled before it started"
        return None
    beat = _aware(job.heartbeat_at)
    if state is JobState.RUNNING and job.worker != WORKER_NAME and beat and beat > _now_minus(settings.lease_timeout_s):
        log.info("job %s runs on live worker %s; duplicate delivery ignored", job_id, job.worker)
        return None
    if job.attempts >= MAX_ATTEMPTS:
        job.state, job.finished_at = JobState.FAILED.value, utcnow()
        job.error_what = "the job was abandoned"
        job.error_why = f"its worker died {job.attempts} times while running it"
        return None
    if state is JobState.RUNNING:
        job.log_tail = (job.log_tail or "") + f"\nworker {job.worker} was lost; {WORKER_NAME} takes the job over"
    elif job.attempts:  # re-queued by the reaper after its worker went silent
        job.log_tail = (job.log_tail or "") + f"\n{WORKER_NAME} takes the job over (attempt {job.attempts + 1})"
    if job.message and job.message.startswith(("waiting:", "re-queued:")):
        job.message = None
    job.state = JobState.RUNNING.value
    job.attempts += 1
    job.worker = WORKER_NAME
    job.started_at = job.started_at or utcnow()
    job.heartbeat_at = utcnow()
    s.flush()
    s.expunge(job)
    return job


def _finish(services: Services, job_id: str, attempt: int, state: JobState, **fields: Any) -> bool:
    """The outcome on the row, fenced by ``attempt`` and tried again on a database error; ``False`` when
    the row is no longer this attempt's (re-queued or taken over meanwhile: the outcome is dropped)."""

    def write() -> bool:
        now = utcnow()
        values = {"state": state.value, "finished_at": now, "heartbeat_at": now, **fields}
        with services.db.transaction() as s:
            stmt = update(Job).where(fenced(job_id, attempt)).values(**values)
            return s.execute(stmt.execution_options(synchronize_session=False)).rowcount == 1

    return retried(f"final write of job {job_id}", write, FINAL_WRITE_DELAYS_S)


DISK_FULL_WHAT = "no space left on the data volume"
DISK_FULL_WHY = (
    "the worker could not write the job's files (checkpoints, artefacts) because its data volume "
    "(FITE_DATA_DIR) is full; nothing partial was kept. Run the job again once space is freed"
)


def data_dir_names(settings: Settings) -> dict[str, str]:
    """The worker's data dir (its absolute path) written as ``$FITE_DATA_DIR`` in a job's log tail:
    fite_core logs the paths it is given (scratch folders, artefact files)."""
    root = str(settings.data_dir.resolve())
    return {root: "$FITE_DATA_DIR"} if root != "/" else {}


def _crash_outcome(job_id: str, err: Exception) -> tuple[JobState, dict[str, Any]]:
    """The outcome of a job that raised something else than the errors it may meet: a full data volume
    (the operator's to fix: one log line, the reason for the tenant), else a bug (the traceback goes to
    the operator's log, the tenant sees the exception's type and message)."""
    if is_disk_full(err):
        # the line reaches the tenant's log tail too: no path, no exception text
        log.error("job %s failed: no space left on the data volume (FITE_DATA_DIR is full)", job_id)
        return JobState.FAILED, {"error_what": DISK_FULL_WHAT, "error_why": DISK_FULL_WHY}
    log.error("job %s crashed: %s: %s", job_id, type(err).__name__, err, exc_info=True)
    return JobState.FAILED, {"error_what": "internal error", "error_why": f"{type(err).__name__}: {err}"}


def run_job(services: Services, job_id: str, body: Callable[[JobContext], dict[str, Any]]) -> None:
    """Run ``body`` for the job, recording its outcome on the row. Never raises for the job's own errors.

    Every log line emitted meanwhile (in this thread) carries the job id (``record.job_id``, api/core/logcontext.py)."""
    with job_context(job_id):
        _run_job(services, job_id, body)


def _run_job(services: Services, job_id: str, body: Callable[[JobContext], dict[str, Any]]) -> None:
    from fite_core.errors import CancelledError, InvalidInputError

    job = claim(services, job_id)
    if job is None:
        return
    settings = services.settings
    scratch = settings.scratch_dir / job_id
    scratch.mkdir(parents=True, exist_ok=True)
    limit_s, limit_setting = settings.time_limit_s(job.kind)
    reporter = JobReporter(
        services.db,
        job_id,
        settings.progress_interval_s,
        settings.log_tail_lines,
        settings.lease_timeout_s,
        time_limit=TimeLimit(limit_s, limit_setting),
        attempt=job.attempts,
        redact=data_dir_names(settings),
    )
    reporter.load_tail(job.log_tail or "")
    ctx = JobContext(
        services,
        job_id,
        job.kind,
        job.target_id,
        dict(job.params or {}),
        reporter,
        scratch,
        job.tenant_id,
        attempt=job.attempts,
    )
    outcome: tuple[JobState, dict[str, Any]]
    with reporter:
        log.info("job %s (%s) started on %s, attempt %d", job_id, job.kind, WORKER_NAME, job.attempts)
        try:
            result = body(ctx)
            outcome = (JobState.SUCCEEDED, {"result": result, "message": "done"})
            log.info("job %s succeeded", job_id)
        except CancelledError as err:
            if reporter.over_time is not None:  # stopped by its time limit, not by a user
                what = f"the job ran over its time limit ({reporter.over_time.limit.seconds:g} s)"
                outcome = (JobState.FAILED, {"error_what": what, "error_why": reporter.over_time.why})
                log.warning("job %s failed: %s", job_id, reporter.over_time.why)
            else:
                outcome = (JobState.CANCELLED, {"message": str(err)})
                log.info("job %s cancelled: %s", job_id, err)
        except InvalidInputError as err:
            outcome = (JobState.FAILED, {"error_what": "the job's inputs were refused", "error_why": str(err)})
            log.warning("job %s failed: %s", job_id, err)
        except InputMissingError as err:
            outcome = (JobState.FAILED, {"error_what": "an input of the job is missing", "error_why": str(err)})
            log.warning("job %s failed: %s", job_id, err)
        except MemoryError:
            outcome = (JobState.FAILED, {"error_what": "out of memory", "error_why": "the worker ran out of memory"})
        except Exception as err:
            outcome = _crash_outcome(job_id, err)
    if reporter.superseded:
        log.warning(
            "job %s: attempt %d was superseded (re-queued or taken over); its outcome is dropped", job_id, job.attempts
        )
        return
    try:
        recorded = _finish(services, job_id, job.attempts, outcome[0], log_tail=reporter.tail, **outcome[1])
    except SQLAlchemyError as err:  # still running on the row: the reaper sends it again, the checkpoint is kept
        log.error("job %s: its outcome (%s) could not be written: %s", job_id, outcome[0].value, err)
        return
    if not recorded:
        log.warning("job %s: attempt %d was superseded before its outcome was written; dropped", job_id, job.attempts)
        return
    shutil.rmtree(scratch, ignore_errors=True)
    services.webhooks.submit(job_id)  # sent by a background thread: a slow receiver never holds the worker

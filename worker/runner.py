"""The life of a job inside a worker: claim the row, run the fite_core work with a reporter, and
record the outcome (succeeded, failed with what and why, cancelled), then call the webhook.

A task delivered again after its worker died finds its row ``running`` with a stale heartbeat:
it takes the job over and resumes from the checkpoint in the job's scratch folder. A delivery
that finds the job terminal, or running under a live worker (a duplicate delivery), does nothing.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

from api.db.models import Job, JobState, utcnow
from api.jobs import job_out
from api.services import Services
from api.webhooks import deliver
from fite_core.progress import Progress
from worker.progress import JobReporter

log = logging.getLogger(__name__)

MAX_ATTEMPTS = 3
WORKER_NAME = f"{socket.gethostname()}:{os.getpid()}"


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
            job = s.get(Job, self.job_id)
            if job is not None:
                job.resumed_from_step = step
        log.info("job %s resumes from step %d (checkpoint of an earlier delivery)", self.job_id, step)
        return path, path


def _now_minus(seconds: float):
    return utcnow() - timedelta(seconds=seconds)


def _aware(dt):
    from datetime import UTC

    return dt if dt is None or dt.tzinfo else dt.replace(tzinfo=UTC)


def claim(services: Services, job_id: str) -> Job | None:
    """Mark the job running under this worker; ``None`` when there is nothing to do."""
    settings = services.settings
    with services.db.transaction() as s:
        job = s.get(Job, job_id, with_for_update=True)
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
        if (
            state is JobState.RUNNING
            and job.worker != WORKER_NAME
            and beat
            and beat > _now_minus(settings.lease_timeout_s)
        ):
            log.info("job %s runs on live worker %s; duplicate delivery ignored", job_id, job.worker)
            return None
        if job.attempts >= MAX_ATTEMPTS:
            job.state, job.finished_at = JobState.FAILED.value, utcnow()
            job.error_what = "the job was abandoned"
            job.error_why = f"its worker died {job.attempts} times while running it"
            return None
        if state is JobState.RUNNING:
            job.log_tail = (job.log_tail or "") + f"\nworker {job.worker} was lost; {WORKER_NAME} takes the job over"
        job.state = JobState.RUNNING.value
        job.attempts += 1
        job.worker = WORKER_NAME
        job.started_at = job.started_at or utcnow()
        job.heartbeat_at = utcnow()
        s.flush()
        s.expunge(job)
        return job


def _finish(services: Services, job_id: str, state: JobState, **fields: Any) -> None:
    with services.db.transaction() as s:
        job = s.get(Job, job_id)
        if job is None:
            return
        job.state = state.value
        job.finished_at = utcnow()
        job.heartbeat_at = utcnow()
        for k, v in fields.items():
            setattr(job, k, v)


def _notify(services: Services, job_id: str) -> None:
    with services.db.transaction() as s:
        job = s.get(Job, job_id)
        if job is None or not job.webhook_url:
            return
        payload = job_out(job).model_dump(mode="json")
        url = job.webhook_url
    status = deliver(url, payload, services.settings.webhook_secret, services.settings.webhook_timeout_s)
    with services.db.transaction() as s:
        job = s.get(Job, job_id)
        if job is not None:
            job.webhook_status = status


def run_job(services: Services, job_id: str, body: Callable[[JobContext], dict[str, Any]]) -> None:
    """Run ``body`` for the job, recording its outcome on the row. Never raises for the job's own errors."""
    from fite_core.errors import CancelledError, InvalidInputError

    job = claim(services, job_id)
    if job is None:
        return
    settings = services.settings
    scratch = settings.scratch_dir / job_id
    scratch.mkdir(parents=True, exist_ok=True)
    reporter = JobReporter(
        services.db, job_id, settings.progress_interval_s, settings.log_tail_lines, settings.lease_timeout_s
    )
    reporter.load_tail(job.log_tail or "")
    ctx = JobContext(services, job_id, job.kind, job.target_id, dict(job.params or {}), reporter, scratch)
    outcome: tuple[JobState, dict[str, Any]]
    with reporter:
        log.info("job %s (%s) started on %s, attempt %d", job_id, job.kind, WORKER_NAME, job.attempts)
        try:
            result = body(ctx)
            outcome = (JobState.SUCCEEDED, {"result": result, "message": "done"})
            log.info("job %s succeeded", job_id)
        except CancelledError as err:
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
        except Exception as err:  # anything else is a bug: keep the trace in the log, not in the API
            log.error("job %s crashed:\n%s", job_id, traceback.format_exc())
            outcome = (JobState.FAILED, {"error_what": "internal error", "error_why": f"{type(err).__name__}: {err}"})
    _finish(services, job_id, outcome[0], log_tail=reporter.tail, **outcome[1])
    shutil.rmtree(scratch, ignore_errors=True)
    _notify(services, job_id)

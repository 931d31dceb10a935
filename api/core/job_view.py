"""The job as the service shows it: the body of ``GET /v1/jobs/{id}`` and of the webhook a job sends
on its terminal state (from the API process or the worker that finished it), so both say the same."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, Field

from api.core.db.models import Job, JobKind, JobState


def _utc(value: datetime) -> datetime:
    """Times are UTC; SQLite gives the stored times back without their zone, so a naive one is UTC."""
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


#: A timestamp of a response, always with its zone (UTC, written with a ``Z``), whatever the database.
UtcDateTime = Annotated[datetime, AfterValidator(_utc)]


class Progress(BaseModel):
    stage: str | None = Field(description="e.g. 'skinning.solve', 'template.train', 'avatar.train', 'animate'")
    step: int | None
    total: int | None
    fraction: float | None = Field(description="of the current stage, 0..1")
    loss: float | None
    eta_s: float | None = Field(description="estimated seconds left in the current stage")
    message: str | None


class JobError(BaseModel):
    what: str
    why: str


class JobOut(BaseModel):
    id: str
    kind: JobKind
    state: JobState
    target_id: str = Field(description="the outfit, avatar or animation the job makes")
    subject_id: str | None
    params: dict[str, Any]
    progress: Progress
    created_at: UtcDateTime
    started_at: UtcDateTime | None
    finished_at: UtcDateTime | None
    updated_at: UtcDateTime | None = Field(description="last write of the worker (heartbeat)")
    error: JobError | None
    log_tail: list[str]
    cancel_requested: bool
    attempts: int = Field(description="deliveries of the task to a worker (more than 1 after a worker died)")
    resumed_from_step: int | None = Field(description="training step the last delivery resumed from")
    webhook_url: str | None
    webhook_status: str | None
    result: dict[str, Any]


def job_out(job: Job) -> JobOut:
    """The job row as the API answers it."""
    error = JobError(what=job.error_what, why=job.error_why or "") if job.error_what else None
    return JobOut(
        id=job.id,
        kind=JobKind(job.kind),
        state=JobState(job.state),
        target_id=job.target_id,
        subject_id=job.subject_id,
        params=job.params or {},
        progress=Progress(
            stage=job.stage,
            step=job.step,
            total=job.total,
            fraction=job.fraction,
            loss=job.loss,
            eta_s=job.eta_s,
            message=job.message,
        ),
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        updated_at=job.heartbeat_at,
        error=error,
        log_tail=[line for line in (job.log_tail or "").splitlines() if line],
        cancel_requested=job.cancel_requested,
        attempts=job.attempts,
        resumed_from_step=job.resumed_from_step,
        webhook_url=job.webhook_url,
        webhook_status=job.webhook_status,
        result=job.result or {},
    )

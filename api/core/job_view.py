"""The job as the service shows it: the body of ``GET /v1/jobs/{id}`` and of the webhook a job sends
on its terminal state (from the API process or the worker that finished it), so both say the same."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Protocol

from pydantic import AfterValidator, BaseModel, Field

from api.core.db.models import JobKind, JobState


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
    target_id: str = Field(description="the outfit, avatar or animation the job makes (registration: the subject)")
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


class JobRecord(Protocol):
    """What :func:`job_out` reads of a job: an ORM :class:`~api.core.db.models.Job` or a row of the ``jobs``
    table read with SQLAlchemy Core (the status poll's, api/http/routes/jobs.py), attribute for attribute."""

    @property
    def id(self) -> str: ...
    @property
    def kind(self) -> str: ...
    @property
    def state(self) -> str: ...
    @property
    def target_id(self) -> str: ...
    @property
    def subject_id(self) -> str | None: ...
    @property
    def params(self) -> dict[str, Any] | None: ...
    @property
    def stage(self) -> str | None: ...
    @property
    def step(self) -> int | None: ...
    @property
    def total(self) -> int | None: ...
    @property
    def fraction(self) -> float | None: ...
    @property
    def loss(self) -> float | None: ...
    @property
    def eta_s(self) -> float | None: ...
    @property
    def message(self) -> str | None: ...
    @property
    def created_at(self) -> datetime: ...
    @property
    def started_at(self) -> datetime | None: ...
    @property
    def finished_at(self) -> datetime | None: ...
    @property
    def heartbeat_at(self) -> datetime | None: ...
    @property
    def error_what(self) -> str | None: ...
    @property
    def error_why(self) -> str | None: ...
    @property
    def log_tail(self) -> str | None: ...
    @property
    def cancel_requested(self) -> bool: ...
    @property
    def attempts(self) -> int: ...
    @property
    def resumed_from_step(self) -> int | None: ...
    @property
    def webhook_url(self) -> str | None: ...
    @property
    def webhook_status(self) -> str | None: ...
    @property
    def result(self) -> dict[str, Any] | None: ...


def job_out(job: JobRecord) -> JobOut:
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

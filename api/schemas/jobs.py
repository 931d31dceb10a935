"""Jobs: state, progress, outcome; and the requests that create them."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, Protocol

from pydantic import AnyHttpUrl, BaseModel, Field

from api.db.models import JobKind, JobState
from api.schemas.common import UtcDateTime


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


class JobCommon(BaseModel):
    webhook_url: AnyHttpUrl | None = Field(
        default=None, description="POSTed the job (JSON) on its terminal state, signed (X-Fite-Signature)"
    )


Preset = Literal["tiny", "cpu", "paper"]


class TemplateJobCreate(JobCommon):
    preset: Preset = Field(default="cpu", description="stage-one preset ('tiny' is for smoke tests only)")
    steps: int | None = Field(default=None, ge=1, le=100_000, description="optimizer steps (default: the preset's)")


class AvatarCreate(JobCommon):
    subject_id: str
    outfit_ids: list[str] = Field(
        min_length=1, max_length=16, description="outfits of the subject, each with a template"
    )
    name: str = Field(default="avatar", min_length=1, max_length=200)
    preset: Preset = "cpu"
    steps: int | None = Field(default=None, ge=1, le=1_000_000)
    baseline: Literal["pop"] | None = Field(
        default=None,
        description="'pop': the POP-like baseline on the minimal body, with FITE's training budget and as many "
        "points as the outfits' templates (no templates needed: then the preset's template size)",
    )


class FitScanJobCreate(JobCommon):
    scan_id: str = Field(description="an uploaded scan (of any outfit of the avatar's subject)")
    outfit: str = Field(description="the avatar's outfit whose template the new outfit uses")
    name: str | None = Field(default=None, description="name of the new outfit (default: the scan's outfit's name)")
    steps: int | None = Field(default=None, ge=1, le=100_000)


class AnimationCreate(JobCommon):
    outfit: str = Field(description="an outfit of the avatar")
    motion: Literal["dance"] = Field(default="dance", description="a built-in motion (or upload a pose sequence)")
    method: Literal["fite", "lbs"] = "fite"


class JobList(BaseModel):
    state: JobState | None = None
    kind: JobKind | None = None


JobKindLiteral = Literal["template", "avatar", "fit_scan", "animation"]


class JobRecord(Protocol):
    """What :func:`job_out` reads of a job: an ORM :class:`~api.db.models.Job` or a row of the ``jobs``
    table read with SQLAlchemy Core (the status poll's, api/routes/jobs.py), attribute for attribute."""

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

"""Jobs: state, progress, outcome; and the requests that create them."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, StringConstraints, WithJsonSchema

from api.db.models import Job, JobKind, JobState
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


# A webhook URL as sent: checked in one place, api.webhooks.require_webhook_url (api.egress.check_url), for
# the JSON bodies and the multipart upload alike, and kept as written (no second parser normalising it).
WebhookUrl = Annotated[
    str,
    StringConstraints(min_length=1),
    WithJsonSchema({"format": "uri", "minLength": 1, "type": "string"}),
]


class JobCommon(BaseModel):
    webhook_url: WebhookUrl | None = Field(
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

"""Jobs: the requests that create them, and their view (state, progress, outcome: api/core/job_view.py,
which the webhooks send too)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field, StringConstraints, WithJsonSchema

from api.core.db.models import JobKind, JobState
from api.core.job_view import JobError as JobError
from api.core.job_view import JobOut as JobOut
from api.core.job_view import Progress as Progress
from api.core.job_view import job_out as job_out

# A webhook URL as sent: checked in one place, api.core.webhooks.require_webhook_url
# (api.core.egress.check_url), for the JSON bodies and the multipart upload alike, and kept as written (no
# second parser normalising it).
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


class RegistrationJobCreate(JobCommon):
    preset: Literal["fast", "default"] = Field(
        default="default", description="registration settings ('fast': fewer steps and coarser grids, for a quick look)"
    )
    steps: int | None = Field(default=None, ge=1, le=100_000, description="steps of a scan's full fit")
    calibration: str | None = Field(
        default=None,
        description="id of the scan fitted first, whose fit sets the subject's shape (default: the fit chooses; "
        "a canonical or A/T pose is best)",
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

"""Outfits of a subject and their scans."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from api.http.schemas.common import NAME_PATTERN, UtcDateTime

Split = Literal["train", "test"]
FitStatus = Literal["uploaded", "registered", "none"]


class OutfitCreate(BaseModel):
    name: str = Field(pattern=NAME_PATTERN, description="unique within the subject")


class OutfitOut(BaseModel):
    id: str
    subject_id: str
    name: str
    train_scans: int
    test_scans: int
    template_id: str | None = Field(description="artefact id of the stage-one template, once trained")
    created_at: UtcDateTime


class ScanOut(BaseModel):
    id: str
    outfit_id: str
    split: Split
    filename: str
    sha256: str = Field(description="of the stored (validated, normalised) FITE scan npz")
    size: int
    summary: dict[str, Any]
    fit: FitStatus = Field(
        description="'uploaded': sent with the scan; 'registered': found by a registration job "
        "(POST /v1/subjects/{id}/registration-jobs); 'none': not yet (no template or avatar job takes the scan)"
    )
    residuals: dict[str, Any] | None = Field(
        default=None, description="the registration's figures of the fit (millimetres, shares), once registered"
    )
    created_at: UtcDateTime


class ScanUploadOut(BaseModel):
    """What an upload stored: one scan, or one per frame of a zip."""

    scans: list[ScanOut]

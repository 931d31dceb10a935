"""Avatars (stage two), their animations and posing on demand."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field, FiniteFloat

from api.http.schemas.common import UtcDateTime


class AvatarOut(BaseModel):
    id: str
    subject_id: str
    name: str
    outfit_ids: list[str]
    outfits: list[str] = Field(description="outfit names the trained avatar holds (empty until trained)")
    baseline: str | None
    artefact_id: str | None = Field(description="the avatar .pt, once trained")
    job_id: str | None
    created_at: UtcDateTime


class AnimationOut(BaseModel):
    id: str
    avatar_id: str
    outfit: str
    method: str
    motion: str
    frames: int | None
    points: int | None
    fps: float | None
    job_id: str | None
    created_at: UtcDateTime


class PoseRequest(BaseModel):
    outfit: str
    poses: list[list[FiniteFloat]] = Field(min_length=1, description="SMPL poses, 72 axis-angle values each")
    transl: list[list[FiniteFloat]] | None = Field(
        default=None, description="one translation (3 values, metres) per pose"
    )
    encoding: Literal["float32", "int16"] = "float32"

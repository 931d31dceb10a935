"""Subjects (a person with one body model) and the bodies a server knows."""

from __future__ import annotations

from pydantic import BaseModel, Field, FiniteFloat

from api.http.schemas.common import UtcDateTime


class BodyOut(BaseModel):
    name: str = Field(description="'default' (the built-in body) or a body model the server is configured with")
    vertices: int
    joints: int
    shape_blendshapes: int = Field(description="number of betas the model accepts (0: none)")
    beta_limit: float | None = Field(
        default=None, description="each beta must lie in [-beta_limit, beta_limit] (null: no stated range)"
    )
    fingerprint: str


class SubjectCreate(BaseModel):
    name: str = Field(min_length=1, max_length=200)
    body: str = Field(default="default", description="a body name from GET /v1/bodies")
    betas: list[FiniteFloat] | None = Field(
        default=None,
        max_length=300,
        description="shape coefficients, for bodies with shape blendshapes: at most shape_blendshapes of them, "
        "each within the body's beta_limit (GET /v1/bodies)",
    )


class SubjectOut(BaseModel):
    id: str
    name: str
    body: str
    betas: list[float] | None
    body_fingerprint: str
    created_at: UtcDateTime

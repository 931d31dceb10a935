"""Mesh exports of animations (.glb, PLY mesh zips, Poisson PLY zips)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from api.http.schemas.common import UtcDateTime
from api.http.schemas.jobs import JobCommon

ExportFormatName = Literal["glb", "ply_mesh", "poisson_ply"]
FORMAT_DOC = (
    "glb: glTF 2.0 binary, the outfit's template mesh decoded per frame (one morph target per frame and an "
    "animation that steps through them at the motion's fps); ply_mesh: a zip of binary PLY meshes "
    "(frame_0000.ply ...), the template's faces in every frame; poisson_ply: a zip of screened-Poisson PLY meshes "
    "of the animation's point clouds, one per frame (a new topology per frame, slower)"
)


class ExportCreate(JobCommon):
    format: ExportFormatName = Field(description=FORMAT_DOC)
    normals: bool = Field(default=True, description="glb: per-frame normals (about twice the file size)")


class ExportOut(BaseModel):
    id: str = Field(description="the export's artefact id")
    animation_id: str
    format: ExportFormatName
    media_type: str
    size: int = Field(description="bytes")
    sha256: str
    frames: int | None
    vertices: int | None = Field(description="vertices per frame (fixed-topology formats)")
    faces: int | None = Field(description="faces per frame (fixed-topology formats)")
    job_id: str | None
    created_at: UtcDateTime
    download_url: str = Field(description="the file (GET, ETag and Range supported)")

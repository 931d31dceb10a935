"""Artefacts: files the service made (skinning fields, templates, avatars)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

from api.http.schemas.common import UtcDateTime


class ArtefactOut(BaseModel):
    id: str
    kind: str
    owner_kind: str
    owner_id: str
    filename: str
    media_type: str
    size: int
    sha256: str
    job_id: str | None
    meta: dict[str, Any]
    created_at: UtcDateTime
    download_url: str

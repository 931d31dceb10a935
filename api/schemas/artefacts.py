"""Artefacts: files the service made (skinning fields, templates, avatars)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel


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
    created_at: datetime
    download_url: str

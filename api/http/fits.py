"""Scans without fits (uploaded bare, not registered yet): no template, avatar or fit-scan job takes
them; the request is refused (409) naming them, and the job that gives them fits."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

from api.core.db.models import Scan, ScanFit
from api.http.errors import ApiError

SHOWN_IDS = 20  # scan ids named in a refusal (then a count of the others)


def registration_path(subject_id: str) -> str:
    return f"/v1/subjects/{subject_id}/registration-jobs"


def unfitted_scan_ids(session: Session, outfit_ids: Sequence[str], split: str | None = "train") -> list[str]:
    """Ids of the outfits' scans (of ``split``; ``None``: every split) that have no fit yet, in upload order."""
    stmt = select(Scan.id).where(Scan.outfit_id.in_(list(outfit_ids)), Scan.fit == ScanFit.NONE.value)
    if split is not None:
        stmt = stmt.where(Scan.split == split)
    return list(session.scalars(stmt.order_by(Scan.created_at, Scan.id)))


def refuse_unfitted(ids: Sequence[str], subject_id: str) -> None:
    """409 naming the scans of ``ids`` (when there are any): they need a registration job first."""
    if not ids:
        return
    shown = ", ".join(ids[:SHOWN_IDS]) + (f" and {len(ids) - SHOWN_IDS} more" if len(ids) > SHOWN_IDS else "")
    raise ApiError(
        409,
        f"{len(ids)} scan(s) have no fit yet: {shown}",
        f"scans with fits: a registration job (POST {registration_path(subject_id)}) gives these scans fits, "
        "or delete them",
    )

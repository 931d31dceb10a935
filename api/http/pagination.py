"""Limit/offset pages of a query, newest first."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import Query
from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from api.http.schemas.common import Page

T = TypeVar("T")

LimitQuery = Annotated[int, Query(ge=1, le=200, description="items per page (at most 200)")]
MAX_OFFSET = 2**31 - 1  # databases take a 64-bit offset at most (PostgreSQL: "bigint out of range" beyond)
OffsetQuery = Annotated[int, Query(ge=0, le=MAX_OFFSET, description="items to skip")]


def paginate(session: Session, stmt: Select[Any], limit: int, offset: int, out: Callable[[Any], T]) -> Page[T]:
    total = session.scalar(select(func.count()).select_from(stmt.order_by(None).subquery())) or 0
    rows = session.scalars(stmt.limit(limit).offset(offset)).all()
    nxt = offset + len(rows) if offset + len(rows) < total else None
    return Page[T](items=[out(r) for r in rows], total=total, limit=limit, offset=offset, next_offset=nxt)

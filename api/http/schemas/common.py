"""Models shared by every resource: problems (errors) and pages of lists."""

from __future__ import annotations

from typing import Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field

from api.core.job_view import UtcDateTime as UtcDateTime  # every response's timestamps

T = TypeVar("T")

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$"
NAME_ACCEPTED = "1-100 characters: letters, digits, '_', '.', '-' (starting with a letter or digit)"
PROBLEM_SCHEMA = {"$ref": "#/components/schemas/Problem"}


class Problem(BaseModel):
    """An error (RFC 9457 problem details): what was wrong and what is accepted."""

    model_config = ConfigDict(extra="allow")

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    accepted: str | None = None
    instance: str | None = None


class Page(BaseModel, Generic[T]):
    """One page of a list, newest first."""

    items: list[T]
    total: int = Field(description="items in the whole list")
    limit: int
    offset: int
    next_offset: int | None = Field(description="offset of the next page, null on the last page")


def problems(*codes: int) -> dict[int | str, dict]:
    """The ``responses=`` entry declaring these error statuses (and 422, which every route with
    parameters can answer) as problem+json with the :class:`Problem` schema. Without 422 here FastAPI
    would document its own ``HTTPValidationError`` body, which this API never sends."""
    descriptions = {
        400: "Malformed request",
        401: "Missing, invalid or revoked API key (the WWW-Authenticate header says Bearer)",
        404: "Not found",
        409: "Conflict with the resource's state",
        413: "Upload larger than the limit (FITE_UPLOAD_LIMIT_MB), or one that would take the tenant over its "
        "storage cap (FITE_TENANT_MAX_STORAGE_MB)",
        415: "Unsupported media type",
        416: "Range not satisfiable",
        422: "Invalid input (the body says what was wrong and what is accepted)",
        429: "Too many requests from this client (FITE_RATE_LIMIT_PER_MIN), or the tenant is at a job cap "
        "(FITE_TENANT_MAX_QUEUED_JOBS, FITE_TENANT_MAX_ANIMATE_JOBS): nothing was stored",
        503: "Queue (broker) unavailable",
        504: "The worker did not answer in time",
        507: "The service's data volume is full: nothing of the request was stored (an operator frees space)",
    }
    out: dict[int | str, dict] = {
        c: {
            "model": Problem,
            "description": descriptions.get(c, "Error"),
            "content": {"application/problem+json": {"schema": PROBLEM_SCHEMA}},
        }
        for c in sorted({*codes, 422})
    }
    if 429 in out:
        out[429]["headers"] = {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}}
    return out

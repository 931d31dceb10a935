"""Models shared by every resource: problems (errors) and pages of lists."""

from __future__ import annotations

from typing import Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field

T = TypeVar("T")

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$"
NAME_ACCEPTED = "1-100 characters: letters, digits, '_', '.', '-' (starting with a letter or digit)"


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
    """The ``responses=`` entry declaring these error statuses as problem+json."""
    descriptions = {
        400: "Malformed request",
        404: "Not found",
        409: "Conflict with the resource's state",
        413: "Upload larger than the limit",
        415: "Unsupported media type",
        416: "Range not satisfiable",
        422: "Invalid input (the body says what was wrong and what is accepted)",
        503: "Queue (broker) unavailable",
        504: "The worker did not answer in time",
    }
    return {
        c: {"model": Problem, "description": descriptions.get(c, "Error"), "content": {"application/problem+json": {}}}
        for c in codes
    }

"""The one mapping of errors to ``application/problem+json`` (RFC 9457).

A refusal of the web layer is an :class:`ApiError` (it knows its status); one of the service core
is an :class:`api.core.errors.ServiceError` (it knows only the facts: :data:`STATUS_OF` gives its
status, :func:`as_api_error` its headers); a fite_core :class:`InvalidInputError` answers 422.
Each body says what was wrong (``detail``) and what is accepted (``accepted``).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from api.core.errors import InvalidRequestError, ServiceError, UnauthorizedError, UnavailableError
from fite_core.errors import InvalidInputError, is_disk_full

log = logging.getLogger(__name__)

PROBLEM_JSON = "application/problem+json"

_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not found",
    405: "Method not allowed",
    409: "Conflict",
    411: "Length required",
    413: "Content too large",
    415: "Unsupported media type",
    416: "Range not satisfiable",
    422: "Unprocessable content",
    429: "Too many requests",
    500: "Internal server error",
    503: "Service unavailable",
    504: "Gateway timeout",
    507: "Insufficient storage",
}

DISK_FULL_DETAIL = "the service's data volume is full: the request's files could not be written, and nothing was stored"
DISK_FULL_ACCEPTED = "the same request once an operator has freed space on the data volume (FITE_DATA_DIR)"
DATABASE_DOWN_DETAIL = "the database is unavailable (down, restarting or busy); the request was not completed"
DATABASE_DOWN_ACCEPTED = "a retry once the database is back (GET /readyz says when)"


class ApiError(Exception):
    """A refusal with an HTTP status, what was wrong and what is accepted.

    Attributes:
        status: HTTP status code.
        detail: what was wrong, in words.
        accepted: what would be accepted (``None`` when not applicable).
        extra: further members of the problem object (e.g. ``{"field": "betas"}``).
        headers: response headers (e.g. ``Retry-After``).
    """

    def __init__(
        self,
        status: int,
        detail: str,
        accepted: str | None = None,
        *,
        extra: dict[str, Any] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.accepted = accepted
        self.extra = dict(extra or {})
        self.headers = dict(headers or {})


#: The status of each kind of service error (the nearest class in the error's MRO wins).
STATUS_OF: dict[type[ServiceError], int] = {
    InvalidRequestError: 422,
    UnauthorizedError: 401,
    UnavailableError: 503,
}


def as_api_error(err: ServiceError) -> ApiError:
    """The HTTP refusal of a service error: its status (500 for a kind :data:`STATUS_OF` lacks), the
    refused field, and the headers its facts call for (``WWW-Authenticate``, ``Retry-After``)."""
    status = next((STATUS_OF[k] for k in type(err).__mro__ if k in STATUS_OF), 500)
    extra: dict[str, Any] = {}
    headers: dict[str, str] = {}
    if isinstance(err, InvalidRequestError) and err.field is not None:
        extra["field"] = err.field
    if isinstance(err, UnauthorizedError):
        headers["WWW-Authenticate"] = 'Bearer realm="fite"' + (f', error="{err.reason}"' if err.reason else "")
    if isinstance(err, UnavailableError):
        headers["Retry-After"] = str(err.retry_after_s)
    return ApiError(status, err.detail, err.accepted, extra=extra, headers=headers)


def not_found(kind: str, ident: str) -> ApiError:
    return ApiError(404, f"no {kind} {ident!r}", f"the id of an existing {kind}")


def problem_response(
    status: int,
    detail: str,
    accepted: str | None = None,
    extra: dict[str, Any] | None = None,
    headers: dict[str, str] | None = None,
    instance: str | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {"type": "about:blank", "title": _TITLES.get(status, "Error"), "status": status}
    body["detail"] = detail
    if accepted is not None:
        body["accepted"] = accepted
    if instance is not None:
        body["instance"] = instance
    body.update(extra or {})
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def _validation_detail(err: RequestValidationError) -> tuple[str, list[dict[str, Any]]]:
    errors = []
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
        errors.append({"field": loc, "problem": e.get("msg", "")})
        parts.append(f"{loc}: {e.get('msg', '')}")
    return "; ".join(parts) or "invalid request", errors


def install_error_handlers(app: FastAPI) -> None:
    """The one place where exceptions become HTTP responses."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return problem_response(exc.status, exc.detail, exc.accepted, exc.extra, exc.headers, request.url.path)

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return await _api_error(request, as_api_error(exc))

    @app.exception_handler(InvalidInputError)
    async def _invalid_input(request: Request, exc: InvalidInputError) -> JSONResponse:
        detail = f"{exc.source}: {exc.problem}" if exc.source else exc.problem
        return problem_response(422, detail, exc.accepted, instance=request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        detail, errors = _validation_detail(exc)
        return problem_response(
            422,
            detail,
            "a request matching the operation's schema (see /openapi.json)",
            {"errors": errors},
            instance=request.url.path,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        accepted = getattr(exc, "accepted", None)
        if exc.status_code in (404, 405):
            accepted = "a path and method listed in /openapi.json"
        elif exc.status_code == 400 and exc.detail == "There was an error parsing the body":  # FastAPI's words
            accepted = "a UTF-8 JSON body matching the operation's schema (see /openapi.json)"
        return problem_response(
            exc.status_code, str(exc.detail), accepted, headers=getattr(exc, "headers", None), instance=request.url.path
        )

    def disk_full(request: Request, exc: BaseException) -> JSONResponse:
        # the operator's to fix: 507 and one log line (no traceback); the answer names no path
        log.error("data volume full on %s %s: %s", request.method, request.url.path, exc)
        return problem_response(507, DISK_FULL_DETAIL, DISK_FULL_ACCEPTED, instance=request.url.path)

    def internal(request: Request, exc: BaseException) -> JSONResponse:
        log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return problem_response(500, "internal error (it has been logged)", instance=request.url.path)

    @app.exception_handler(OSError)
    async def _os_error(request: Request, exc: OSError) -> JSONResponse:
        return disk_full(request, exc) if is_disk_full(exc) else internal(request, exc)

    @app.exception_handler(DBAPIError)
    async def _database(request: Request, exc: DBAPIError) -> JSONResponse:
        if not (isinstance(exc, OperationalError) or exc.connection_invalidated):
            return internal(request, exc)
        # the server is down or restarting: 503 with Retry-After, one log line, no driver text in the answer
        log.error("database unavailable on %s %s: %s", request.method, request.url.path, exc.orig or exc)
        return problem_response(
            503, DATABASE_DOWN_DETAIL, DATABASE_DOWN_ACCEPTED, headers={"Retry-After": "5"}, instance=request.url.path
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        return disk_full(request, exc) if is_disk_full(exc) else internal(request, exc)

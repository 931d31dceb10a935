"""Jobs: state and progress, cancellation, and a server-sent event stream of progress."""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import AsyncIterator
from typing import Any

import anyio
from fastapi import Request, Response
from fastapi.responses import StreamingResponse
from sqlalchemy import bindparam, select
from starlette.concurrency import run_in_threadpool
from starlette.types import Receive, Scope, Send

from api.core.db.models import AuthState, Job, JobKind, JobState, Tenant
from api.core.errors import UnauthorizedError
from api.core.services import Services
from api.core.streams import StreamPlace, StreamPlaces, StreamsFull
from api.http.deps import (
    Credentials,
    CredentialsDep,
    ServicesDep,
    SessionDep,
    TenantDep,
    authenticate,
    credentials_router,
    get_job,
    require_job,
    tenant_of_request,
    tenant_router,
)
from api.http.errors import ApiError, not_found
from api.http.jobs import cancel_job, job_out
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.schemas.common import PROBLEM_SCHEMA, Page, Problem, problems
from api.http.schemas.jobs import JobOut

router = tenant_router(prefix="/v1/jobs", tags=["jobs"])
# the status poll: its one hop checks the key itself (the router checks only the header's form)
poll_router = credentials_router(prefix="/v1/jobs", tags=["jobs"])

EVENT_POLL_S = 0.5
EVENT_KEEPALIVE_S = 15.0


@router.get("", operation_id="listJobs", response_model=Page[JobOut], responses=problems(422))
def list_jobs(
    session: SessionDep,
    tenant: TenantDep,
    state: JobState | None = None,
    kind: JobKind | None = None,
    target_id: str | None = None,
    limit: LimitQuery = 50,
    offset: OffsetQuery = 0,
) -> Page[JobOut]:
    stmt = select(Job).where(Job.tenant_id == tenant.id)
    if state is not None:
        stmt = stmt.where(Job.state == state.value)
    if kind is not None:
        stmt = stmt.where(Job.kind == kind.value)
    if target_id is not None:
        stmt = stmt.where(Job.target_id == target_id)
    return paginate(session, stmt.order_by(Job.created_at.desc(), Job.id), limit, offset, job_out)


_JOBS = Job.__table__
_JOB_OF_TENANT = select(_JOBS).where(_JOBS.c.id == bindparam("job_id"), _JOBS.c.tenant_id == bindparam("tenant_id"))
# the same row and the auth generation, read in one statement (one snapshot): for a key the cache knows
_JOB_AND_GENERATION = select(
    _JOBS,
    select(AuthState.generation).where(AuthState.id == AuthState.ROW_ID).scalar_subquery().label("auth_generation"),
).where(_JOBS.c.id == bindparam("job_id"), _JOBS.c.tenant_id == bindparam("tenant_id"))


def read_job_fast(services: Services, credentials: Credentials, job_id: str) -> JobOut:
    """The status poll's work, in one threadpool hop, with SQLAlchemy Core on one connection. A key the
    process's cache knows: one statement reads the job and the auth generation, and the answer stands
    when the generation is the cached entry's (nothing changed since the key was checked: api/core/authcache.py).
    Otherwise (an unknown key, a moved generation, no such job): the key is checked first (401 before
    404), then the job is read."""
    with services.db.engine.connect() as conn:
        cached = services.tenants.entry(credentials.key) if credentials.tenant is None else None
        if cached is not None:
            params = {"job_id": job_id, "tenant_id": cached.tenant.id}
            row = conn.execute(_JOB_AND_GENERATION, params).first()
            if row is not None and row.auth_generation == cached.generation:
                services.tenants.note_hit()
                return job_out(row)
        tenant = authenticate(services, conn, credentials)
        row = conn.execute(_JOB_OF_TENANT, {"job_id": job_id, "tenant_id": tenant.id}).first()
    if row is None:
        raise not_found("job", job_id)
    return job_out(row)


def read_job_reference(services: Services, tenant: Tenant, job_id: str) -> JobOut:
    """The plain version of :func:`read_job_fast` after the tenant is known: the ORM row (a test compares them)."""
    with services.db.session() as session:
        return job_out(require_job(session, tenant, job_id))


@poll_router.get("/{job_id}", operation_id="getJob", response_model=JobOut, responses=problems(404))
async def read_job(job_id: str, request: Request, credentials: CredentialsDep) -> Response:
    """The job. The route clients poll: one hop to the threadpool checks the key and reads the job."""
    out = await run_in_threadpool(read_job_fast, request.app.state.services, credentials, job_id)
    return Response(out.model_dump_json(), media_type="application/json")  # JobOut already: no second validation


@router.post("/{job_id}/cancel", operation_id="cancelJob", response_model=JobOut, responses=problems(404))
def cancel(job_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep) -> JobOut:
    """A queued job is cancelled at once (its webhook is called in the background); a running one stops at
    its next safe point (within seconds) and is then ``cancelled``. Cancelling a finished job changes nothing."""
    job = require_job(session, tenant, job_id)
    was_queued = job.state == JobState.QUEUED.value
    job = cancel_job(services, session, job)
    if was_queued and job.webhook_url:
        services.webhooks.submit(job.id)
    return job_out(job)


def _snapshot(services: Services, tenant_id: str, job_id: str) -> dict | None:
    with services.db.session() as session:
        job = get_job(session, tenant_id, job_id)
        return None if job is None else job_out(job).model_dump(mode="json")


def _closed(reason: str, detail: str) -> str:
    return f"event: closed\ndata: {json.dumps({'reason': reason, 'detail': detail})}\n\n"


async def _events(
    services: Services, tenant_id: str, job_id: str, request: Request, place: StreamPlace
) -> AsyncIterator[str]:
    settings = services.settings
    start = checked = sent = time.monotonic()
    last = None
    yield "retry: 2000\n\n"
    while True:
        now = time.monotonic()
        if now - start >= settings.stream_max_s:
            yield _closed(
                "max_duration",
                f"the stream reached its longest life of {settings.stream_max_s:g} s (FITE_STREAM_MAX_S); reconnect",
            )
            return
        if now - checked >= settings.stream_recheck_s:  # the request's own key check, again
            checked = now
            try:
                await tenant_of_request(request, services)
            except UnauthorizedError as err:
                yield _closed("unauthorized", err.detail)
                return
            await run_in_threadpool(services.streams.renew, place)
        snap = await run_in_threadpool(_snapshot, services, tenant_id, job_id)
        if snap is None:
            yield "event: gone\ndata: {}\n\n"
            return
        key = json.dumps({k: snap[k] for k in ("state", "progress", "error", "resumed_from_step")}, sort_keys=True)
        if key != last:
            last, sent = key, time.monotonic()
            yield f"event: {'progress' if snap['state'] in ('queued', 'running') else 'end'}\n"
            yield f"id: {snap['updated_at'] or snap['created_at']}\ndata: {json.dumps(snap)}\n\n"
        if JobState(snap["state"]).is_terminal():
            return
        if await request.is_disconnected():
            return
        await asyncio.sleep(max(0.0, min(EVENT_POLL_S, start + settings.stream_max_s - time.monotonic())))
        if time.monotonic() - sent >= EVENT_KEEPALIVE_S:
            sent = time.monotonic()
            yield ": keep-alive\n\n"


class _EventStream(StreamingResponse):
    """A stream that gives its place back when the response ends, however it ends: the body finished,
    the client went away, or the body never started."""

    def __init__(self, body: AsyncIterator[str], places: StreamPlaces, place: StreamPlace, **kwargs: Any) -> None:
        super().__init__(body, **kwargs)
        self._places, self._place = places, place

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            with anyio.CancelScope(shield=True):
                await run_in_threadpool(self._places.give_back, self._place)


def streams_full(full: StreamsFull, recheck_s: float) -> ApiError:
    retry = max(1, math.ceil(recheck_s))
    where = "across the API processes" if full.shared else "in this API process (Redis is unreachable)"
    return ApiError(
        429,
        f"this tenant has {full.open} job event streams open {where}; the most it may hold at once is {full.limit}",
        f"at most {full.limit} open event streams per tenant (FITE_TENANT_MAX_STREAMS): close one, or retry after "
        f"{retry} s",
        extra={"open_streams": full.open, "max_streams": full.limit},
        headers={"Retry-After": str(retry)},
    )


_TOO_MANY = {
    "model": Problem,
    "description": "Too many requests: the tenant holds FITE_TENANT_MAX_STREAMS event streams open already "
    "(`open_streams`, `max_streams`), or the client's rate is over FITE_RATE_LIMIT_PER_MIN",
    "content": {"application/problem+json": {"schema": PROBLEM_SCHEMA}},
    "headers": {"Retry-After": {"description": "seconds to wait before trying again", "schema": {"type": "integer"}}},
}


@router.get(
    "/{job_id}/events",
    operation_id="jobEvents",
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "events 'progress' (the job) until one 'end'; or a 'closed' event (reason "
            "'max_duration' or 'unauthorized') that ends the stream early",
        },
        **problems(404),
        429: _TOO_MANY,
    },
)
def job_events(
    job_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep, request: Request
) -> StreamingResponse:
    """Server-sent events: one ``progress`` event (data: the job as JSON) per change, and an ``end``
    event on the terminal state, after which the stream closes.

    A tenant holds at most ``FITE_TENANT_MAX_STREAMS`` streams open at once (across the API processes;
    one more answers 429 with ``Retry-After``). A stream lives at most ``FITE_STREAM_MAX_S`` and checks
    its API key again every ``FITE_STREAM_RECHECK_S``: it then ends with a ``closed`` event (data:
    ``reason`` ``max_duration``, reconnect to go on, or ``unauthorized``, the key was revoked, and
    ``detail``)."""
    require_job(session, tenant, job_id)
    try:
        place = services.streams.take(tenant.id)
    except StreamsFull as full:
        raise streams_full(full, services.settings.stream_recheck_s) from None
    headers = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    return _EventStream(
        _events(services, tenant.id, job_id, request, place),
        services.streams,
        place,
        media_type="text/event-stream",
        headers=headers,
    )

"""Jobs: state and progress, cancellation, and a server-sent event stream of progress."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator

from fastapi import Request
from fastapi.responses import StreamingResponse
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from api.db.models import Job, JobKind, JobState, Tenant
from api.deps import ServicesDep, SessionDep, TenantDep, tenant_router
from api.errors import not_found
from api.jobs import cancel_job, job_out
from api.pagination import LimitQuery, OffsetQuery, paginate
from api.schemas.common import Page, problems
from api.schemas.jobs import JobOut
from api.services import Services

router = tenant_router(prefix="/v1/jobs", tags=["jobs"])

EVENT_POLL_S = 0.5
EVENT_KEEPALIVE_S = 15.0


def get_job(session: Session, tenant_id: str, job_id: str) -> Job | None:
    """The tenant's job, or ``None`` (another tenant's job is as missing as one that never was)."""
    return session.scalars(select(Job).where(Job.id == job_id, Job.tenant_id == tenant_id)).first()


def require_job(session: Session, tenant: Tenant, job_id: str) -> Job:
    job = get_job(session, tenant.id, job_id)
    if job is None:
        raise not_found("job", job_id)
    return job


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


def _read_job(services: Services, tenant: Tenant, job_id: str) -> JobOut:
    with services.db.session() as session:
        return job_out(require_job(session, tenant, job_id))


@router.get("/{job_id}", operation_id="getJob", response_model=JobOut, responses=problems(404))
async def read_job(job_id: str, services: ServicesDep, tenant: TenantDep) -> JobOut:
    """The job (the route clients poll: one hop to the threadpool for the key, one for the job)."""
    return await run_in_threadpool(_read_job, services, tenant, job_id)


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


async def _events(services: Services, tenant_id: str, job_id: str, request: Request) -> AsyncIterator[str]:
    last = None
    idle = 0.0
    yield "retry: 2000\n\n"
    while True:
        snap = await run_in_threadpool(_snapshot, services, tenant_id, job_id)
        if snap is None:
            yield "event: gone\ndata: {}\n\n"
            return
        key = json.dumps({k: snap[k] for k in ("state", "progress", "error", "resumed_from_step")}, sort_keys=True)
        if key != last:
            last, idle = key, 0.0
            yield f"event: {'progress' if snap['state'] in ('queued', 'running') else 'end'}\n"
            yield f"id: {snap['updated_at'] or snap['created_at']}\ndata: {json.dumps(snap)}\n\n"
        if JobState(snap["state"]).is_terminal():
            return
        if await request.is_disconnected():
            return
        await asyncio.sleep(EVENT_POLL_S)
        idle += EVENT_POLL_S
        if idle >= EVENT_KEEPALIVE_S:
            idle = 0.0
            yield ": keep-alive\n\n"


@router.get(
    "/{job_id}/events",
    operation_id="jobEvents",
    responses={
        200: {"content": {"text/event-stream": {}}, "description": "events 'progress' (the job) until one 'end'"},
        **problems(404),
    },
)
def job_events(
    job_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep, request: Request
) -> StreamingResponse:
    """Server-sent events: one ``progress`` event (data: the job as JSON) per change, and an ``end``
    event on the terminal state, after which the stream closes."""
    require_job(session, tenant, job_id)
    headers = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    return StreamingResponse(
        _events(services, tenant.id, job_id, request), media_type="text/event-stream", headers=headers
    )

"""Job rows: creation (with idempotency keys, committed before enqueueing), views, cancellation.

The job row is the source of truth. Creation checks the broker first (so that a job is not
stored when it cannot be queued), commits the row (and the resource it makes), then sends the
task by name; should sending still fail, the job is marked failed with the reason, gives up its
Idempotency-Key (so that the retry the 503 asks for makes a new job) and the request answers 503.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fastapi import Response
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from api.core.db.models import Job, JobKind, JobState, Tenant, utcnow
from api.core.services import Services
from api.core.webhooks import require_webhook_url
from api.http.caps import check_job_caps
from api.http.errors import ApiError
from api.http.schemas.jobs import JobCommon, JobOut, job_out

log = logging.getLogger(__name__)

IDEMPOTENCY_HEADER = "Idempotency-Key"


def request_hash(kind: JobKind, target: str, body: dict[str, Any]) -> str:
    text = json.dumps([kind.value, target, body], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def find_idempotent(session: Session, tenant: Tenant, key: str | None, digest: str) -> Job | None:
    """The job an earlier request of this tenant with this Idempotency-Key made (409 when its request
    differed). Keys are per tenant: another tenant's use of the same key is another job."""
    if not key:
        return None
    if len(key) > 200:
        raise ApiError(422, "Idempotency-Key is longer than 200 characters", "a key of at most 200 characters")
    job = session.scalars(select(Job).where(Job.tenant_id == tenant.id, Job.idempotency_key == key)).first()
    if job is not None and job.request_hash != digest:
        raise ApiError(
            409,
            "this Idempotency-Key was used for another request",
            "a new key for a new request (or the same request to get the same job)",
        )
    return job


@dataclass(frozen=True)
class NewJob:
    """The job a checked request makes: its target and subject, its params, and what ``add_rows`` adds
    beside it in the same commit (linking the resource it makes to the job, say)."""

    target_id: str
    subject_id: str | None
    params: dict[str, Any]
    add_rows: Callable[[Session, Job], None] | None = None


def create_job(
    services: Services,
    session: Session,
    tenant: Tenant,
    kind: JobKind,
    new: NewJob,
    *,
    webhook_url: str | None,
    idempotency_key: str | None,
    digest: str,
    check_caps: bool = True,
) -> Job:
    """Commit the tenant's job (and whatever ``new.add_rows`` adds), then enqueue its task. With
    ``check_caps`` (else the caller did both, in this transaction): 503 when the broker is down, 429 when
    the tenant is at a job cap (api/http/caps.py: counted with the tenant's row locked until this commit)."""
    if check_caps:  # else the caller checked the broker and the caps just before (submit_job)
        services.require_broker()
        checked_caps(session, tenant, kind, services)
    job = Job(
        tenant_id=tenant.id,
        kind=kind.value,
        state=JobState.QUEUED.value,
        target_id=new.target_id,
        subject_id=new.subject_id,
        params=new.params,
        webhook_url=webhook_url,
        idempotency_key=idempotency_key or None,
        request_hash=digest,
    )
    session.add(job)
    try:
        session.flush()
        if new.add_rows is not None:
            new.add_rows(session, job)
        session.commit()
    except IntegrityError:
        # a concurrent request with the same Idempotency-Key committed its job between our look-up and
        # this insert (the unique key refused ours): answer that first job, as a later retry would get it
        session.rollback()
        earlier = find_idempotent(session, tenant, idempotency_key, digest) if idempotency_key else None
        if earlier is None:
            raise
        log.info("Idempotency-Key race: answering job %s", earlier.id)
        return earlier
    try:
        services.send(kind.task_name, [job.id], kind.queue, task_id=job.id)
    except Exception as err:  # kombu/redis raise many kinds
        log.error("could not enqueue %s: %s", job.id, err)
        job.state = JobState.FAILED.value
        job.error_what = "the job could not be queued"
        job.error_why = f"broker error: {type(err).__name__}: {err}"[:2000]
        job.finished_at = utcnow()
        job.idempotency_key = None  # never queued: a retry with the same key must make a new job, not get this one
        session.commit()
        raise ApiError(
            503,
            f"the job queue is unreachable ({type(err).__name__}); job {job.id} was marked failed",
            "a retry once the broker is back (GET /readyz)",
            headers={"Retry-After": "5"},
        ) from None
    log.info("job %s (%s) queued on %s", job.id, kind.value, kind.queue)
    return job


def located(response: Response, job: Job) -> JobOut:
    """The job's view, its URL in the response's ``Location``."""
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(job)


def submit_job(
    services: Services,
    session: Session,
    tenant: Tenant,
    response: Response,
    kind: JobKind,
    scope_id: str,
    body: JobCommon,
    idempotency_key: str | None,
    new_job: Callable[[], NewJob],
) -> JobOut:
    """A job-creating route's work: the job an earlier request with this Idempotency-Key made (the request
    is hashed with ``kind`` and ``scope_id``, the resource it names), else a new one, which ``new_job``
    checks the request for (raising what is wrong) and describes; ``Location`` names the job."""
    webhook_url = require_webhook_url(str(body.webhook_url) if body.webhook_url else None, services.settings)
    digest = request_hash(kind, scope_id, body.model_dump(mode="json"))
    job = find_idempotent(session, tenant, idempotency_key, digest)
    if job is None:
        services.require_broker()
        checked_caps(session, tenant, kind, services)  # before new_job adds rows: a refusal does no work
        try:
            new = new_job()
        except Exception:
            session.rollback()  # the tenant's row lock ends with the transaction
            raise
        job = create_job(
            services,
            session,
            tenant,
            kind,
            new,
            webhook_url=webhook_url,
            idempotency_key=idempotency_key,
            digest=digest,
            check_caps=False,
        )
    return located(response, job)


def checked_caps(session: Session, tenant: Tenant, kind: JobKind, services: Services) -> None:
    """The tenant's job caps (api/http/caps.py) with its row write-locked until the transaction ends; on a
    refusal (429) the transaction is rolled back (nothing stored, the lock released)."""
    try:
        check_job_caps(session, tenant, kind, services.settings)
    except ApiError:
        session.rollback()
        raise


def cancel_job(services: Services, session: Session, job: Job) -> Job:
    """Cancel: a queued job ends now; a running one is asked to stop (the worker polls the flag)."""
    state = JobState(job.state)
    if state.is_terminal():
        return job
    job.cancel_requested = True
    if state is JobState.QUEUED:
        job.state = JobState.CANCELLED.value
        job.finished_at = utcnow()
        job.message = "cancelled before it started"
    session.commit()
    try:
        services.celery.control.revoke(job.id)
    except Exception as err:  # revocation is a courtesy; the flag is what the worker honours
        log.info("revoke of %s not sent: %s", job.id, err)
    return job


def requeue_orphans(services: Services) -> int:
    """Send again the task of every job still ``queued`` or ``running`` whose task is not waiting in Redis
    (after a restart of the whole service, say, when an embedded broker lost its queue). Safe: a
    delivery of a job that is already running on a live worker, or finished, is ignored by the worker.
    The job reaper (api/core/reaper.py) does the same while the service runs, after a lease or grace period."""
    from api.core.reaper import pending_task_ids

    with services.db.session() as session:
        jobs = session.scalars(select(Job).where(Job.state.in_([JobState.QUEUED.value, JobState.RUNNING.value]))).all()
        pending = pending_task_ids(services.redis) if jobs else set()  # no job: Redis is not even asked
        jobs = [job for job in jobs if job.id not in pending]
        for job in jobs:
            kind = JobKind(job.kind)
            services.send(kind.task_name, [job.id], kind.queue, task_id=job.id)
    return len(jobs)

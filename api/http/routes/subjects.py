"""Subjects: a person with one body model (and shape)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Header, Response
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from api.core.blobs import commit_and_release
from api.core.bodies import subject_body
from api.core.db.models import Job, JobKind, JobState, Outfit, Scan, ScanFit, Subject
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_subject, tenant_router
from api.http.errors import ApiError
from api.http.jobs import IDEMPOTENCY_HEADER, NewJob, submit_job
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.resources import delete_subject_files
from api.http.schemas.common import Page, problems
from api.http.schemas.jobs import JobOut, RegistrationJobCreate
from api.http.schemas.subjects import SubjectCreate, SubjectOut

router = tenant_router(prefix="/v1/subjects", tags=["subjects"])
IdempotencyKey = Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER, description="repeat-safe job creation")]


def subject_out(s: Subject) -> SubjectOut:
    return SubjectOut(
        id=s.id, name=s.name, body=s.body, betas=s.betas, body_fingerprint=s.body_fingerprint, created_at=s.created_at
    )


@router.post("", operation_id="createSubject", status_code=201, response_model=SubjectOut, responses=problems(422))
async def create_subject(
    body: SubjectCreate, services: ServicesDep, session: SessionDep, tenant: TenantDep, response: Response
) -> SubjectOut:
    model = await run_in_threadpool(subject_body, services.settings, body.body, body.betas)
    subject = Subject(
        tenant_id=tenant.id,
        name=body.name,
        body=body.body,
        betas=body.betas or None,
        body_fingerprint=model.fingerprint(),
    )
    session.add(subject)
    session.commit()
    response.headers["Location"] = f"/v1/subjects/{subject.id}"
    return subject_out(subject)


@router.get("", operation_id="listSubjects", response_model=Page[SubjectOut], responses=problems(422))
def list_subjects(
    session: SessionDep, tenant: TenantDep, limit: LimitQuery = 50, offset: OffsetQuery = 0
) -> Page[SubjectOut]:
    stmt = select(Subject).where(Subject.tenant_id == tenant.id).order_by(Subject.created_at.desc(), Subject.id)
    return paginate(session, stmt, limit, offset, subject_out)


@router.get("/{subject_id}", operation_id="getSubject", response_model=SubjectOut, responses=problems(404))
def read_subject(subject_id: str, session: SessionDep, tenant: TenantDep) -> SubjectOut:
    return subject_out(get_subject(session, tenant, subject_id))


@router.delete("/{subject_id}", operation_id="deleteSubject", status_code=204, responses=problems(404))
def delete_subject(subject_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep) -> Response:
    subject = get_subject(session, tenant, subject_id)
    delete_subject_files(services, session, subject)
    session.delete(subject)
    commit_and_release(services, session)
    return Response(status_code=204)


@router.post(
    "/{subject_id}/registration-jobs",
    operation_id="createRegistrationJob",
    status_code=202,
    response_model=JobOut,
    responses=problems(404, 409, 422, 429, 503),
)
def create_registration_job(
    subject_id: str,
    body: RegistrationJobCreate,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> JobOut:
    """Fit the body to the subject's scans uploaded without fits (every outfit's, both splits): pose and
    translation per scan and, when no scan of the subject has a fit yet and the subject was created without
    betas, one shape for the subject. Each scan gets its fit (``fit: registered``, with its residuals); a
    point set is reconstructed as a closed surface first. 409 when no scan is waiting for a fit, or while
    another registration job of the subject is queued or running."""
    subject = get_subject(session, tenant, subject_id)

    def new_job() -> NewJob:
        waiting = list(
            session.scalars(
                select(Scan.id)
                .join(Outfit)
                .where(Outfit.subject_id == subject.id, Scan.fit == ScanFit.NONE.value)
                .order_by(Scan.created_at, Scan.id)
            )
        )
        if not waiting:
            raise ApiError(
                409, f"subject {subject.id} has no scan without a fit", "scans uploaded without fits (a mesh alone)"
            )
        if body.calibration is not None and body.calibration not in waiting:
            raise ApiError(422, f"calibration scan {body.calibration!r}", "the id of one of the scans to register")
        live = session.scalars(
            select(Job.id).where(
                Job.tenant_id == tenant.id,
                Job.kind == JobKind.REGISTER.value,
                Job.subject_id == subject.id,
                Job.state.in_([JobState.QUEUED.value, JobState.RUNNING.value]),
            )
        ).first()
        if live is not None:
            raise ApiError(409, f"registration job {live} of subject {subject.id} is not finished", "one at a time")
        params = {
            "preset": body.preset,
            "steps": body.steps,
            "calibration": body.calibration,
            "scan_ids": waiting,
        }
        return NewJob(subject.id, subject.id, params)

    return submit_job(services, session, tenant, response, JobKind.REGISTER, subject.id, body, idempotency_key, new_job)

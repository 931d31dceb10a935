"""Subjects: a person with one body model (and shape)."""

from __future__ import annotations

from fastapi import Response
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from api.core.blobs import commit_and_release
from api.core.bodies import subject_body
from api.core.db.models import Subject
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_subject, tenant_router
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.resources import delete_subject_files
from api.http.schemas.common import Page, problems
from api.http.schemas.subjects import SubjectCreate, SubjectOut

router = tenant_router(prefix="/v1/subjects", tags=["subjects"])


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

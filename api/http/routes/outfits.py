"""Outfits of a subject, and their stage-one (template) jobs."""

from __future__ import annotations

from typing import Annotated

from fastapi import Header, Response
from sqlalchemy import func, select

from api.core.blobs import commit_and_release
from api.core.db.models import JobKind, Outfit, Scan, Subject
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_outfit, get_subject, tenant_router
from api.http.errors import ApiError
from api.http.fits import refuse_unfitted, unfitted_scan_ids
from api.http.jobs import IDEMPOTENCY_HEADER, NewJob, submit_job
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.resources import delete_outfit_files
from api.http.schemas.common import Page, problems
from api.http.schemas.jobs import JobOut, TemplateJobCreate
from api.http.schemas.outfits import OutfitCreate, OutfitOut

router = tenant_router(tags=["outfits"])

MIN_TRAIN_SCANS = 2
IdempotencyKey = Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER, description="repeat-safe job creation")]


def outfit_out(session: SessionDep, o: Outfit) -> OutfitOut:
    counts = dict(
        session.execute(select(Scan.split, func.count()).where(Scan.outfit_id == o.id).group_by(Scan.split)).all()
    )
    return OutfitOut(
        id=o.id,
        subject_id=o.subject_id,
        name=o.name,
        train_scans=counts.get("train", 0),
        test_scans=counts.get("test", 0),
        template_id=o.template_id,
        created_at=o.created_at,
    )


@router.post(
    "/v1/subjects/{subject_id}/outfits",
    operation_id="createOutfit",
    status_code=201,
    response_model=OutfitOut,
    responses=problems(404, 409, 422),
)
def create_outfit(
    subject_id: str, body: OutfitCreate, session: SessionDep, tenant: TenantDep, response: Response
) -> OutfitOut:
    subject = get_subject(session, tenant, subject_id)
    if session.scalars(select(Outfit).where(Outfit.subject_id == subject.id, Outfit.name == body.name)).first():
        raise ApiError(409, f"subject {subject.id} already has an outfit {body.name!r}", "a new outfit name")
    outfit = Outfit(subject_id=subject.id, name=body.name)
    session.add(outfit)
    session.commit()
    response.headers["Location"] = f"/v1/outfits/{outfit.id}"
    return outfit_out(session, outfit)


@router.get(
    "/v1/subjects/{subject_id}/outfits",
    operation_id="listOutfits",
    response_model=Page[OutfitOut],
    responses=problems(404, 422),
)
def list_outfits(
    subject_id: str, session: SessionDep, tenant: TenantDep, limit: LimitQuery = 50, offset: OffsetQuery = 0
) -> Page[OutfitOut]:
    get_subject(session, tenant, subject_id)
    stmt = select(Outfit).where(Outfit.subject_id == subject_id).order_by(Outfit.created_at.desc(), Outfit.id)
    return paginate(session, stmt, limit, offset, lambda o: outfit_out(session, o))


@router.get("/v1/outfits/{outfit_id}", operation_id="getOutfit", response_model=OutfitOut, responses=problems(404))
def read_outfit(outfit_id: str, session: SessionDep, tenant: TenantDep) -> OutfitOut:
    return outfit_out(session, get_outfit(session, tenant, outfit_id))


@router.delete("/v1/outfits/{outfit_id}", operation_id="deleteOutfit", status_code=204, responses=problems(404))
def delete_outfit(outfit_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep) -> Response:
    outfit = get_outfit(session, tenant, outfit_id)
    delete_outfit_files(services, session, outfit)
    session.delete(outfit)
    commit_and_release(services, session)
    return Response(status_code=204)


@router.post(
    "/v1/outfits/{outfit_id}/template-jobs",
    operation_id="createTemplateJob",
    status_code=202,
    response_model=JobOut,
    responses=problems(404, 409, 422, 429, 503),
)
def create_template_job(
    outfit_id: str,
    body: TemplateJobCreate,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> JobOut:
    """Stage one of the outfit (the subject's diffused skinning field is computed first when missing); 409
    while a training scan of the outfit has no fit (a registration job gives it one)."""
    outfit = get_outfit(session, tenant, outfit_id)

    def new_job() -> NewJob:
        n = session.scalar(select(func.count()).where(Scan.outfit_id == outfit.id, Scan.split == "train")) or 0
        if n < MIN_TRAIN_SCANS:
            raise ApiError(
                409, f"outfit {outfit.id} has {n} training scan(s)", f"at least {MIN_TRAIN_SCANS} training scans"
            )
        subject: Subject = outfit.subject
        refuse_unfitted(unfitted_scan_ids(session, [outfit.id]), subject.id)
        params = {"preset": body.preset, "steps": body.steps, "resolution": services.settings.skinning_resolution}
        return NewJob(outfit.id, subject.id, params)

    return submit_job(services, session, tenant, response, JobKind.TEMPLATE, outfit.id, body, idempotency_key, new_job)

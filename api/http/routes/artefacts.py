"""Artefacts the service made: listing, metadata and downloads (ETag, Range)."""

from __future__ import annotations

from fastapi import Request, Response
from sqlalchemy import select

from api.core.db.models import Artefact
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_artefact, tenant_router
from api.http.errors import ApiError
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.ranges import download_response, head_too
from api.http.schemas.artefacts import ArtefactOut
from api.http.schemas.common import Page, problems

router = tenant_router(prefix="/v1/artefacts", tags=["artefacts"])

KINDS = ("skinning", "template", "avatar", "export", "preview")


def artefact_out(a: Artefact) -> ArtefactOut:
    return ArtefactOut(
        id=a.id,
        kind=a.kind,
        owner_kind=a.owner_kind,
        owner_id=a.owner_id,
        filename=a.filename,
        media_type=a.media_type,
        size=a.size,
        sha256=a.sha256,
        job_id=a.job_id,
        meta=a.meta or {},
        created_at=a.created_at,
        download_url=f"/v1/artefacts/{a.id}/content",
    )


@router.get("", operation_id="listArtefacts", response_model=Page[ArtefactOut], responses=problems(422))
def list_artefacts(
    session: SessionDep,
    tenant: TenantDep,
    owner_id: str | None = None,
    kind: str | None = None,
    limit: LimitQuery = 50,
    offset: OffsetQuery = 0,
) -> Page[ArtefactOut]:
    """Artefacts, optionally of one owner (a subject's skinning field, an outfit's template, an avatar's .pt)."""
    stmt = select(Artefact).where(Artefact.tenant_id == tenant.id)
    if owner_id is not None:
        stmt = stmt.where(Artefact.owner_id == owner_id)
    if kind is not None:
        if kind not in KINDS:
            raise ApiError(422, f"artefact kind {kind!r}", " | ".join(KINDS))
        stmt = stmt.where(Artefact.kind == kind)
    return paginate(session, stmt.order_by(Artefact.created_at.desc(), Artefact.id), limit, offset, artefact_out)


@router.get("/{artefact_id}", operation_id="getArtefact", response_model=ArtefactOut, responses=problems(404))
def read_artefact(artefact_id: str, session: SessionDep, tenant: TenantDep) -> ArtefactOut:
    return artefact_out(get_artefact(session, tenant, artefact_id))


@head_too(router, "/{artefact_id}/content")
@router.get(
    "/{artefact_id}/content",
    operation_id="downloadArtefact",
    response_class=Response,
    responses={
        200: {
            "content": {"*/*": {"schema": {"type": "string", "format": "binary"}}},
            "description": "the file, as the artefact's media_type (application/octet-stream, image/png, ...)",
        },
        206: {"description": "the requested byte range"},
        304: {"description": "not modified (If-None-Match)"},
        **problems(404, 416),
    },
)
def download_artefact(
    artefact_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep, request: Request
) -> Response:
    art = get_artefact(session, tenant, artefact_id)
    try:
        path = services.store.local_path(art.key)
    except FileNotFoundError:
        raise ApiError(404, f"artefact {art.id}'s file is missing from the store", "an artefact that exists") from None
    return download_response(request, etag=art.sha256, media_type=art.media_type, path=path, filename=art.filename)

"""Mesh exports of animations (jobs on the animate queue, results kept as artefacts of the animation)
and the PNG previews of avatars and animations (rendered by their jobs)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Header, Path, Request, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from api.core.db.models import Animation, Artefact, Job, JobKind, JobState, Tenant
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_animation, get_avatar, tenant_router, trained_artefact
from api.http.errors import ApiError
from api.http.jobs import IDEMPOTENCY_HEADER, NewJob, submit_job
from api.http.ranges import download_response, head_too
from api.http.schemas.common import problems
from api.http.schemas.exports import ExportCreate, ExportFormatName, ExportOut
from api.http.schemas.jobs import JobOut

router = tenant_router(tags=["exports"])

IdempotencyKey = Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER, description="repeat-safe job creation")]
EXPORT_KIND = "export"
PREVIEW_KIND = "preview"
PNG = "image/png"
PENDING = (JobState.QUEUED.value, JobState.RUNNING.value)
PNG_RESPONSES = {
    200: {"content": {PNG: {}}, "description": "the PNG picture"},
    206: {"description": "the requested byte range"},
    304: {"description": "not modified (If-None-Match)"},
}


def export_out(a: Artefact) -> ExportOut:
    meta = a.meta or {}
    return ExportOut(
        id=a.id,
        animation_id=a.owner_id,
        format=meta.get("format"),
        media_type=a.media_type,
        size=a.size,
        sha256=a.sha256,
        frames=meta.get("frames"),
        vertices=meta.get("vertices"),
        faces=meta.get("faces"),
        job_id=a.job_id,
        created_at=a.created_at,
        download_url=f"/v1/animations/{a.owner_id}/exports/{meta.get('format')}",
    )


def _owned(session: Session, tenant: Tenant, kind: str, owner_kind: str, owner_id: str) -> list[Artefact]:
    """The tenant's artefacts of ``kind`` owned by ``owner_id``, newest first."""
    stmt = select(Artefact).where(
        Artefact.tenant_id == tenant.id,
        Artefact.kind == kind,
        Artefact.owner_kind == owner_kind,
        Artefact.owner_id == owner_id,
    )
    return list(session.scalars(stmt.order_by(Artefact.created_at.desc(), Artefact.id.desc())).all())


def _latest_export_job(
    session: Session, tenant: Tenant, ani: Animation, fmt: str, states: tuple[str, ...]
) -> Job | None:
    stmt = select(Job).where(
        Job.tenant_id == tenant.id, Job.kind == JobKind.EXPORT.value, Job.target_id == ani.id, Job.state.in_(states)
    )
    return next(
        (
            j
            for j in session.scalars(stmt.order_by(Job.created_at.desc())).all()
            if (j.params or {}).get("format") == fmt
        ),
        None,
    )


def _finished(ani: Animation) -> None:
    if not ani.prefix or not ani.frames:
        raise ApiError(409, f"animation {ani.id} has no frames yet", f"an animation whose job ({ani.job_id}) succeeded")


def _file(services: ServicesDep, art: Artefact, what: str):
    try:
        return services.store.local_path(art.key)
    except FileNotFoundError:
        raise ApiError(404, f"{what}'s file is missing from the store", "a resource that exists") from None


@router.post(
    "/v1/animations/{animation_id}/exports",
    operation_id="createExport",
    status_code=202,
    response_model=JobOut,
    responses=problems(404, 409, 422, 429, 503),
)
def create_export(
    animation_id: str,
    body: ExportCreate,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> JobOut:
    """Export a computed animation as a mesh file; the job's ``target_id`` is the animation, and the file
    is then at ``GET /v1/animations/{id}/exports/{format}``."""
    ani = get_animation(session, tenant, animation_id)

    def new_job() -> NewJob:
        _finished(ani)
        avatar = get_avatar(session, tenant, ani.avatar_id)
        trained_artefact(session, avatar)
        if ani.outfit not in (avatar.outfit_names or []):
            raise ApiError(
                409, f"the avatar no longer has the outfit {ani.outfit!r}", "an animation of a current outfit"
            )
        return NewJob(ani.id, avatar.subject_id, {"format": body.format, "normals": body.normals})

    return submit_job(services, session, tenant, response, JobKind.EXPORT, ani.id, body, idempotency_key, new_job)


@router.get(
    "/v1/animations/{animation_id}/exports",
    operation_id="listExports",
    response_model=list[ExportOut],
    responses=problems(404),
)
def list_exports(animation_id: str, session: SessionDep, tenant: TenantDep) -> list[ExportOut]:
    """The animation's finished exports, newest first (an export job still running is at ``/v1/jobs``)."""
    ani = get_animation(session, tenant, animation_id)
    return [export_out(a) for a in _owned(session, tenant, EXPORT_KIND, "animation", ani.id)]


@head_too(router, "/v1/animations/{animation_id}/exports/{format}")
@router.get(
    "/v1/animations/{animation_id}/exports/{format}",
    operation_id="downloadExport",
    response_class=Response,
    responses={
        200: {
            "content": {"model/gltf-binary": {}, "application/zip": {}},
            "description": "the newest export of that format (.glb, or a zip of PLY meshes)",
        },
        206: {"description": "the requested byte range"},
        304: {"description": "not modified (If-None-Match)"},
        **problems(404, 409, 416),
    },
)
def download_export(
    animation_id: str,
    format: Annotated[ExportFormatName, Path(description="glb | ply_mesh | poisson_ply")],
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    request: Request,
) -> Response:
    ani = get_animation(session, tenant, animation_id)
    found = [
        a for a in _owned(session, tenant, EXPORT_KIND, "animation", ani.id) if (a.meta or {}).get("format") == format
    ]
    if not found:
        pending = _latest_export_job(session, tenant, ani, format, PENDING)
        if pending is not None:
            raise ApiError(
                409,
                f"the {format} export of animation {ani.id} is not ready: job {pending.id} is {pending.state}",
                f"a retry once job {pending.id} succeeded (GET /v1/jobs/{pending.id})",
            )
        failed = _latest_export_job(session, tenant, ani, format, (JobState.FAILED.value,))
        why = f" (its last {format} export job {failed.id} failed: {failed.error_why})" if failed is not None else ""
        raise ApiError(
            404,
            f"animation {ani.id} has no {format} export{why}",
            f'one made first: POST /v1/animations/{ani.id}/exports {{"format": "{format}"}}',
        )
    art = found[0]
    path = _file(services, art, f"the {format} export")
    return download_response(request, etag=art.sha256, media_type=art.media_type, path=path, filename=art.filename)


def _preview(services: ServicesDep, request: Request, found: list[Artefact], what: str, made_by: str) -> Response:
    if not found:
        raise ApiError(
            404, f"{what} has no preview picture", f"{made_by} (rows made before previews existed have none)"
        )
    art = found[0]
    path = _file(services, art, f"{what}'s preview")
    return download_response(request, etag=art.sha256, media_type=PNG, path=path)


@head_too(router, "/v1/avatars/{avatar_id}/preview.png")
@router.get(
    "/v1/avatars/{avatar_id}/preview.png",
    operation_id="getAvatarPreview",
    response_class=Response,
    responses={**PNG_RESPONSES, **problems(404, 409, 416)},
)
def avatar_preview(
    avatar_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep, request: Request
) -> Response:
    """A PNG of the avatar's first outfit, its template mesh decoded in the canonical pose (made by the avatar job)."""
    avatar = get_avatar(session, tenant, avatar_id)
    trained_artefact(session, avatar)
    found = _owned(session, tenant, PREVIEW_KIND, "avatar", avatar.id)
    return _preview(services, request, found, f"avatar {avatar.id}", "an avatar trained by an avatar job")


@head_too(router, "/v1/animations/{animation_id}/preview.png")
@router.get(
    "/v1/animations/{animation_id}/preview.png",
    operation_id="getAnimationPreview",
    response_class=Response,
    responses={**PNG_RESPONSES, **problems(404, 409, 416)},
)
def animation_preview(
    animation_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep, request: Request
) -> Response:
    """A PNG of the animation's first frame, its points coloured by normal (made by the animation job)."""
    ani = get_animation(session, tenant, animation_id)
    _finished(ani)
    found = _owned(session, tenant, PREVIEW_KIND, "animation", ani.id)
    return _preview(services, request, found, f"animation {ani.id}", "an animation computed by an animation job")

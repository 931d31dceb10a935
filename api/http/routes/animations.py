"""Animations of an avatar: jobs (the built-in dance or an uploaded pose sequence) and their frames
as binary PLY, compact binary for viewers, or one zip."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

from fastapi import Header, Query, Request, Response
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from api.core import pointbin
from api.core.blobs import hold_blobs
from api.core.db.models import Animation, Avatar, JobKind
from api.core.storage import file_sha256
from api.core.webhooks import require_webhook_url
from api.http.caps import check_job_caps, check_storage
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_animation, get_avatar, tenant_router, trained_artefact
from api.http.errors import ApiError
from api.http.jobs import IDEMPOTENCY_HEADER, NewJob, create_job, find_idempotent, located, request_hash, submit_job
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.ranges import download_response, head_too
from api.http.schemas.avatars import AnimationOut
from api.http.schemas.common import Page, problems
from api.http.schemas.jobs import AnimationCreate, JobOut
from api.http.uploads import receive_form

if TYPE_CHECKING:
    from fite_core.data.pose_sequence import PoseSequence

router = tenant_router(tags=["animations"])

IdempotencyKey = Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER, description="repeat-safe job creation")]
FRAME_NAME = "frame_{:04d}.ply"
POSE_SUFFIXES = (".npz", ".json", ".zip")
POSES_ACCEPTED = (
    'a pose sequence: an AMASS-style .npz (poses, trans, mocap_framerate), a .json ({"poses": [[72]...]} or '
    "a list of frames), or a .zip of per-frame .npz fits (pose, transl)"
)
UPLOAD_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["poses", "outfit"],
                    "properties": {
                        "poses": {"type": "string", "format": "binary", "description": POSES_ACCEPTED},
                        "outfit": {"type": "string"},
                        "method": {"type": "string", "enum": ["fite", "lbs"], "default": "fite"},
                        "webhook_url": {"type": "string", "format": "uri"},
                    },
                }
            }
        },
    }
}


def animation_out(a: Animation) -> AnimationOut:
    return AnimationOut(
        id=a.id,
        avatar_id=a.avatar_id,
        outfit=a.outfit,
        method=a.method,
        motion=a.motion,
        frames=a.frames,
        points=a.points,
        fps=a.fps,
        job_id=a.job_id,
        created_at=a.created_at,
    )


def _check_outfit(avatar: Avatar, outfit: str) -> None:
    if outfit not in (avatar.outfit_names or []):
        raise ApiError(422, f"the avatar has no outfit {outfit!r}", f"one of {avatar.outfit_names}")


def _new_animation(
    session: Session, avatar: Avatar, outfit: str, method: str, motion: str, poses_key: str | None
) -> NewJob:
    """The animation row (added, its id known) and its job."""
    ani = Animation(avatar_id=avatar.id, outfit=outfit, method=method, motion=motion, poses_key=poses_key)
    session.add(ani)
    session.flush()

    def link(_session, job) -> None:
        ani.job_id = job.id

    params = {"avatar_id": avatar.id, "outfit": outfit, "method": method, "motion": motion}
    return NewJob(ani.id, avatar.subject_id, params, add_rows=link)


@router.post(
    "/v1/avatars/{avatar_id}/animations",
    operation_id="createAnimation",
    status_code=202,
    response_model=JobOut,
    responses=problems(404, 409, 422, 429, 503),
)
def create_animation(
    avatar_id: str,
    body: AnimationCreate,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> JobOut:
    """Animate an outfit with a built-in motion; the job's ``target_id`` is the animation."""
    avatar = get_avatar(session, tenant, avatar_id)

    def new_job() -> NewJob:
        trained_artefact(session, avatar)
        _check_outfit(avatar, body.outfit)
        return _new_animation(session, avatar, body.outfit, body.method, body.motion, None)

    return submit_job(services, session, tenant, response, JobKind.ANIMATION, avatar.id, body, idempotency_key, new_job)


def _validate_poses(path: Path, filename: str) -> PoseSequence:
    """The uploaded pose sequence, read and checked once (the job gets it re-saved in the canonical npz)."""
    from fite_core.data import load_pose_sequence
    from fite_core.errors import InvalidInputError

    try:
        return load_pose_sequence(path)
    except InvalidInputError as err:
        raise ApiError(422, f"{filename}: {err.problem}", err.accepted or POSES_ACCEPTED) from None


@router.post(
    "/v1/avatars/{avatar_id}/animations/upload",
    operation_id="createAnimationFromUpload",
    status_code=202,
    response_model=JobOut,
    responses=problems(400, 404, 409, 413, 415, 422, 429, 503, 507),
    openapi_extra=UPLOAD_DOC,
)
async def create_animation_upload(
    avatar_id: str,
    request: Request,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> JobOut:
    """Animate an outfit with an uploaded pose sequence (validated before anything is kept)."""
    avatar = get_avatar(session, tenant, avatar_id)
    trained_artefact(session, avatar)
    services.settings.upload_dir.mkdir(parents=True, exist_ok=True)
    form = await receive_form(
        request,
        services.settings.upload_dir,
        limit_bytes=services.settings.upload_limit_bytes,
        file_fields=("poses",),
        text_fields=("outfit", "method", "webhook_url"),
        required_files=("poses",),
    )
    try:
        outfit = form.fields.get("outfit")
        if not outfit:
            raise ApiError(422, "no 'outfit' field", f"one of {avatar.outfit_names}")
        _check_outfit(avatar, outfit)
        method = form.fields.get("method", "fite")
        if method not in ("fite", "lbs"):
            raise ApiError(422, f"method {method!r}", "fite | lbs")
        webhook = await run_in_threadpool(
            require_webhook_url, form.fields.get("webhook_url") or None, services.settings
        )
        upload = form.files["poses"]
        suffix = Path(upload.filename).suffix.lower()
        if suffix not in POSE_SUFFIXES:
            raise ApiError(422, f"poses file {upload.filename!r} has type {suffix or '(none)'!r}", POSES_ACCEPTED)
        named = upload.path.with_name(f"poses{suffix}")
        upload.path.rename(named)
        digest = request_hash(
            JobKind.ANIMATION, avatar.id, {"outfit": outfit, "method": method, "sha256": upload.sha256}
        )
        existing = find_idempotent(session, tenant, idempotency_key, digest)
        if existing is not None:
            return located(response, existing)
        sequence = await run_in_threadpool(_validate_poses, named, upload.filename)

        def normalise(work: Path) -> Path:
            from fite_core.data import save_pose_sequence

            return save_pose_sequence(work / "poses.npz", sequence)

        def store(path: Path, key: str) -> str:
            return services.store.put_file(key, path, move=True).key

        services.require_broker()
        check_job_caps(session, tenant, JobKind.ANIMATION, services.settings, lock=False)  # before storing
        with tempfile.TemporaryDirectory(dir=form.directory) as work:
            path = await run_in_threadpool(normalise, Path(work))
            check_storage(session, tenant, path.stat().st_size, services.settings)
            sha = await run_in_threadpool(file_sha256, path)
            key = f"poses/{sha[:2]}/{sha}.npz"  # shared by content across tenants: counted (api/core/blobs.py)
            hold_blobs(session, [key])  # before the file: no delete takes it meanwhile
            key = await run_in_threadpool(store, path, key)
    finally:
        form.cleanup()
    new = _new_animation(session, avatar, outfit, method, upload.filename, key)
    job = create_job(
        services,
        session,
        tenant,
        JobKind.ANIMATION,
        new,
        webhook_url=webhook,
        idempotency_key=idempotency_key,
        digest=digest,
    )
    return located(response, job)


@router.get(
    "/v1/avatars/{avatar_id}/animations",
    operation_id="listAnimations",
    response_model=Page[AnimationOut],
    responses=problems(404, 422),
)
def list_animations(
    avatar_id: str, session: SessionDep, tenant: TenantDep, limit: LimitQuery = 50, offset: OffsetQuery = 0
) -> Page[AnimationOut]:
    get_avatar(session, tenant, avatar_id)
    stmt = select(Animation).where(Animation.avatar_id == avatar_id)
    return paginate(session, stmt.order_by(Animation.created_at.desc(), Animation.id), limit, offset, animation_out)


@router.get(
    "/v1/animations/{animation_id}", operation_id="getAnimation", response_model=AnimationOut, responses=problems(404)
)
def read_animation(animation_id: str, session: SessionDep, tenant: TenantDep) -> AnimationOut:
    return animation_out(get_animation(session, tenant, animation_id))


def _done(ani: Animation) -> str:
    if not ani.prefix or not ani.frames:
        raise ApiError(409, f"animation {ani.id} has no frames yet", f"an animation whose job ({ani.job_id}) succeeded")
    return ani.prefix


def _frame_path(services: ServicesDep, ani: Animation, k: int) -> Path:
    prefix = _done(ani)
    if not 0 <= k < ani.frames:
        raise ApiError(404, f"frame {k} of animation {ani.id}", f"a frame index in 0..{ani.frames - 1}")
    try:
        return services.store.local_path(f"{prefix}/{FRAME_NAME.format(k)}")
    except FileNotFoundError:
        raise ApiError(404, f"frame {k}'s file is missing from the store", "an animation that exists") from None


BINARY_RESPONSES = {
    200: {
        "content": {"application/octet-stream": {}, pointbin.MEDIA_TYPE: {}},
        "description": "PLY (binary little-endian x y z nx ny nz) or the compact binary:\n\n" + pointbin.DESCRIPTION,
    },
    206: {"description": "the requested byte range"},
    304: {"description": "not modified (If-None-Match)"},
}


@head_too(router, "/v1/animations/{animation_id}/frames/{k}")
@router.get(
    "/v1/animations/{animation_id}/frames/{k}",
    operation_id="getAnimationFrame",
    response_class=Response,
    responses={**BINARY_RESPONSES, **problems(404, 409, 416, 422)},
)
def get_frame(
    animation_id: str,
    k: int,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    request: Request,
    format: Annotated[Literal["ply", "bin"], Query(description="ply, or bin (compact binary)")] = "ply",
    encoding: Annotated[Literal["float32", "int16"], Query(description="of format=bin")] = "float32",
) -> Response:
    ani = get_animation(session, tenant, animation_id)
    path = _frame_path(services, ani, k)
    sha = (ani.frame_sha256 or [])[k] if k < len(ani.frame_sha256 or []) else file_sha256(path)
    if format == "ply":
        return download_response(
            request,
            etag=sha,
            media_type="application/octet-stream",
            path=path,
            filename=f"{ani.id}_{FRAME_NAME.format(k)}",
        )
    from fite_core.data import load_points_ply

    cloud = load_points_ply(path)
    data = pointbin.encode_frames(cloud.points, cloud.normals, encoding=encoding, fps=ani.fps, first_frame=k)
    return download_response(request, etag=f"{sha}-{encoding}", media_type=pointbin.MEDIA_TYPE, data=data)


@head_too(router, "/v1/animations/{animation_id}/points")
@router.get(
    "/v1/animations/{animation_id}/points",
    operation_id="getAnimationPoints",
    response_class=Response,
    responses={**BINARY_RESPONSES, **problems(404, 409, 416, 422)},
)
def get_points(
    animation_id: str,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    request: Request,
    start: Annotated[int, Query(ge=0, description="first frame")] = 0,
    count: Annotated[int, Query(ge=1, le=1000, description="frames")] = 1000,
    encoding: Annotated[Literal["float32", "int16"], Query()] = "int16",
) -> Response:
    """Several frames in one compact binary (the viewer's route)."""
    import numpy as np

    from fite_core.data import load_points_ply

    ani = get_animation(session, tenant, animation_id)
    _done(ani)
    if start >= ani.frames:
        raise ApiError(404, f"frame {start} of animation {ani.id}", f"a start frame in 0..{ani.frames - 1}")
    stop = min(ani.frames, start + count)
    clouds = [load_points_ply(_frame_path(services, ani, k)) for k in range(start, stop)]
    points = np.stack([c.points for c in clouds])
    normals = np.stack([c.normals for c in clouds])
    data = pointbin.encode_frames(points, normals, encoding=encoding, fps=ani.fps, first_frame=start)
    shas = ",".join((ani.frame_sha256 or [])[start:stop])
    etag = f"{hash_text(shas)}-{start}-{stop}-{encoding}"
    return download_response(request, etag=etag, media_type=pointbin.MEDIA_TYPE, data=data)


def hash_text(text: str) -> str:
    import hashlib

    return hashlib.sha256(text.encode()).hexdigest()[:32]


@head_too(router, "/v1/animations/{animation_id}/archive")
@router.get(
    "/v1/animations/{animation_id}/archive",
    operation_id="getAnimationArchive",
    response_class=Response,
    responses={
        200: {"content": {"application/zip": {}}, "description": "every frame's PLY in one zip"},
        206: {"description": "the requested byte range"},
        304: {"description": "not modified"},
        **problems(404, 409, 416),
    },
)
def get_archive(
    animation_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep, request: Request
) -> Response:
    ani = get_animation(session, tenant, animation_id)
    prefix = _done(ani)
    try:
        path = services.store.local_path(f"{prefix}/frames.zip")
    except FileNotFoundError:
        raise ApiError(404, "the animation's archive is missing from the store", "an animation that exists") from None
    etag = hash_text(",".join(ani.frame_sha256 or []) + "-zip")
    return download_response(
        request, etag=etag, media_type="application/zip", path=path, filename=f"{ani.id}_frames.zip"
    )

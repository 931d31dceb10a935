"""Avatars (stage two over outfits of a subject), novel-scan fitting, and posing on demand."""

from __future__ import annotations

import base64
import logging
from typing import Annotated

from celery.exceptions import TimeoutError as CeleryTimeoutError
from fastapi import Header, Response
from sqlalchemy import select

from api.core import pointbin
from api.core.blobs import commit_and_release
from api.core.db.models import Avatar, JobKind, Outfit, Scan, ScanFit, Subject
from api.core.pose_slots import Admission
from api.core.queue import POSE_QUEUE, POSE_TASK
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_avatar, get_subject, tenant_router, trained_artefact
from api.http.errors import ApiError
from api.http.fits import refuse_unfitted, unfitted_scan_ids
from api.http.jobs import IDEMPOTENCY_HEADER, NewJob, submit_job
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.resources import delete_avatar_files
from api.http.schemas.avatars import AvatarOut, PoseRequest
from api.http.schemas.common import Page, problems
from api.http.schemas.jobs import AvatarCreate, FitScanJobCreate, JobOut

router = tenant_router(tags=["avatars"])
log = logging.getLogger(__name__)

IdempotencyKey = Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER, description="repeat-safe job creation")]
POSE_VALUES = 72
RETRY_BUSY_S = 1  # Retry-After of a posing request refused while the pose workers are busy
RETRY_ABSENT_S = 5  # ... while no pose worker is live
RETRY = {"Retry-After": str(RETRY_BUSY_S)}


def avatar_out(a: Avatar) -> AvatarOut:
    return AvatarOut(
        id=a.id,
        subject_id=a.subject_id,
        name=a.name,
        outfit_ids=list(a.outfit_ids or []),
        outfits=list(a.outfit_names or []),
        baseline=a.baseline,
        artefact_id=a.artefact_id,
        job_id=a.job_id,
        created_at=a.created_at,
    )


@router.post(
    "/v1/avatars",
    operation_id="createAvatar",
    status_code=202,
    response_model=JobOut,
    responses=problems(404, 409, 422, 429, 503),
)
def create_avatar(
    body: AvatarCreate,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> JobOut:
    """Stage two over outfits of one subject; answers the job (its ``target_id`` is the new avatar)."""
    subject = get_subject(session, tenant, body.subject_id)

    def new_job() -> NewJob:
        if len(set(body.outfit_ids)) != len(body.outfit_ids):
            raise ApiError(422, "outfit_ids repeat", "distinct outfit ids")
        for oid in body.outfit_ids:
            outfit = session.get(Outfit, oid)
            if outfit is None or outfit.subject_id != subject.id:
                raise ApiError(422, f"no outfit {oid!r} of subject {subject.id}", "ids of the subject's outfits")
            if body.baseline is None and outfit.template_id is None:
                raise ApiError(
                    409,
                    f"outfit {oid} ({outfit.name}) has no template yet",
                    "outfits whose template job succeeded (or baseline: 'pop')",
                )
        refuse_unfitted(unfitted_scan_ids(session, body.outfit_ids), subject.id)
        avatar = Avatar(subject_id=subject.id, name=body.name, outfit_ids=list(body.outfit_ids), baseline=body.baseline)
        session.add(avatar)
        session.flush()
        params = {"preset": body.preset, "steps": body.steps, "baseline": body.baseline, "outfit_ids": body.outfit_ids}

        def link(_session, job) -> None:
            avatar.job_id = job.id

        return NewJob(avatar.id, subject.id, params, add_rows=link)

    return submit_job(services, session, tenant, response, JobKind.AVATAR, subject.id, body, idempotency_key, new_job)


@router.get("/v1/avatars", operation_id="listAvatars", response_model=Page[AvatarOut], responses=problems(422))
def list_avatars(
    session: SessionDep,
    tenant: TenantDep,
    subject_id: str | None = None,
    limit: LimitQuery = 50,
    offset: OffsetQuery = 0,
) -> Page[AvatarOut]:
    stmt = select(Avatar).join(Subject).where(Subject.tenant_id == tenant.id)
    if subject_id is not None:
        stmt = stmt.where(Avatar.subject_id == subject_id)
    return paginate(session, stmt.order_by(Avatar.created_at.desc(), Avatar.id), limit, offset, avatar_out)


@router.get("/v1/avatars/{avatar_id}", operation_id="getAvatar", response_model=AvatarOut, responses=problems(404))
def read_avatar(avatar_id: str, session: SessionDep, tenant: TenantDep) -> AvatarOut:
    return avatar_out(get_avatar(session, tenant, avatar_id))


@router.delete("/v1/avatars/{avatar_id}", operation_id="deleteAvatar", status_code=204, responses=problems(404))
def delete_avatar(avatar_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep) -> Response:
    avatar = get_avatar(session, tenant, avatar_id)
    delete_avatar_files(services, session, avatar)
    session.delete(avatar)
    commit_and_release(services, session)
    return Response(status_code=204)


@router.post(
    "/v1/avatars/{avatar_id}/fit-scan-jobs",
    operation_id="createFitScanJob",
    status_code=202,
    response_model=JobOut,
    responses=problems(404, 409, 422, 429, 503),
)
def create_fit_scan_job(
    avatar_id: str,
    body: FitScanJobCreate,
    services: ServicesDep,
    session: SessionDep,
    tenant: TenantDep,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> JobOut:
    """Fit an uploaded scan on one of the avatar's outfits' templates (networks frozen, paper 4.4): the
    avatar gains a new outfit."""
    avatar = get_avatar(session, tenant, avatar_id)

    def new_job() -> NewJob:
        trained_artefact(session, avatar)
        scan = session.get(Scan, body.scan_id)
        if scan is None or scan.outfit.subject_id != avatar.subject_id:
            raise ApiError(422, f"no scan {body.scan_id!r} of subject {avatar.subject_id}", "a scan of that subject")
        if scan.fit == ScanFit.NONE.value:
            refuse_unfitted([scan.id], avatar.subject_id)
        if body.outfit not in (avatar.outfit_names or []):
            raise ApiError(422, f"the avatar has no outfit {body.outfit!r}", f"one of {avatar.outfit_names}")
        name = body.name or scan.outfit.name
        if name in (avatar.outfit_names or []):
            raise ApiError(409, f"the avatar already has an outfit {name!r}", "a new outfit name ('name')")
        params = {"scan_id": scan.id, "outfit": body.outfit, "name": name, "steps": body.steps}
        return NewJob(avatar.id, avatar.subject_id, params)

    return submit_job(services, session, tenant, response, JobKind.FIT_SCAN, avatar.id, body, idempotency_key, new_job)


def pose_refusal(admission: Admission) -> ApiError:
    """503 at once: no live pose worker, or every one busy (no API thread waits for room)."""
    if admission.workers == 0:
        return ApiError(
            503,
            "no pose worker is running (posing on demand is served by the workers of the 'pose' queue)",
            "a retry once a pose worker runs, or an animation job",
            headers={"Retry-After": str(RETRY_ABSENT_S)},
        )
    return ApiError(
        503,
        f"the pose workers are busy ({admission.room} posing requests in flight for {admission.workers} worker(s))",
        "a retry later, or an animation job for many poses",
        headers=RETRY,
    )


@router.post(
    "/v1/avatars/{avatar_id}/pose",
    operation_id="poseAvatar",
    response_class=Response,
    responses={
        200: {"content": {pointbin.MEDIA_TYPE: {}}, "description": "the posed points (compact binary)"},
        **problems(404, 409, 422, 503),
    },
)
def pose_avatar(
    avatar_id: str, body: PoseRequest, services: ServicesDep, session: SessionDep, tenant: TenantDep
) -> Response:
    """Posing on demand: up to 16 poses in, the outfit's posed points and normals out (one frame per
    pose, compact binary), computed by a pose worker (the ``pose`` queue) that keeps recent avatars in
    memory. Answers 503 with Retry-After at once when no pose worker is live or all are busy, and when
    the answer takes longer than the server's posing timeout (FITE_POSE_TIMEOUT_S)."""
    avatar = get_avatar(session, tenant, avatar_id)
    art = trained_artefact(session, avatar)
    limit = services.settings.max_poses_per_request
    if len(body.poses) > limit:
        raise ApiError(422, f"{len(body.poses)} poses", f"at most {limit} poses per request (or an animation job)")
    bad = [i for i, p in enumerate(body.poses) if len(p) != POSE_VALUES]
    if bad:
        raise ApiError(422, f"pose {bad[0]} has {len(body.poses[bad[0]])} values", "72 axis-angle values per pose")
    if body.transl is not None and (len(body.transl) != len(body.poses) or any(len(t) != 3 for t in body.transl)):
        raise ApiError(422, "transl does not give 3 values per pose", "one [x, y, z] (metres) per pose, or none")
    if body.outfit not in (avatar.outfit_names or []):
        raise ApiError(422, f"the avatar has no outfit {body.outfit!r}", f"one of {avatar.outfit_names}")
    services.require_broker()
    timeout = services.settings.pose_timeout_s
    slots = services.pose_slots
    try:
        admission = slots.acquire(timeout)
    except Exception as err:  # redis errors of the broker
        raise ApiError(503, f"the posing queue failed ({type(err).__name__})", "a retry later", headers=RETRY) from None
    if not admission.admitted:
        raise pose_refusal(admission)
    try:
        result = services.celery.send_task(
            POSE_TASK,
            args=[art.key, art.sha256, body.outfit, body.poses, body.transl, body.encoding],
            queue=POSE_QUEUE,
            expires=timeout,
        )
        reply = result.get(timeout=timeout, propagate=False)
    except CeleryTimeoutError:
        raise ApiError(
            503,
            f"no pose worker answered within {timeout:g} s (the pose workers are busy)",
            "a retry later, or an animation job for many poses",
            headers=RETRY,
        ) from None
    except Exception as err:  # kombu/redis errors of the broker or result backend
        raise ApiError(503, f"the posing queue failed ({type(err).__name__})", "a retry later", headers=RETRY) from None
    finally:
        slots.release(admission.ticket)
    if isinstance(reply, BaseException) or not isinstance(reply, dict):
        log.error("posing task of avatar %s failed: %r", avatar.id, reply)
        raise ApiError(500, "the pose worker failed while posing (it has been logged)")
    if "data" not in reply:
        raise ApiError(422, f"posing failed: {reply.get('error')}", "poses the avatar can take (finite numbers)")
    return Response(base64.b64decode(reply["data"]), media_type=pointbin.MEDIA_TYPE)


@router.get(
    "/v1/avatars/{avatar_id}/artefact",
    operation_id="getAvatarArtefact",
    status_code=307,
    response_class=Response,
    responses={307: {"description": "redirect to the avatar .pt download"}, **problems(404, 409)},
)
def avatar_artefact(avatar_id: str, session: SessionDep, tenant: TenantDep) -> Response:
    art = trained_artefact(session, get_avatar(session, tenant, avatar_id))
    return Response(status_code=307, headers={"Location": f"/v1/artefacts/{art.id}/content"})

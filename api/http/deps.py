"""FastAPI dependencies: the process's services, a session per request, the request's tenant, and the
look-ups of that tenant's resources (every route finds a subject, outfit, scan, avatar, animation,
artefact or job through these, so none imports another route module).

The tenant comes in two steps: :func:`request_credentials` checks the form of the Authorization
header (no database), :func:`authenticate` checks the key (the process's key cache,
api/core/authcache.py, validated by one read). :func:`current_tenant` does both, the second in a
threadpool hop of its own; the status poll (``GET /v1/jobs/{id}``, api/http/routes/jobs.py) takes the
credentials alone and does the second step in the one hop that reads the job."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from fastapi.security import HTTPBearer
from sqlalchemy import Connection, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from api.core.auth import unauthorized
from api.core.authcache import lookup
from api.core.db.models import Animation, Artefact, Avatar, Job, Outfit, Scan, Subject, Tenant
from api.core.services import Services
from api.http.errors import ApiError, not_found
from api.http.schemas.common import problems


async def get_services(request: Request) -> Services:
    # async: an attribute lookup needs no hop to the threadpool (each hop costs ~0.2 ms)
    return request.app.state.services


def get_session(services: Annotated[Services, Depends(get_services)]) -> Iterator[Session]:
    with services.db.session() as session:
        yield session


ServicesDep = Annotated[Services, Depends(get_services)]
SessionDep = Annotated[Session, Depends(get_session)]


@dataclass(frozen=True)
class Credentials:
    """What a request presents, its form checked and nothing looked up yet: in keys mode ``key``, the
    Bearer key, still to be checked (:func:`authenticate`); in open mode ``tenant``, the tenant ``local``."""

    key: str | None = None
    tenant: Tenant | None = None


async def _open_tenant(request: Request, services: Services) -> Tenant:
    local = getattr(request.app.state, "local_tenant", None)
    if local is None:  # looked up (or made) once per process: no hop to the threadpool afterwards
        local = request.app.state.local_tenant = await run_in_threadpool(lookup, services.db, None)
    return local


async def credentials_of(request: Request, services: Services) -> Credentials:
    """The request's :class:`Credentials`; 401 (with ``WWW-Authenticate``) when keys mode gets no
    Authorization header, another scheme than Bearer, or no key after it. No database read."""
    if services.settings.auth_mode == "open":
        return Credentials(tenant=await _open_tenant(request, services))
    header = request.headers.get("authorization")
    if not header:
        raise unauthorized("this route needs an API key and the request has no Authorization header")
    scheme, _, key = header.strip().partition(" ")
    if scheme.lower() != "bearer":
        raise unauthorized(f"the Authorization header's scheme is {scheme!r}, not Bearer", "invalid_request")
    if not key.strip():
        raise unauthorized("the Authorization header has no key after 'Bearer'", "invalid_request")
    return Credentials(key=key.strip())


class BearerKey(HTTPBearer):
    """The HTTP bearer scheme of the OpenAPI, whose dependency gives the request's :class:`Credentials`
    (:func:`credentials_of`): one dependency, no database. A route that takes it instead of the tenant
    must call :func:`authenticate` before it reads anything."""

    async def __call__(self, request: Request) -> Credentials:  # type: ignore[override]
        return await credentials_of(request, request.app.state.services)


request_credentials = BearerKey(
    auto_error=False,
    scheme_name="apiKey",
    description="An API key of a tenant (`fite keys create --tenant T`), as `Authorization: Bearer <key>`. "
    "A server in open mode (FITE_AUTH_MODE=open, `fite serve`'s default, for local use only) needs none.",
)
CredentialsDep = Annotated[Credentials, Depends(request_credentials)]


def authenticate(services: Services, conn: Connection, credentials: Credentials) -> Tenant:
    """The tenant of checked ``credentials`` (blocking: call it in the threadpool): open mode's tenant, or
    the key's, from the process's key cache validated on ``conn`` (api/core/authcache.py), else 401."""
    if credentials.tenant is not None:
        return credentials.tenant
    return services.tenants.authenticate(services.db, conn, credentials.key)


def _authenticate_alone(services: Services, credentials: Credentials) -> Tenant:
    with services.db.engine.connect() as conn:
        return authenticate(services, conn, credentials)


async def tenant_of(services: Services, credentials: Credentials) -> Tenant:
    """The tenant of ``credentials``: open mode's at once, a key's in one threadpool hop (the cache's check)."""
    if credentials.tenant is not None:
        return credentials.tenant
    return await run_in_threadpool(_authenticate_alone, services, credentials)


async def tenant_of_request(request: Request, services: Services) -> Tenant:
    """The tenant the request acts for; 401 when its key is missing, malformed, unknown or revoked."""
    return await tenant_of(services, await credentials_of(request, services))


async def current_tenant(request: Request, credentials: CredentialsDep) -> Tenant:
    """The tenant the request acts for (a detached row: read its attributes, filter by its ``id``).

    Keys mode: the tenant of the ``Authorization: Bearer`` key, else 401 with ``WWW-Authenticate``
    (one hop to the threadpool: the key cache's check, a look-up on a miss). Open mode: the tenant
    ``local`` for every request (any key sent is ignored).
    """
    return await tenant_of(request.app.state.services, credentials)


TenantDep = Annotated[Tenant, Depends(current_tenant)]


def credentials_router(**kwargs: Any) -> APIRouter:
    """An APIRouter whose routes get the request's :class:`Credentials` (``CredentialsDep``, 401 documented)
    and check them themselves with :func:`authenticate` before reading anything: for a hot route that
    does its whole work in one threadpool hop (the status poll)."""
    responses = {**problems(401), **kwargs.pop("responses", {})}
    return APIRouter(
        dependencies=[Depends(request_credentials), *kwargs.pop("dependencies", [])], responses=responses, **kwargs
    )


def tenant_router(**kwargs: Any) -> APIRouter:
    """An APIRouter whose every route needs the request's tenant (401 documented): use it for /v1 routes,
    and take ``tenant: TenantDep`` in each route to scope its lookups (another tenant's row answers 404)."""
    responses = {**problems(401), **kwargs.pop("responses", {})}
    return APIRouter(
        dependencies=[Depends(current_tenant), *kwargs.pop("dependencies", [])], responses=responses, **kwargs
    )


# ------------------------------------------------------------------------- the tenant's resources
# Each answers 404 for another tenant's row as for one that never was.


def get_subject(session: Session, tenant: Tenant, subject_id: str) -> Subject:
    """The tenant's subject (404, as for a missing one, when it is another tenant's)."""
    subject = session.scalars(select(Subject).where(Subject.id == subject_id, Subject.tenant_id == tenant.id)).first()
    if subject is None:
        raise not_found("subject", subject_id)
    return subject


def get_outfit(session: Session, tenant: Tenant, outfit_id: str) -> Outfit:
    """The tenant's outfit (through its subject; 404 as for a missing one when it is another tenant's)."""
    stmt = select(Outfit).join(Subject).where(Outfit.id == outfit_id, Subject.tenant_id == tenant.id)
    outfit = session.scalars(stmt).first()
    if outfit is None:
        raise not_found("outfit", outfit_id)
    return outfit


def get_scan(session: Session, tenant: Tenant, scan_id: str) -> Scan:
    """The tenant's scan (through its outfit's subject; 404 when it is another tenant's)."""
    stmt = select(Scan).join(Outfit).join(Subject).where(Scan.id == scan_id, Subject.tenant_id == tenant.id)
    scan = session.scalars(stmt).first()
    if scan is None:
        raise not_found("scan", scan_id)
    return scan


def get_avatar(session: Session, tenant: Tenant, avatar_id: str) -> Avatar:
    """The tenant's avatar (through its subject; 404, as for a missing one, when it is another tenant's)."""
    stmt = select(Avatar).join(Subject).where(Avatar.id == avatar_id, Subject.tenant_id == tenant.id)
    avatar = session.scalars(stmt).first()
    if avatar is None:
        raise not_found("avatar", avatar_id)
    return avatar


def trained_artefact(session: Session, avatar: Avatar) -> Artefact:
    """The avatar's trained weights (409 while its job has not succeeded)."""
    art = session.get(Artefact, avatar.artefact_id) if avatar.artefact_id else None
    if art is None:
        raise ApiError(
            409, f"avatar {avatar.id} is not trained yet", f"an avatar whose job ({avatar.job_id}) succeeded"
        )
    return art


def get_animation(session: Session, tenant: Tenant, animation_id: str) -> Animation:
    """The tenant's animation (through its avatar's subject; 404 when it is another tenant's)."""
    stmt = (
        select(Animation).join(Avatar).join(Subject).where(Animation.id == animation_id, Subject.tenant_id == tenant.id)
    )
    ani = session.scalars(stmt).first()
    if ani is None:
        raise not_found("animation", animation_id)
    return ani


def get_artefact(session: Session, tenant: Tenant, artefact_id: str) -> Artefact:
    """The tenant's artefact (404, as for a missing one, when it is another tenant's)."""
    art = session.scalars(select(Artefact).where(Artefact.id == artefact_id, Artefact.tenant_id == tenant.id)).first()
    if art is None:
        raise not_found("artefact", artefact_id)
    return art


def get_job(session: Session, tenant_id: str, job_id: str) -> Job | None:
    """The tenant's job, or ``None`` (another tenant's job is as missing as one that never was)."""
    return session.scalars(select(Job).where(Job.id == job_id, Job.tenant_id == tenant_id)).first()


def require_job(session: Session, tenant: Tenant, job_id: str) -> Job:
    """The tenant's job (404 when :func:`get_job` finds none)."""
    job = get_job(session, tenant.id, job_id)
    if job is None:
        raise not_found("job", job_id)
    return job

"""FastAPI dependencies: the process's services, a session per request, and the request's tenant."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from api.core.auth import local_tenant, tenant_of_key, unauthorized
from api.core.db.models import Tenant
from api.core.services import Services
from api.http.schemas.common import problems

# declares the scheme in the OpenAPI (HTTP bearer); the header is checked by current_tenant
_bearer = HTTPBearer(
    auto_error=False,
    scheme_name="apiKey",
    description="An API key of a tenant (`fite keys create --tenant T`), as `Authorization: Bearer <key>`. "
    "A server in open mode (FITE_AUTH_MODE=open, `fite serve`'s default, for local use only) needs none.",
)


async def get_services(request: Request) -> Services:
    # async: an attribute lookup needs no hop to the threadpool (each hop costs ~0.2 ms)
    return request.app.state.services


def get_session(services: Annotated[Services, Depends(get_services)]) -> Iterator[Session]:
    with services.db.session() as session:
        yield session


ServicesDep = Annotated[Services, Depends(get_services)]
SessionDep = Annotated[Session, Depends(get_session)]


def _lookup(services: Services, key: str | None) -> Tenant:
    with services.db.session() as session:
        tenant = local_tenant(session) if key is None else tenant_of_key(session, key)
        session.expunge(tenant)
        return tenant


async def current_tenant(
    request: Request,
    services: ServicesDep,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Tenant:
    """The tenant the request acts for (a detached row: read its attributes, filter by its ``id``).

    Keys mode: the tenant of the ``Authorization: Bearer`` key, else 401 with ``WWW-Authenticate``.
    Open mode: the tenant ``local`` for every request (any key sent is ignored).
    """
    if services.settings.auth_mode == "open":
        local = getattr(request.app.state, "local_tenant", None)
        if local is None:  # looked up (or made) once per process: no hop to the threadpool afterwards
            local = request.app.state.local_tenant = await run_in_threadpool(_lookup, services, None)
        return local
    header = request.headers.get("authorization")
    if not header:
        raise unauthorized("this route needs an API key and the request has no Authorization header")
    scheme, _, key = header.strip().partition(" ")
    if scheme.lower() != "bearer":
        raise unauthorized(f"the Authorization header's scheme is {scheme!r}, not Bearer", "invalid_request")
    if not key.strip():
        raise unauthorized("the Authorization header has no key after 'Bearer'", "invalid_request")
    return await run_in_threadpool(_lookup, services, key.strip())


TenantDep = Annotated[Tenant, Depends(current_tenant)]


def tenant_router(**kwargs: Any) -> APIRouter:
    """An APIRouter whose every route needs the request's tenant (401 documented): use it for /v1 routes,
    and take ``tenant: TenantDep`` in each route to scope its lookups (another tenant's row answers 404)."""
    responses = {**problems(401), **kwargs.pop("responses", {})}
    return APIRouter(
        dependencies=[Depends(current_tenant), *kwargs.pop("dependencies", [])], responses=responses, **kwargs
    )

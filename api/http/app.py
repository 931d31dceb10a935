"""The FastAPI app factory: routers, the one error handler, CORS, and the process's services."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from api.core import heap, pointbin
from api.core.services import Services
from api.core.settings import Settings, get_settings
from api.core.webhooks import warn_default_secret
from api.http import metrics
from api.http.errors import install_error_handlers
from api.http.hosts import install_host_check
from api.http.limits import install_limits
from api.http.routes import animations, artefacts, avatars, bodies, exports, health, jobs, outfits, scans, subjects
from api.http.routes import metrics as metrics_routes
from api.http.routes import viewer as viewer_routes

log = logging.getLogger(__name__)

VERSION = "0.1.0"
DESCRIPTION = f"""
Turns 3D scans of clothed people (with their SMPL body fits) into animatable point avatars
(FITE, Lin et al., ECCV 2022). Upload scans to an outfit of a subject, train the outfit's template
(stage one) and an avatar (stage two) as jobs, then animate it or pose it on demand.

Errors are `application/problem+json` objects whose `detail` says what was wrong and whose
`accepted` says what would be accepted. Job-creating POSTs accept an `Idempotency-Key` header.

## Authentication and tenants

Every `/v1` request sends `Authorization: Bearer <key>`, an API key of a tenant (`fite keys create
--tenant T`); without a valid key it answers 401 with `WWW-Authenticate: Bearer`. Every resource
belongs to the tenant that made it: another tenant's ids answer 404, as missing ones do, and lists
show only the caller's rows. A server in open mode (`FITE_AUTH_MODE=open`, the default of
`fite serve`, for local use only) needs no key: every request acts as the tenant `local`.

## Compact binary point format

{pointbin.DESCRIPTION}
"""


def create_app(settings: Settings | None = None, services: Services | None = None, reaper: bool = False) -> FastAPI:
    """The app; ``services`` (or ``settings``) default to the environment's. With ``reaper`` the app runs
    the job reaper's thread while it serves (api/core/reaper.py; FITE_REAPER=false turns it off)."""
    settings = settings or (services.settings if services else get_settings())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from api.core.reaper import start_reaper

        running = start_reaper(app.state.services, "api") if reaper else None
        yield
        if running is not None:
            running.stop()
        if own_services:
            app.state.services.close()

    own_services = services is None
    app = FastAPI(
        title="FITE avatar service",
        version=VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
        openapi_tags=[
            {"name": n}
            for n in ("health", "bodies", "subjects", "outfits", "scans", "jobs", "avatars", "animations", "artefacts")
        ],
    )
    app.state.services = services or Services.from_settings(settings)
    install_error_handlers(app)
    install_limits(app, settings)  # inside CORS: a 429 or 413 carries the CORS headers
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE", "OPTIONS"],
            allow_headers=["*"],
            expose_headers=["ETag", "Content-Range", "Accept-Ranges", "Location", "Content-Length"],
        )
    install_host_check(app, settings)  # outside the limits and CORS: a rebinding page's request goes no further
    metrics.install(app)  # outermost: times every answer (401, 413, 429 included), gives each request an id
    app.include_router(jobs.poll_router)  # first: the route clients poll is matched without trying the others
    for module in (health, bodies, subjects, outfits, scans, jobs, avatars, animations, exports, artefacts):
        app.include_router(module.router)
    app.include_router(metrics_routes.router)  # /metrics: Prometheus, no API key
    app.include_router(viewer_routes.router)  # /viewer: the web viewer (not in the OpenAPI schema)
    return app


def app_from_env() -> FastAPI:
    """Entry point for uvicorn (``uvicorn --factory api.http.app:app_from_env``); a bad setting stops
    start-up with the message naming it."""
    from api.core.logcontext import configure_api_logging
    from api.core.settings import SettingsError

    configure_api_logging()  # the api loggers' lines name the request id
    try:
        app = create_app(reaper=True)
    except SettingsError as err:
        raise SystemExit(f"fite api: {err}") from None
    warn_default_secret(get_settings())
    # last, after all that start-up imports and builds: full collections then skip it (api/core/heap.py)
    heap.install()
    return app

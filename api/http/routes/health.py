"""Liveness (``/healthz``: the process answers) and readiness (``/readyz``: broker, DB, storage).

``/readyz`` needs no key, so it names the part that failed in fixed words; the exception (addresses,
paths, driver messages) goes to the operator's log only."""

from __future__ import annotations

import logging
import time

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from api.core.storage import StoreFullError
from api.http.deps import ServicesDep

router = APIRouter(tags=["health"])
log = logging.getLogger(__name__)
FAILED_DETAIL = {
    "broker": "the job queue (Redis broker) does not answer",
    "database": "the database does not answer",
    "storage": "the artefact store is not usable",
}
FULL_DETAIL = "the artefact store's volume is full"


class Health(BaseModel):
    status: str


class Check(BaseModel):
    ok: bool
    detail: str
    ms: float


class Ready(BaseModel):
    status: str
    checks: dict[str, Check]


@router.get("/healthz", operation_id="healthz", response_model=Health)
def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    operation_id="readyz",
    response_model=Ready,
    responses={503: {"model": Ready, "description": "a dependency is down (named in checks)"}},
)
def readyz(services: ServicesDep) -> JSONResponse:
    checks: dict[str, Check] = {}
    for name, probe in (
        ("broker", services.ping_broker),
        ("database", services.db.ping),
        ("storage", services.store.ping),
    ):
        t0 = time.perf_counter()
        try:
            probe()
            checks[name] = Check(ok=True, detail="ok", ms=round((time.perf_counter() - t0) * 1000, 1))
        except Exception as err:  # each dependency fails in its own way; name it and go on
            log.warning("readiness: %s failed: %s: %s", name, type(err).__name__, err)
            detail = FULL_DETAIL if isinstance(err, StoreFullError) else FAILED_DETAIL[name]
            checks[name] = Check(ok=False, detail=detail, ms=round((time.perf_counter() - t0) * 1000, 1))
    ok = all(c.ok for c in checks.values())
    body = Ready(
        status="ready" if ok else "unavailable: " + ", ".join(n for n, c in checks.items() if not c.ok), checks=checks
    )
    return JSONResponse(body.model_dump(), status_code=200 if ok else 503)

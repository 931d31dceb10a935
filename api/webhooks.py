"""Webhooks: a job's JSON POSTed to its ``webhook_url`` on the terminal state, signed.

The header ``X-Fite-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256 of "<t>.<body>">`` lets the
receiver check that the call comes from this service and is fresh. The key is the job's tenant's
own webhook secret (shown by ``fite tenants create`` and ``fite tenants rotate-webhook-secret``);
the tenant ``local`` of open mode, which has none, signs with FITE_WEBHOOK_SECRET.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import time
from typing import Any

import httpx
from sqlalchemy.orm import Session

from api.db.models import Tenant
from api.settings import Settings

log = logging.getLogger(__name__)

SIGNATURE_HEADER = "X-Fite-Signature"
ATTEMPTS = 3


def tenant_secret(session: Session, tenant_id: str, settings: Settings) -> str:
    """The key that signs the webhooks of the tenant's jobs."""
    tenant = session.get(Tenant, tenant_id)
    return tenant.webhook_secret if tenant is not None and tenant.webhook_secret else settings.webhook_secret


def sign(secret: str, body: bytes, timestamp: int) -> str:
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={timestamp},v1={mac}"


def verify(secret: str, body: bytes, header: str, tolerance_s: float = 300.0) -> bool:
    """Whether ``header`` is a valid, fresh signature of ``body`` (for receivers and tests)."""
    try:
        parts = dict(p.split("=", 1) for p in header.split(","))
        ts = int(parts["t"])
    except (ValueError, KeyError):
        return False
    if abs(time.time() - ts) > tolerance_s:
        return False
    return hmac.compare_digest(sign(secret, body, ts), header)


def deliver(url: str, payload: dict[str, Any], secret: str, timeout_s: float) -> str:
    """POST ``payload``; up to 3 attempts. Returns a short status for the job row (never raises)."""
    body = json.dumps(payload, separators=(",", ":"), default=str).encode()
    last = ""
    for attempt in range(ATTEMPTS):
        headers = {"Content-Type": "application/json", SIGNATURE_HEADER: sign(secret, body, int(time.time()))}
        try:
            r = httpx.post(url, content=body, headers=headers, timeout=timeout_s)
            if r.status_code < 300:
                return f"delivered ({r.status_code})"
            last = f"HTTP {r.status_code}"
        except httpx.HTTPError as err:
            last = f"{type(err).__name__}: {err}"
        if attempt + 1 < ATTEMPTS:
            time.sleep(0.5 * 2**attempt)
    log.warning("webhook %s failed after %d attempts: %s", url, ATTEMPTS, last)
    return f"failed after {ATTEMPTS} attempts ({last})"[:200]

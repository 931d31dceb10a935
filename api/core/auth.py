"""Tenants and API keys: making and revoking keys, and finding the tenant of a request.

A key reads ``fite_<16 hex>_<43 urlsafe characters>``: the hex part is the key's public id
(``key_<16 hex>``, what listings and revocation name), the rest is 32 random bytes. The key is
shown once, when it is made; the database keeps only its SHA-256 (a fast hash is right for a
high-entropy secret: there is nothing to guess), compared in constant time.

In open mode (FITE_AUTH_MODE=open, the ``fite serve`` default, for local use only) every request
acts as the tenant ``local`` and no key is needed.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from api.core.db.models import LOCAL_TENANT, ApiKey, Tenant, utcnow
from api.core.errors import UnauthorizedError

KEY_PREFIX = "fite_"
KEY_ID_HEX = 16
KEY_SECRET_BYTES = 32
WEBHOOK_SECRET_BYTES = 32
TENANT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
TENANT_NAME_ACCEPTED = "1 to 100 letters, digits, '.', '_' or '-', starting with a letter or digit"
KEY_ACCEPTED = "an 'Authorization: Bearer <key>' header with an API key made by `fite keys create --tenant T`"
_KEY = re.compile(rf"^{KEY_PREFIX}([0-9a-f]{{{KEY_ID_HEX}}})_([A-Za-z0-9_-]{{20,100}})$")
_DUMMY_HASH = hashlib.sha256(b"no such key").hexdigest()


class TenancyError(ValueError):
    """A tenant or key operation was refused (the message says what is wrong and what is accepted)."""


@dataclass(frozen=True)
class NewKey:
    """A key just made: ``key`` is shown once and never stored."""

    id: str
    tenant_id: str
    name: str
    key: str


@dataclass(frozen=True)
class NewTenant:
    tenant: Tenant
    webhook_secret: str


def key_sha256(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def new_webhook_secret() -> str:
    return "whsec_" + secrets.token_urlsafe(WEBHOOK_SECRET_BYTES)


# ---------------------------------------------------------------------------------------------- tenants
def effective_limit(tenant: Tenant, default: int) -> int:
    """The tenant's limit of concurrently running training jobs (its own, else the settings' default)."""
    return tenant.max_training_jobs if tenant.max_training_jobs is not None else default


def find_tenant(session: Session, ref: str) -> Tenant:
    """A tenant by id or name; :class:`TenancyError` when there is none."""
    tenant = session.get(Tenant, ref) or session.scalars(select(Tenant).where(Tenant.name == ref)).first()
    if tenant is None:
        names = ", ".join(session.scalars(select(Tenant.name).order_by(Tenant.name).limit(20))) or "none yet"
        raise TenancyError(f"no tenant {ref!r}; accepted: a tenant id or name ({names}; `fite tenants list`)")
    return tenant


def create_tenant(session: Session, name: str, max_training_jobs: int | None = None) -> NewTenant:
    """A new tenant with its own webhook secret (returned once; ``fite tenants rotate-webhook-secret``)."""
    if not TENANT_NAME.match(name):
        raise TenancyError(f"tenant name {name!r}; accepted: {TENANT_NAME_ACCEPTED}")
    if max_training_jobs is not None and max_training_jobs < 1:
        raise TenancyError(f"--max-training-jobs {max_training_jobs}; accepted: a whole number of at least 1")
    if session.scalars(select(Tenant).where(Tenant.name == name)).first() is not None:
        raise TenancyError(f"a tenant named {name!r} exists already; accepted: a new name")
    secret = new_webhook_secret()
    tenant = Tenant(name=name, max_training_jobs=max_training_jobs, webhook_secret=secret)
    session.add(tenant)
    session.commit()
    return NewTenant(tenant, secret)


def set_training_limit(session: Session, ref: str, max_training_jobs: int | None) -> Tenant:
    if max_training_jobs is not None and max_training_jobs < 1:
        raise TenancyError(f"--max-training-jobs {max_training_jobs}; accepted: a whole number of at least 1")
    tenant = find_tenant(session, ref)
    tenant.max_training_jobs = max_training_jobs
    session.commit()
    return tenant


def set_caps(
    session: Session,
    ref: str,
    *,
    max_queued_jobs: int | None = None,
    max_animate_jobs: int | None = None,
    max_storage_mb: float | None = None,
    reset: bool = False,
) -> Tenant:
    """Set the tenant's own caps of api/http/caps.py (those given); ``reset`` first puts all three back to the
    settings' defaults. ``max_storage_mb`` 0: no storage cap for this tenant."""
    for option, value in (("--max-queued-jobs", max_queued_jobs), ("--max-animate-jobs", max_animate_jobs)):
        if value is not None and value < 1:
            raise TenancyError(f"{option} {value}; accepted: a whole number of at least 1")
    if max_storage_mb is not None and not max_storage_mb >= 0:
        raise TenancyError(f"--max-storage-mb {max_storage_mb}; accepted: MiB of at least 0 (0: no cap)")
    tenant = find_tenant(session, ref)
    if reset:
        tenant.max_queued_jobs = tenant.max_animate_jobs = tenant.max_storage_mb = None
    if max_queued_jobs is not None:
        tenant.max_queued_jobs = max_queued_jobs
    if max_animate_jobs is not None:
        tenant.max_animate_jobs = max_animate_jobs
    if max_storage_mb is not None:
        tenant.max_storage_mb = max_storage_mb
    session.commit()
    return tenant


def rotate_webhook_secret(session: Session, ref: str) -> str:
    tenant = find_tenant(session, ref)
    tenant.webhook_secret = new_webhook_secret()
    session.commit()
    return tenant.webhook_secret


def local_tenant(session: Session) -> Tenant:
    """The ``local`` tenant of open mode (made on first use when the migration's row was deleted)."""
    tenant = session.get(Tenant, LOCAL_TENANT)
    if tenant is not None:
        return tenant
    try:
        session.add(Tenant(id=LOCAL_TENANT, name=LOCAL_TENANT))
        session.commit()
    except IntegrityError:  # made at the same moment by another request
        session.rollback()
    return session.get(Tenant, LOCAL_TENANT)


# ---------------------------------------------------------------------------------------------- keys
def create_key(session: Session, tenant_ref: str, name: str = "") -> NewKey:
    tenant = find_tenant(session, tenant_ref)
    if len(name) > 100:
        raise TenancyError("--name is longer than 100 characters; accepted: a shorter name")
    hex_id = secrets.token_hex(KEY_ID_HEX // 2)
    key = f"{KEY_PREFIX}{hex_id}_{secrets.token_urlsafe(KEY_SECRET_BYTES)}"
    row = ApiKey(id=f"key_{hex_id}", tenant_id=tenant.id, name=name, key_sha256=key_sha256(key))
    session.add(row)
    session.commit()
    return NewKey(row.id, tenant.id, name, key)


def revoke_key(session: Session, key_id: str) -> ApiKey:
    row = session.get(ApiKey, key_id)
    if row is None:
        raise TenancyError(f"no API key {key_id!r}; accepted: a key id as `fite keys list` shows (key_...)")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        session.commit()
    return row


def list_keys(session: Session, tenant_ref: str | None = None) -> list[ApiKey]:
    stmt = select(ApiKey).order_by(ApiKey.created_at, ApiKey.id)
    if tenant_ref is not None:
        stmt = stmt.where(ApiKey.tenant_id == find_tenant(session, tenant_ref).id)
    return list(session.scalars(stmt))


def list_tenants(session: Session) -> list[tuple[Tenant, int]]:
    """Every tenant with its number of usable (unrevoked) keys."""
    live = (
        select(ApiKey.tenant_id, func.count().label("n"))
        .where(ApiKey.revoked_at.is_(None))
        .group_by(ApiKey.tenant_id)
        .subquery()
    )
    rows = session.execute(
        select(Tenant, func.coalesce(live.c.n, 0)).outerjoin(live, live.c.tenant_id == Tenant.id).order_by(Tenant.name)
    )
    return [(t, int(n)) for t, n in rows]


# ---------------------------------------------------------------------------------------------- requests
def unauthorized(detail: str, error: str | None = None) -> UnauthorizedError:
    """A refused key (401 with a ``WWW-Authenticate`` challenge naming ``error``, when given)."""
    return UnauthorizedError(detail, KEY_ACCEPTED, reason=error)


def tenant_of_key(session: Session, key: str) -> Tenant:
    """The tenant of a presented key; an :class:`UnauthorizedError` when it is malformed, unknown or revoked."""
    m = _KEY.match(key)
    if m is None:
        hmac.compare_digest(_DUMMY_HASH, key_sha256(key))
        raise unauthorized("the API key is not one this service makes (fite_<id>_<secret>)", "invalid_token")
    row = session.get(ApiKey, f"key_{m.group(1)}")
    ok = hmac.compare_digest(row.key_sha256 if row is not None else _DUMMY_HASH, key_sha256(key))
    if row is None or not ok:
        raise unauthorized("the API key is not valid", "invalid_token")
    if row.revoked_at is not None:
        raise unauthorized(f"the API key {row.id} was revoked", "invalid_token")
    tenant = session.get(Tenant, row.tenant_id)
    if tenant is None:  # the tenant went with its keys (cascade); kept for a race with its deletion
        raise unauthorized("the API key's tenant no longer exists", "invalid_token")
    return tenant


def touch_tenant(session: Session, tenant_id: str) -> None:
    """Write-lock the tenant's row (a no-op update) until the transaction ends: claims of training jobs
    of one tenant then happen one at a time, on PostgreSQL (row lock) and SQLite (database lock) alike."""
    session.execute(update(Tenant).where(Tenant.id == tenant_id).values(max_training_jobs=Tenant.max_training_jobs))

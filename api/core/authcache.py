"""The tenant of a request, cached per process and checked against the database at every request.

Looking a key up costs two ORM reads (the key's row, its tenant's row) in a session of its own;
most requests present a key seen a moment ago. :class:`TenantCache` keeps, per process, the tenant
of each key it has checked, together with the database's **auth generation**: a number in the
one-row table ``auth_state`` that the database itself moves on every change that could make a
cached answer wrong (triggers of migration 0003: any update or deletion of an API key, a deletion of
a tenant, an update that changes a tenant's row). Each request reads that number (one primary-key
read, no aggregate) and serves a cached tenant only when the number is the one read *before* that
tenant was checked; otherwise it looks the key up again. So a key revoked by any process (another
API process, ``fite keys revoke``, plain SQL) answers 401 on the next request of every process, and
a deleted key or tenant is never served.

Why reading the number first is enough: a change commits together with its bump of the generation,
and an entry is stored under the generation read before its lookup began. If the entry's generation
is still current, nothing has changed since that read, so the lookup's answer still holds (on
PostgreSQL each statement sees the latest commits, on SQLite a read transaction sees one snapshot:
both are covered by reading the generation before the key).

The cache holds entries of one generation at a time (a new generation empties it), at most
:data:`MAX_ENTRIES` keys (the oldest dropped first), keyed by the SHA-256 of the presented key (the
key itself is not kept). Failures are not cached: a bad key is looked up (and refused) each time.
The tenants it hands out are detached rows shared by the requests of one key: read their
attributes, never change them or add them to a session.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from sqlalchemy import Connection, select

from api.core.auth import key_sha256, local_tenant, tenant_of_key
from api.core.db.models import AuthState, Tenant
from api.core.db.session import Database

MAX_ENTRIES = 10_000
_LOCAL = "local"  # the cache's name for open mode's answer (no key): never a SHA-256
_GENERATION = select(AuthState.generation).where(AuthState.id == AuthState.ROW_ID)


class AuthStateMissing(RuntimeError):
    """The database has no ``auth_state`` row (not migrated to 0003, or the row was deleted)."""


def read_generation(conn: Connection) -> int:
    """The database's auth generation (see the module's documentation)."""
    value = conn.execute(_GENERATION).scalar()
    if value is None:
        raise AuthStateMissing("the database has no auth_state row: run the migrations (`fite db upgrade`)")
    return int(value)


@dataclass(frozen=True)
class CachedTenant:
    """A cache entry: the key's tenant and the generation read before it was checked."""

    tenant: Tenant
    generation: int


@dataclass(frozen=True)
class CacheStats:
    hits: int
    misses: int
    entries: int
    generation: int | None


class TenantCache:
    """Tenants of recently checked keys, valid while the database's auth generation stays put (thread-safe)."""

    def __init__(self, max_entries: int = MAX_ENTRIES) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries {max_entries}; accepted: at least 1")
        self.max_entries = max_entries
        self._lock = threading.Lock()
        self._generation: int | None = None
        self._entries: dict[str, Tenant] = {}  # of self._generation
        self._hits = 0
        self._misses = 0

    def authenticate(self, db: Database, conn: Connection, key: str | None) -> Tenant:
        """The tenant of ``key`` (``None``: open mode's tenant ``local``), or the 401 :class:`ApiError` of
        :func:`api.core.auth.tenant_of_key`. ``conn`` reads the generation (the caller may go on reading with
        it); a miss looks the key up in a session of its own on ``db``."""
        name = _LOCAL if key is None else key_sha256(key)
        generation = read_generation(conn)
        with self._lock:
            tenant = self._entries.get(name) if generation == self._generation else None
            if tenant is not None:
                self._hits += 1
                return tenant
            self._misses += 1
        tenant = lookup(db, key)
        self._put(name, tenant, generation)
        return tenant

    def entry(self, key: str | None) -> CachedTenant | None:
        """The cached tenant of ``key`` with its generation, unchecked (no database): a caller may serve it
        only after reading the current generation and finding it equal (in the statement that reads what
        it serves, the status poll's; then :meth:`note_hit`), else it goes through :meth:`authenticate`."""
        name = _LOCAL if key is None else key_sha256(key)
        with self._lock:
            tenant = self._entries.get(name)
            return None if tenant is None or self._generation is None else CachedTenant(tenant, self._generation)

    def note_hit(self) -> None:
        with self._lock:
            self._hits += 1

    def tenant(self, db: Database, key: str | None) -> Tenant:
        """:meth:`authenticate` on a connection of its own (for routes that read nothing else with it)."""
        with db.engine.connect() as conn:
            return self.authenticate(db, conn, key)

    def _put(self, name: str, tenant: Tenant, generation: int) -> None:
        with self._lock:
            if generation != self._generation:  # every entry is of another generation: none can be served
                self._entries.clear()
                self._generation = generation
            elif name not in self._entries and len(self._entries) >= self.max_entries:
                del self._entries[next(iter(self._entries))]
            self._entries[name] = tenant

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(self._hits, self._misses, len(self._entries), self._generation)


def lookup(db: Database, key: str | None) -> Tenant:
    """The reference look-up, uncached: the key's tenant (a detached row), or 401; open mode's ``local``."""
    with db.session() as session:
        tenant = local_tenant(session) if key is None else tenant_of_key(session, key)
        session.expunge(tenant)
        return tenant

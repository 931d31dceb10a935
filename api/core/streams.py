"""Places for job event streams: at most ``FITE_TENANT_MAX_STREAMS`` open streams per tenant, counted
across every API process.

``GET /v1/jobs/{id}/events`` holds a connection and polls the job's row for as long as the stream is
open, so open streams are a resource like running jobs. Each tenant's open streams are the members of
one Redis sorted set (``fite:streams:TENANT``), scored by the wall-clock time (milliseconds) when the
member's lease runs out. A stream takes a place when it opens (one Lua script: expired members
dropped, the rest counted, the new one added only under the limit, so two processes cannot both take
the last place), renews its lease whenever it re-checks its caller's key (every
``FITE_STREAM_RECHECK_S``) and gives the place back when it ends, however it ends. A process that
crashes leaves its members behind, and they stop counting once their leases (:data:`LEASE_FACTOR`
re-check intervals, 30 s by default) run out; the key itself expires when no stream renews it.

Redis down: a stream that cannot reach Redis when it opens is counted by this process alone (every
place the process holds, whatever the Redis state when it was taken), so the limit then holds per API
process instead of across them; one warning in the log every :data:`LOG_EVERY_S`, Redis not asked
again for :data:`RETRY_AFTER_DOWN_S`. A lease that cannot be renewed is left to run out.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import redis

log = logging.getLogger(__name__)

KEY_PREFIX = "fite:streams:"
LEASE_FACTOR = 6  # a place's lease lasts this many re-check intervals (a stream renews it at each)
MIN_LEASE_S = 5.0
LOG_EVERY_S = 30.0
RETRY_AFTER_DOWN_S = 5.0

# KEYS[1] the tenant's set; ARGV: now (ms), the new member's lease end (ms), limit, member, key TTL (ms).
# Returns {1, open streams with the new one} or {0, open streams} when the tenant is at its limit.
_TAKE = """
redis.call('zremrangebyscore', KEYS[1], '-inf', ARGV[1])
local n = redis.call('zcard', KEYS[1])
if n >= tonumber(ARGV[3]) then return {0, n} end
redis.call('zadd', KEYS[1], ARGV[2], ARGV[4])
redis.call('pexpire', KEYS[1], ARGV[5])
return {1, n + 1}
"""
# renew a member's lease only while it is still there (a member dropped as expired stays dropped)
_RENEW = """
if redis.call('zscore', KEYS[1], ARGV[1]) then
  redis.call('zadd', KEYS[1], 'XX', ARGV[2], ARGV[1])
  redis.call('pexpire', KEYS[1], ARGV[3])
  return 1
end
return 0
"""


def clock() -> float:
    """Seconds since the epoch: the leases are wall-clock times, the same in every API process."""
    return time.time()


class StreamsFull(Exception):
    """The tenant has ``limit`` streams open already (``open`` of them counted)."""

    def __init__(self, open_streams: int, limit: int, shared: bool) -> None:
        super().__init__(f"{open_streams} of {limit} event streams open")
        self.open = open_streams
        self.limit = limit
        self.shared = shared  # counted in Redis across the API processes (else by this process alone)


@dataclass(frozen=True)
class StreamPlace:
    """One open stream's place: ``shared`` when it is a member of the tenant's Redis set."""

    tenant_id: str
    member: str
    shared: bool


class StreamPlaces:
    """The per-tenant places of event streams (see the module's documentation); thread-safe."""

    def __init__(self, redis_client: Callable[[], redis.Redis] | None, limit: int, recheck_s: float) -> None:
        self._redis = redis_client
        self.limit = limit
        self.lease_s = max(LEASE_FACTOR * recheck_s, MIN_LEASE_S)
        self._lock = threading.Lock()
        self._local: dict[str, set[str]] = {}
        self._down_until = 0.0
        self._last_log = -math.inf
        self._take: Any = None  # the Lua scripts, registered on first use
        self._renew: Any = None

    def _scripts(self) -> tuple[Any, Any]:
        if self._take is None:
            client = self._redis()
            self._take, self._renew = client.register_script(_TAKE), client.register_script(_RENEW)
        return self._take, self._renew

    def _redis_down(self, err: Exception, now: float) -> None:
        self._down_until = now + RETRY_AFTER_DOWN_S
        if now - self._last_log >= LOG_EVERY_S:
            self._last_log = now
            log.warning(
                "event streams counted per process: Redis is unreachable (%s: %s); at most %d per tenant "
                "in this process",
                type(err).__name__,
                err,
                self.limit,
            )

    def take(self, tenant_id: str) -> StreamPlace:
        """A place for a new stream of the tenant; :class:`StreamsFull` when it has ``limit`` open."""
        member = secrets.token_hex(8)
        now = clock()
        if self._redis is not None and now >= self._down_until:
            try:
                take, _ = self._scripts()
                ms, lease_ms = int(now * 1000), int(self.lease_s * 1000)
                ok, n = take(keys=[KEY_PREFIX + tenant_id], args=[ms, ms + lease_ms, self.limit, member, lease_ms])
            except Exception as err:  # redis raises ConnectionError, TimeoutError, OSError, ...
                self._redis_down(err, now)
            else:
                if not int(ok):
                    raise StreamsFull(int(n), self.limit, shared=True)
                with self._lock:
                    self._local.setdefault(tenant_id, set()).add(member)
                return StreamPlace(tenant_id, member, shared=True)
        with self._lock:
            held = self._local.setdefault(tenant_id, set())
            if len(held) >= self.limit:
                raise StreamsFull(len(held), self.limit, shared=False)
            held.add(member)
        return StreamPlace(tenant_id, member, shared=False)

    def renew(self, place: StreamPlace) -> None:
        """Extend the place's lease (a stream calls it at each re-check); a Redis error is logged, not raised."""
        if not place.shared or self._redis is None:
            return
        now = clock()
        if now < self._down_until:
            return
        try:
            _, renew = self._scripts()
            lease_ms = int(self.lease_s * 1000)
            renew(keys=[KEY_PREFIX + place.tenant_id], args=[place.member, int(now * 1000) + lease_ms, lease_ms])
        except Exception as err:
            self._redis_down(err, now)

    def give_back(self, place: StreamPlace) -> None:
        """The stream ended: its place is free at once (a Redis error leaves it to its lease)."""
        with self._lock:
            held = self._local.get(place.tenant_id)
            if held is not None:
                held.discard(place.member)
                if not held:
                    del self._local[place.tenant_id]
        if not place.shared or self._redis is None:
            return
        try:
            self._redis().zrem(KEY_PREFIX + place.tenant_id, place.member)
        except Exception as err:
            self._redis_down(err, clock())

    def held_here(self, tenant_id: str) -> int:
        """Places of the tenant that this process holds."""
        with self._lock:
            return len(self._local.get(tenant_id, ()))

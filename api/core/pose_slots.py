"""Admission of posing requests: a request waits for a pose worker only while one has room.

Posing on demand (``POST /v1/avatars/{id}/pose``) is answered by the workers of the ``pose`` queue,
while the API thread of the request waits for the answer. Without a bound, a burst of such requests
(or a pose worker that is gone) holds one API thread each for the whole wait and starves the other
requests of the thread pool. Two sorted sets in Redis, shared by every API process and worker:

- ``fite:pose:workers``: each pose worker's name, scored by the time of its last beat
  (:class:`PoseBeat`, every third of ``pose_worker_ttl_s``); a worker is live while its beat is
  younger than ``pose_worker_ttl_s``.
- ``fite:pose:inflight``: one member per admitted request, scored by the time its wait ends; the
  request removes it when it ends, and an API process killed meanwhile leaves one that expires at
  its deadline.

A request is admitted (:meth:`PoseSlots.acquire`, one Lua script, so that concurrent API processes
never admit more than the room) while fewer than ``live workers x pose_slots_per_worker`` requests
are in flight; else it answers 503 with Retry-After at once. Times are the callers' clocks (epoch
seconds): machines a few seconds apart in time only shift when a beat expires.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass

import redis

log = logging.getLogger(__name__)

WORKERS_KEY = "fite:pose:workers"
INFLIGHT_KEY = "fite:pose:inflight"

# KEYS: workers, inflight; ARGV: now, worker ttl, slots per worker, request id, request deadline
_ACQUIRE = """
local now = tonumber(ARGV[1])
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now - tonumber(ARGV[2]))
redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', now)
local workers = redis.call('ZCARD', KEYS[1])
local inflight = redis.call('ZCARD', KEYS[2])
local room = workers * tonumber(ARGV[3])
if inflight >= room then
  return {0, workers, inflight}
end
redis.call('ZADD', KEYS[2], ARGV[5], ARGV[4])
return {1, workers, inflight + 1}
"""


@dataclass(frozen=True)
class Admission:
    """The answer of :meth:`PoseSlots.acquire`.

    Attributes:
        admitted: whether the request may wait for a pose worker.
        ticket: the request's member of the in-flight set (release it when the request ends).
        workers: live pose workers.
        inflight: requests in flight, this one included when admitted.
        room: requests the live workers take at once.
    """

    admitted: bool
    ticket: str
    workers: int
    inflight: int
    room: int


class PoseSlots:
    """The two sets above, on the broker's Redis (``client``: a redis-py client with short timeouts)."""

    def __init__(self, client: redis.Redis, slots_per_worker: int, worker_ttl_s: float) -> None:
        self.client = client
        self.slots_per_worker = slots_per_worker
        self.worker_ttl_s = worker_ttl_s
        self._acquire = client.register_script(_ACQUIRE)

    def acquire(self, wait_s: float, now: float | None = None) -> Admission:
        """Admit one request that waits at most ``wait_s`` (or say why not); raises redis errors."""
        now = time.time() if now is None else now
        ticket = uuid.uuid4().hex
        args = [now, self.worker_ttl_s, self.slots_per_worker, ticket, now + wait_s]
        ok, workers, inflight = self._acquire(keys=[WORKERS_KEY, INFLIGHT_KEY], args=args)
        return Admission(bool(ok), ticket, int(workers), int(inflight), int(workers) * self.slots_per_worker)

    def release(self, ticket: str) -> None:
        """End an admitted request (errors are logged: its member expires at its deadline anyway)."""
        try:
            self.client.zrem(INFLIGHT_KEY, ticket)
        except redis.RedisError as err:
            log.warning("could not release posing slot %s (%s); it expires at its deadline", ticket, err)

    def beat(self, worker: str, now: float | None = None) -> None:
        """Mark ``worker`` live as of ``now``."""
        self.client.zadd(WORKERS_KEY, {worker: time.time() if now is None else now})

    def leave(self, worker: str) -> None:
        """``worker`` stops (it no longer counts as room)."""
        self.client.zrem(WORKERS_KEY, worker)

    def live_workers(self, now: float | None = None) -> int:
        now = time.time() if now is None else now
        return int(self.client.zcount(WORKERS_KEY, now - self.worker_ttl_s, "+inf"))


class PoseBeat:
    """A pose worker's beat: a daemon thread calling :meth:`PoseSlots.beat` every ``ttl / 3`` seconds
    until :meth:`stop` (which takes the worker out of the set at once)."""

    def __init__(self, slots: Callable[[], PoseSlots], worker: str) -> None:
        self._slots = slots
        self.worker = worker
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pose-beat", daemon=True)

    def start(self) -> PoseBeat:
        self._thread.start()
        return self

    def _run(self) -> None:
        slots = self._slots()
        while not self._stop.is_set():
            try:
                slots.beat(self.worker)
            except redis.RedisError as err:  # Redis away: the worker stops counting as room meanwhile
                log.warning("pose worker %s could not beat (%s)", self.worker, err)
            self._stop.wait(slots.worker_ttl_s / 3)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        try:
            self._slots().leave(self.worker)
        except redis.RedisError as err:
            log.warning("pose worker %s could not leave the set (%s); its beat expires", self.worker, err)

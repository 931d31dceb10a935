"""The job reaper: jobs of dead workers and lost tasks are sent again, so the service recovers by itself.

Celery's Redis transport gives a task taken by a worker that died back only after the visibility
timeout (``FITE_VISIBILITY_TIMEOUT_S``, 8.5 h by default: it must outlast the longest job), and a
task can be lost outright (the API died between the row's commit and the send; a Redis error when a
waiting job's task was sent again). The job rows say what should be happening, so a periodic scan of
them repairs both:

- a ``running`` job whose heartbeat is older than ``FITE_LEASE_TIMEOUT_S`` lost its worker: the row
  goes back to ``queued`` (its log tail says why) and its task is sent again; the next worker claims
  it with the next attempt number and resumes from the training loop's checkpoint in the job's
  scratch folder. A job whose worker died :data:`MAX_ATTEMPTS` times fails, saying so;
- a ``queued`` job untouched for ``FITE_REAP_QUEUED_GRACE_S`` (a worker's claim, or a tenant-limit
  wait, touches the row at every delivery) whose task is not waiting in a Redis queue list is sent
  again.

Every API process and every worker starts a :class:`Reaper` thread (``FITE_REAPER``); the one that
holds a Redis lock (a key with a TTL of two intervals, renewed at each scan) scans every
``FITE_REAP_INTERVAL_S``; when it dies another takes the lock over once the TTL runs out. The lock
only saves work: each change is one conditional ``UPDATE`` (state, attempt and heartbeat as read),
so two scans at once, or a scan racing a worker's claim, change a row once. A delivery of a job
that is already running under a live worker, or finished, is ignored by the worker
(worker/runner.py), so a task sent twice does no harm.

Each reap is logged (a warning naming the job, the silent worker and the lease) and counted in Redis
(``fite_jobs_reaped_total{kind,reason}`` and ``fite_reaper_last_scan_timestamp_seconds`` in
/metrics, whichever process scraped).
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import socket
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import TYPE_CHECKING

from sqlalchemy import and_, func, or_, select, update

from api.core.db.models import Job, JobKind, JobState, utcnow
from api.core.queue import QUEUES

if TYPE_CHECKING:
    import redis

    from api.core.services import Services

log = logging.getLogger(__name__)

MAX_ATTEMPTS = 3  # deliveries of a job before a dead worker fails it for good
LOCK_KEY = "fite:reaper:lock"
STATS_KEY = "fite:reaper:reaped"  # hash "kind:reason" -> count
LAST_SCAN_KEY = "fite:reaper:last_scan"  # unix time of the last finished scan
KOMBU_PRIORITY_STEPS = (0, 3, 6, 9)  # kombu's Redis transport: one list per queue and priority step
KOMBU_PRIORITY_SEP = "\x06\x16"
REASONS = ("lease", "lost", "abandoned")

# take the lock when it is free, renew it when it is ours: 1 when held after the call
_HOLD = """
if redis.call('get', KEYS[1]) == ARGV[1] then
  return redis.call('pexpire', KEYS[1], ARGV[2])
end
if redis.call('set', KEYS[1], ARGV[1], 'NX', 'PX', ARGV[2]) then return 1 end
return 0
"""
_RELEASE = """
if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) end
return 0
"""


@dataclass(frozen=True)
class Reaped:
    """One job the reaper acted on: ``lease`` (its worker went silent; sent again), ``lost`` (queued,
    its task gone; sent again) or ``abandoned`` (its worker died :data:`MAX_ATTEMPTS` times; failed)."""

    job_id: str
    kind: str
    reason: str
    detail: str


def queue_keys(queue: str) -> list[str]:
    """The Redis lists of a Celery queue under kombu's Redis transport (one per priority step)."""
    return [queue if p == 0 else f"{queue}{KOMBU_PRIORITY_SEP}{p}" for p in KOMBU_PRIORITY_STEPS]


def pending_task_ids(client: redis.Redis) -> set[str]:
    """Ids of the tasks waiting in the queue lists (sent, not yet taken by a worker)."""
    ids: set[str] = set()
    for queue in QUEUES:
        for key in queue_keys(queue):
            for raw in client.lrange(key, 0, -1):
                try:
                    task_id = json.loads(raw)["headers"]["id"]
                except (ValueError, KeyError, TypeError):  # not a Celery message: not ours to judge
                    continue
                if isinstance(task_id, str):
                    ids.add(task_id)
    return ids


def _aware(dt: datetime | None) -> datetime | None:
    from datetime import UTC

    return dt if dt is None or dt.tzinfo else dt.replace(tzinfo=UTC)


def _silent_for(beat: datetime | None, now: datetime) -> float:
    beat = _aware(beat)
    return (now - beat).total_seconds() if beat is not None else float("inf")


def _tail_plus(line: str):  # noqa: ANN202 (an SQL expression)
    return func.coalesce(Job.log_tail, "") + ("\n" + line)


def scan(services: Services, now: datetime | None = None) -> list[Reaped]:
    """One pass over the job rows (see the module's doc); what it did, each logged and counted."""
    settings = services.settings
    now = now or utcnow()
    lease_cut = now - timedelta(seconds=settings.lease_timeout_s)
    grace_cut = now - timedelta(seconds=settings.reap_queued_grace_s)
    client = services.redis
    pending = pending_task_ids(client)  # a Redis error stops the pass here: nothing half-done
    with services.db.session() as s:
        silent = s.execute(
            select(Job.id, Job.kind, Job.attempts, Job.worker, Job.heartbeat_at).where(
                Job.state == JobState.RUNNING.value, Job.heartbeat_at < lease_cut
            )
        ).all()
        touched = func.coalesce(Job.heartbeat_at, Job.created_at)
        queued = s.execute(
            select(Job.id, Job.kind, touched).where(
                Job.state == JobState.QUEUED.value, Job.cancel_requested.is_(False), touched < grace_cut
            )
        ).all()
    done: list[Reaped] = []
    for job_id, kind, attempts, worker, beat in silent:
        if job_id not in pending:
            done += _reap_running(services, job_id, JobKind(kind), attempts, worker, _silent_for(beat, now), lease_cut)
    for job_id, kind, _touched in queued:
        if job_id not in pending:
            done += _reap_queued(services, job_id, JobKind(kind), grace_cut)
    _count(client, done)
    return done


def _reap_running(
    services: Services, job_id: str, kind: JobKind, attempts: int, worker: str | None, silent_s: float, cut: datetime
) -> list[Reaped]:
    lease = services.settings.lease_timeout_s
    as_read = and_(
        Job.id == job_id, Job.state == JobState.RUNNING.value, Job.attempts == attempts, Job.heartbeat_at < cut
    )
    now = utcnow()
    why = f"worker {worker} went silent (no heartbeat for {silent_s:.0f} s, lease {lease:g} s)"
    if attempts >= MAX_ATTEMPTS:
        values = {
            "state": JobState.FAILED.value,
            "finished_at": now,
            "error_what": "the job was abandoned",
            "error_why": f"its worker died {attempts} times while running it",
            "log_tail": _tail_plus(f"{why}; the job failed after {attempts} attempts"),
        }
        if _update(services, as_read, values):
            log.warning("reaper: job %s (%s) failed: %s, attempt %d of %d", job_id, kind, why, attempts, MAX_ATTEMPTS)
            services.webhooks.submit(job_id)  # its terminal state, as a worker's end would send it
            return [Reaped(job_id, kind.value, "abandoned", why)]
        return []
    values = {
        "state": JobState.QUEUED.value,
        "heartbeat_at": now,
        "message": f"re-queued: {why}",
        "log_tail": _tail_plus(f"{why}; re-queued (attempt {attempts} of {MAX_ATTEMPTS} ended)"),
    }
    if not _update(services, as_read, values):
        return []  # a worker took it over, or another scan did this, meanwhile
    log.warning("reaper: job %s (%s) re-queued: %s, after attempt %d", job_id, kind, why, attempts)
    _send(services, job_id, kind)
    return [Reaped(job_id, kind.value, "lease", why)]


def _reap_queued(services: Services, job_id: str, kind: JobKind, cut: datetime) -> list[Reaped]:
    grace = services.settings.reap_queued_grace_s
    as_read = and_(
        Job.id == job_id,
        Job.state == JobState.QUEUED.value,
        Job.cancel_requested.is_(False),
        or_(Job.heartbeat_at < cut, and_(Job.heartbeat_at.is_(None), Job.created_at < cut)),
    )
    why = f"queued for over {grace:g} s with no task waiting in Redis"
    if not _update(services, as_read, {"heartbeat_at": utcnow(), "log_tail": _tail_plus(f"{why}: sent again")}):
        return []
    log.warning("reaper: job %s (%s) sent again: %s", job_id, kind, why)
    _send(services, job_id, kind)
    return [Reaped(job_id, kind.value, "lost", why)]


def _update(services: Services, where, values: dict) -> bool:  # noqa: ANN001 (an SQL expression)
    with services.db.transaction() as s:
        stmt = update(Job).where(where).values(**values).execution_options(synchronize_session=False)
        return s.execute(stmt).rowcount == 1


def _send(services: Services, job_id: str, kind: JobKind) -> None:
    try:
        services.send(kind.task_name, [job_id], kind.queue, task_id=job_id)
    except Exception as err:  # the row is queued and touched: the next scan after the grace period tries again
        log.warning("reaper: job %s could not be sent (%s: %s); tried again later", job_id, type(err).__name__, err)


def _count(client: redis.Redis, done: list[Reaped]) -> None:
    try:
        with client.pipeline(transaction=False) as pipe:
            for r in done:
                pipe.hincrby(STATS_KEY, f"{r.kind}:{r.reason}", 1)
            pipe.set(LAST_SCAN_KEY, f"{time.time():.3f}")
            pipe.execute()
    except Exception as err:  # the counters are a courtesy
        log.info("reaper: counters not written: %s", err)


def reaper_stats(client: redis.Redis) -> tuple[dict[tuple[str, str], int], float | None]:
    """(reaps by (kind, reason), unix time of the last scan or ``None``), as the reapers counted them."""
    raw = client.hgetall(STATS_KEY)
    counts: dict[tuple[str, str], int] = {}
    for key, value in raw.items():
        kind, _, reason = (key.decode() if isinstance(key, bytes) else str(key)).partition(":")
        counts[(kind, reason)] = int(value)
    last = client.get(LAST_SCAN_KEY)
    return counts, float(last) if last is not None else None


class Reaper:
    """The scan every ``reap_interval_s`` in a daemon thread, while this process holds the Redis lock."""

    def __init__(self, services: Services, role: str) -> None:
        self.services = services
        self.role = role
        self.holder = f"{role}@{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(4)}"
        self.interval_s = services.settings.reap_interval_s
        self.scans = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fite-reaper", daemon=True)
        self._held = False

    def start(self) -> Reaper:
        self._thread.start()
        log.info("reaper started in %s (scan every %g s while it holds the lock)", self.holder, self.interval_s)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        if self._held:
            try:
                self.services.redis.eval(_RELEASE, 1, LOCK_KEY, self.holder)
            except Exception as err:  # its TTL frees it anyway
                log.info("reaper: lock not released: %s", err)

    def hold(self) -> bool:
        """Take or renew the lock (TTL: two intervals); whether this process holds it now."""
        ttl_ms = max(int(2 * self.interval_s * 1000), 1000)
        held = bool(self.services.redis.eval(_HOLD, 1, LOCK_KEY, self.holder, ttl_ms))
        if held != self._held:
            log.info("reaper: %s %s the lock", self.holder, "holds" if held else "lost")
        self._held = held
        return held

    def _run(self) -> None:
        wait = 0.0
        while not self._stop.wait(wait):
            wait = self.interval_s
            try:
                if self.hold():
                    scan(self.services)
                    self.scans += 1
            except Exception as err:  # Redis or the database down: the next tick tries again
                log.warning("reaper: scan failed: %s: %s", type(err).__name__, err)


def start_reaper(services: Services, role: str) -> Reaper | None:
    """A started :class:`Reaper` when the settings want one (``FITE_REAPER``), else ``None``."""
    if not services.settings.reaper:
        return None
    return Reaper(services, role).start()

"""What a request handler needs, built once per process: settings, database, store, queue."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import redis
from celery import Celery

from api.core.authcache import TenantCache
from api.core.db.session import Database
from api.core.errors import BrokerUnavailableError
from api.core.pose_slots import PoseSlots
from api.core.queue import make_celery
from api.core.settings import Settings
from api.core.storage import ArtefactStore, open_store
from api.core.streams import StreamPlaces
from api.core.webhooks import WebhookSender, mark_dropped, notify_job

log = logging.getLogger(__name__)


def redis_client(url: str, timeout: float) -> redis.Redis:
    """A redis-py client for a broker URL (``redis+socket://PATH`` is Celery's name for a unix socket)."""
    if url.startswith("redis+socket://"):
        return redis.Redis(
            unix_socket_path=url.removeprefix("redis+socket://"), socket_timeout=timeout, socket_connect_timeout=timeout
        )
    return redis.Redis.from_url(url, socket_timeout=timeout, socket_connect_timeout=timeout)


@dataclass
class Services:
    settings: Settings
    db: Database
    store: ArtefactStore
    _celery: Celery | None = field(default=None, repr=False)

    @classmethod
    def from_settings(cls, settings: Settings) -> Services:
        return cls(settings, Database(settings.sqlalchemy_url), open_store(settings))

    @property
    def celery(self) -> Celery:
        if self._celery is None:
            self._celery = make_celery(self.settings)
        return self._celery

    @cached_property
    def _redis(self) -> redis.Redis:
        return redis_client(self.settings.require_redis(), self.settings.broker_timeout_s)

    @property
    def redis(self) -> redis.Redis:
        """A plain Redis client of the broker (short timeouts): queue lengths, the reaper's lock and counters."""
        return self._redis

    def ping_broker(self) -> None:
        """Raise when the broker cannot be reached within the broker timeout."""
        self._redis.ping()

    def require_broker(self) -> None:
        """:class:`BrokerUnavailableError` (503 with Retry-After) when the broker is down; nothing has been
        stored yet when this is called."""
        try:
            self.ping_broker()
        except Exception as err:  # redis raises ConnectionError, TimeoutError, OSError, ...
            log.warning("broker unreachable: %s", err)
            raise BrokerUnavailableError(err) from None

    def queue_depths(self) -> dict[str, int]:
        from api.core.queue import QUEUES

        return {q: int(self._redis.llen(q)) for q in QUEUES}

    @cached_property
    def pose_slots(self) -> PoseSlots:
        """Admission of posing requests by the pose workers' room (counted in Redis: api/core/pose_slots.py)."""
        return PoseSlots(self._redis, self.settings.pose_slots_per_worker, self.settings.pose_worker_ttl_s)

    @cached_property
    def webhooks(self) -> WebhookSender:
        """This process's background webhook sender (a bounded queue, one thread: api/core/webhooks.py)."""
        return WebhookSender(
            lambda job_id: notify_job(self, job_id),
            self.settings.webhook_queue_size,
            on_drop=lambda job_id: mark_dropped(self, job_id),
        )

    @cached_property
    def tenants(self) -> TenantCache:
        """This process's key cache: the tenants of recently checked API keys (api/core/authcache.py)."""
        return TenantCache()

    @cached_property
    def streams(self) -> StreamPlaces:
        """The per-tenant places of job event streams (counted in Redis across the API processes:
        api/core/streams.py)."""
        client = (lambda: self._redis) if self.settings.redis_url else None
        return StreamPlaces(client, self.settings.tenant_max_streams, self.settings.stream_recheck_s)

    def send(self, task: str, args: list[Any], queue: str, task_id: str | None = None) -> None:
        self.celery.send_task(task, args=args, queue=queue, task_id=task_id)

    def close(self) -> None:
        self.db.dispose()

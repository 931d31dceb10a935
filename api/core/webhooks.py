"""Webhooks: a job's JSON POSTed to its ``webhook_url`` on the terminal state, signed.

The header ``X-Fite-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256 of "<t>.<body>">`` lets the
receiver check that the call comes from this service and is fresh. The key is the job's tenant's
own webhook secret (shown by ``fite tenants create`` and ``fite tenants rotate-webhook-secret``);
the tenant ``local`` of open mode, which has none, signs with FITE_WEBHOOK_SECRET.

Egress rules (api/core/egress.py): the URL is checked when the job is made (:func:`require_webhook_url`,
422) and again when it is sent, against the address then resolved, which the connection is pinned
to. Each attempt is cut at FITE_WEBHOOK_TIMEOUT_S of wall-clock time and FITE_WEBHOOK_MAX_RESPONSE_KB
of answer. Calls leave the job's path: :class:`WebhookSender` is a bounded queue served by one
background thread per process (the worker's, and the API's for a cancelled queued job). The job row's
``webhook_status`` says ``delivered`` or ``failed``, never the network's error (which stays in the
operator's log): a tenant cannot use it to probe ports.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import httpx
from sqlalchemy.orm import Session

from api.core.db.models import Job, Tenant
from api.core.db.session import Database
from api.core.egress import EgressPolicy, EgressRefused, Resolver, check_url, pinned_client, system_resolver
from api.core.errors import InvalidRequestError
from api.core.job_view import job_out
from api.core.settings import Settings


class Services(Protocol):
    """What sending a job's webhook needs of :class:`api.core.services.Services` (named here, not imported:
    the services hold the process's sender)."""

    settings: Settings
    db: Database


log = logging.getLogger(__name__)

SIGNATURE_HEADER = "X-Fite-Signature"
ATTEMPTS = 3
DELIVERED = "delivered"
FAILED = "failed"


DEFAULT_SECRET = "change-me"


def warn_default_secret(settings: Settings) -> bool:
    """Log a warning (at start-up) when the local tenant's webhooks would be signed with the default
    secret, which every receiver can know; whether it did."""
    if settings.webhook_secret != DEFAULT_SECRET:
        return False
    log.warning(
        "FITE_WEBHOOK_SECRET is the default %r: the webhooks of the tenant 'local' are signed with a key "
        "anyone can know; set FITE_WEBHOOK_SECRET to a secret of your own",
        DEFAULT_SECRET,
    )
    return True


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


def policy(settings: Settings) -> EgressPolicy:
    return EgressPolicy(frozenset(settings.webhook_allow_hosts), settings.webhook_allow_private)


def require_webhook_url(url: str | None, settings: Settings, resolver: Resolver = system_resolver) -> str | None:
    """``url`` when webhooks may call it (``None`` stays ``None``), else a 422 naming the address class."""
    if url is None:
        return None
    try:
        check_url(url, policy(settings), resolver)
    except EgressRefused as err:
        raise InvalidRequestError(err.problem, err.accepted, field="webhook_url") from None
    return url


def _attempt(url: str, body: bytes, secret: str, settings: Settings, resolver: Resolver) -> str:
    """One POST; ``""`` when delivered, else why not (for the operator's log)."""
    try:
        target = check_url(url, policy(settings), resolver)
    except EgressRefused as err:
        raise _Refused(err.problem) from None
    deadline = time.monotonic() + settings.webhook_timeout_s
    cap = int(settings.webhook_max_response_kb * 1024)
    headers = {
        "Content-Type": "application/json",
        "Accept-Encoding": "identity",
        SIGNATURE_HEADER: sign(secret, body, int(time.time())),
    }
    try:
        with (
            pinned_client(target, deadline) as client,
            client.stream("POST", target.url, content=body, headers=headers) as r,
        ):
            got = 0
            for chunk in r.iter_raw():
                got += len(chunk)
                if got > cap:
                    return f"HTTP {r.status_code}, answer over {cap} bytes (cut)"
                if time.monotonic() > deadline:
                    return f"HTTP {r.status_code}, answer still coming at the deadline"
            return "" if 200 <= r.status_code < 300 else f"HTTP {r.status_code}"
    except httpx.HTTPError as err:
        return f"{type(err).__name__}: {err}"


class _Refused(Exception):
    """The URL was refused at send time (no retry)."""


def deliver(
    url: str, payload: dict[str, Any], secret: str, settings: Settings, resolver: Resolver = system_resolver
) -> str:
    """POST ``payload`` (up to 3 attempts, each checked and pinned again, each cut at its deadline).
    Returns :data:`DELIVERED` or :data:`FAILED` for the job row (the reason goes to the log); never raises."""
    body = json.dumps(payload, separators=(",", ":"), default=str).encode()
    last = ""
    for attempt in range(ATTEMPTS):
        try:
            last = _attempt(url, body, secret, settings, resolver)
        except _Refused as err:
            log.warning("webhook %s refused at send time: %s", url, err)
            return FAILED
        if not last:
            return DELIVERED
        if attempt + 1 < ATTEMPTS:
            time.sleep(0.5 * 2**attempt)
    log.warning("webhook %s failed after %d attempts: %s", url, ATTEMPTS, last)
    return FAILED


def notify_job(services: Services, job_id: str, resolver: Resolver = system_resolver) -> None:
    """Send the job's webhook (when it has one) and record the outcome on its row."""
    with services.db.transaction() as s:
        job = s.get(Job, job_id)
        if job is None or not job.webhook_url:
            return
        payload = job_out(job).model_dump(mode="json")
        url = job.webhook_url
        secret = tenant_secret(s, job.tenant_id, services.settings)
    status = deliver(url, payload, secret, services.settings, resolver)
    with services.db.transaction() as s:
        job = s.get(Job, job_id)
        if job is not None:
            job.webhook_status = status


class WebhookSender:
    """A bounded queue of job ids whose webhooks one background thread sends (started on first use).

    A full queue drops the new call (logged, and the row says ``failed``): a flood of slow receivers
    costs at most ``size`` waiting calls, never a job's or a request's time."""

    def __init__(self, send: Callable[[str], None], size: int, on_drop: Callable[[str], None] | None = None) -> None:
        self._send = send
        self._on_drop = on_drop
        self._queue: queue.Queue[str] = queue.Queue(maxsize=size)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def submit(self, job_id: str) -> bool:
        """Queue the job's webhook; ``False`` (logged) when the queue is full."""
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="fite-webhooks", daemon=True)
                self._thread.start()
        try:
            self._queue.put_nowait(job_id)
        except queue.Full:
            log.warning("webhook of job %s dropped: %d webhooks are waiting", job_id, self._queue.maxsize)
            if self._on_drop is not None:
                try:
                    self._on_drop(job_id)
                except Exception as err:  # the drop is logged either way
                    log.warning("could not mark the dropped webhook of job %s: %s", job_id, err)
            return False
        return True

    def join(self, timeout_s: float) -> bool:
        """Wait until every queued webhook was sent (at most ``timeout_s``); whether they all were."""
        deadline = time.monotonic() + timeout_s
        with self._queue.all_tasks_done:
            while self._queue.unfinished_tasks:
                left = deadline - time.monotonic()
                if left <= 0 or not self._queue.all_tasks_done.wait(left):
                    return not self._queue.unfinished_tasks
        return True

    def _run(self) -> None:
        while True:
            job_id = self._queue.get()
            try:
                self._send(job_id)
            except Exception:  # a bug or a database error: logged, the thread goes on
                log.exception("webhook of job %s not sent", job_id)
            finally:
                self._queue.task_done()


def mark_dropped(services: Services, job_id: str) -> None:
    with services.db.transaction() as s:
        job = s.get(Job, job_id)
        if job is not None:
            job.webhook_status = FAILED

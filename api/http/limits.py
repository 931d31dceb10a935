"""Request limits: the size of a body that is not an upload, and a request rate per client.

One pure ASGI middleware (:class:`LimitsMiddleware`, installed by :func:`install_limits`):

- **Body size** (``FITE_JSON_LIMIT_KB``, default 256 KiB): every request that is not an upload
  (uploads are the operations whose body is ``multipart/form-data``; they keep
  ``FITE_UPLOAD_LIMIT_MB``, enforced while they stream, :mod:`api.http.uploads`) is refused 413 when its
  Content-Length is over the limit, before any of the body is read; a body sent without a length
  (chunked) is counted while it is read and refused 413 as soon as it passes the limit.
- **Rate** (``FITE_RATE_LIMIT_PER_MIN``, default 1200; 0 turns it off): a fixed one-minute window
  per client, counted in Redis (``INCR`` + ``EXPIRE`` of ``fite:rate:CLIENT:MINUTE``), so that the
  API processes (``fite serve`` runs two) share one count. The client is its API key when it sends
  one (``Authorization: Bearer KEY``; the key's sha256, never the key, names the counter), else its
  IP. A key's requests also count towards their IP's counter, whose limit is
  :data:`IP_FACTOR` times larger, so that made-up keys cannot escape the limit. Over the limit:
  429 problem+json with ``Retry-After`` (seconds to the next window). ``/healthz`` and ``/readyz``
  are never limited.
- **Redis down**: the rate limit fails open (requests are served, unlimited) and says so in the
  log, at most once every :data:`LOG_EVERY_S`; Redis is not asked again for :data:`RETRY_AFTER_DOWN_S`,
  so that requests do not each wait for a connect timeout. ``/readyz`` reports the broker down
  meanwhile, and job creation answers 503, so the outage is visible.

- **NUL characters** (U+0000): a URL holding ``%00`` and a JSON body with a ``\u0000`` escape in a
  string answer 422 at the door: no text field, id or name may hold one (PostgreSQL cannot store
  it in text; SQLite would, so both refuse it alike). Multipart text fields are held to the same
  rule by :mod:`api.http.uploads`.

Every refusal is ``application/problem+json`` (:func:`api.http.errors.problem_response`); the OpenAPI
description gains these answers (:func:`document_limits`): 429 on every limited operation, 400
and 413 on every operation with a body.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import math
import re
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from fastapi import FastAPI
from fastapi import HTTPException as FastAPIHTTPException

from api.core.settings import Settings
from api.http.errors import problem_response

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

EXEMPT_PATHS = frozenset({"/healthz", "/readyz"})
WINDOW_S = 60
IP_FACTOR = 10
LOG_EVERY_S = 30.0
RETRY_AFTER_DOWN_S = 5.0
KEY_PREFIX = "fite:rate:"
_MULTIPART = "multipart/form-data"


def clock() -> float:
    """Seconds since the epoch: the windows are wall-clock minutes, the same in every API process."""
    return time.time()


class BodyTooLarge(FastAPIHTTPException):
    """A body that passed the limit while it was read (a FastAPI HTTPException, so that FastAPI's
    body parsing lets it through to the one error handler instead of answering 400)."""

    def __init__(self, limit_bytes: int) -> None:
        super().__init__(413, f"the request body is over the limit of {limit_bytes} bytes")
        self.accepted = _body_accepted(limit_bytes)


NUL_ACCEPTED = "text without NUL characters (U+0000), which no text field, id or name may hold"
# a JSON escape of U+0000 that is not itself escaped (an even number of backslashes before it)
_JSON_NUL = re.compile(rb"(?<!\\)(?:\\\\)*\\u0000")
_NUL_TAIL = 64  # bytes of the previous chunk kept, so that an escape cut between chunks is seen


class NulInBody(FastAPIHTTPException):
    """A JSON body with a NUL character in a string (PostgreSQL cannot store one in text)."""

    def __init__(self) -> None:
        super().__init__(422, "the JSON body holds a NUL character (\\u0000) in a string")
        self.accepted = NUL_ACCEPTED


def _body_accepted(limit_bytes: int) -> str:
    return (
        f"a request body of at most {limit_bytes} bytes (FITE_JSON_LIMIT_KB); files go to the upload "
        "operations (multipart/form-data)"
    )


def client_id(scope: Scope) -> tuple[str, str | None]:
    """``("ip:ADDRESS", "key:SHA256")``: the request's IP counter and, when it sends a bearer key, its
    key counter (named by the key's sha256, the key itself is never stored)."""
    host = (scope.get("client") or ("unknown", 0))[0]
    key = None
    for name, value in scope.get("headers") or ():
        if name == b"authorization":
            scheme, _, token = value.decode("latin-1").strip().partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                key = "key:" + hashlib.sha256(token.strip().encode()).hexdigest()[:32]
            break
    return f"ip:{host}", key


def upload_route_patterns(app: FastAPI) -> list[tuple[re.Pattern[str], frozenset[str]]]:
    """Path patterns and methods of the upload operations: those whose request body the OpenAPI
    description gives as ``multipart/form-data`` (they stream through :mod:`api.http.uploads` under the
    upload limit)."""
    out = []
    for path, ops in app.openapi().get("paths", {}).items():
        methods = frozenset(
            m.upper()
            for m, op in ops.items()
            if isinstance(op, dict) and _MULTIPART in ((op.get("requestBody") or {}).get("content") or {})
        )
        if methods:
            pattern = "".join(
                "[^/]+" if part.startswith("{") else re.escape(part) for part in re.split(r"(\{[^}]+\})", path)
            )
            out.append((re.compile(f"^{pattern}$"), methods))
    return out


class RateCounter:
    """Fixed-window counters in Redis, one asyncio client per event loop; fails open when Redis is down."""

    def __init__(self, redis_url: str, timeout_s: float) -> None:
        self.redis_url = redis_url
        self.timeout_s = timeout_s
        self._clients: dict[int, Any] = {}
        self._down_until = 0.0
        self._last_log = -math.inf

    def _client(self) -> Any:
        import redis.asyncio as aioredis

        loop = id(asyncio.get_running_loop())
        client = self._clients.get(loop)
        if client is None:
            opts = {"socket_timeout": self.timeout_s, "socket_connect_timeout": self.timeout_s}
            if self.redis_url.startswith("redis+socket://"):
                client = aioredis.Redis(unix_socket_path=self.redis_url.removeprefix("redis+socket://"), **opts)
            else:
                client = aioredis.Redis.from_url(self.redis_url, **opts)
            self._clients = {loop: client}  # an earlier loop (a test client's) is gone
        return client

    async def hit(self, names: list[str], now: float) -> list[int] | None:
        """Count one request on each counter of this window; the counts, or ``None`` when Redis is down."""
        if now < self._down_until:
            return None
        window = int(now // WINDOW_S)
        try:
            pipe = self._client().pipeline(transaction=False)
            for name in names:
                key = f"{KEY_PREFIX}{name}:{window}"
                pipe.incr(key)
                pipe.expire(key, 2 * WINDOW_S)
            replies = await pipe.execute()
        except Exception as err:  # redis raises ConnectionError, TimeoutError, OSError, ...
            self._down_until = now + RETRY_AFTER_DOWN_S
            if now - self._last_log >= LOG_EVERY_S:
                self._last_log = now
                log.warning("rate limit off: Redis is unreachable (%s: %s); requests pass", type(err).__name__, err)
            return None
        return [int(r) for r in replies[0::2]]


class LimitsMiddleware:
    """The body-size and rate limits in front of the app (see the module's documentation)."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        settings: Settings,
        uploads: Callable[[], list[tuple[re.Pattern[str], frozenset[str]]]],
    ) -> None:
        self.app = app
        self.json_limit = settings.json_limit_bytes
        self.rate_limit = settings.rate_limit_per_min
        self.counter = (
            RateCounter(settings.redis_url, settings.broker_timeout_s)
            if self.rate_limit and settings.redis_url
            else None
        )
        self._uploads = uploads
        self._upload_patterns: list[tuple[re.Pattern[str], frozenset[str]]] | None = None

    def _is_upload(self, path: str, method: str) -> bool:
        if self._upload_patterns is None:
            self._upload_patterns = self._uploads()
        return any(method in methods and pattern.match(path) for pattern, methods in self._upload_patterns)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in EXEMPT_PATHS:
            await self.app(scope, receive, send)
            return
        path = scope["path"]
        if self.counter is not None:
            refusal = await self._rate(scope)
            if refusal is not None:
                await refusal(scope, receive, send)
                return
        if self._is_upload(path, scope["method"]):
            await self.app(scope, receive, send)
            return
        if _url_has_nul(scope):
            response = problem_response(422, "the URL holds a NUL character (%00)", NUL_ACCEPTED, instance=path)
            await response(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.json_limit:
            response = problem_response(
                413,
                f"the request body of {declared} bytes is over the limit of {self.json_limit} bytes",
                _body_accepted(self.json_limit),
                instance=path,
            )
            await response(scope, receive, send)
            return
        await self.app(scope, _counting(receive, self.json_limit), send)

    async def _rate(self, scope: Scope) -> Any:
        assert self.counter is not None
        ip, key = client_id(scope)
        names, limits = [ip], [self.rate_limit]
        if key is not None:
            names, limits = [key, ip], [self.rate_limit, self.rate_limit * IP_FACTOR]
        now = clock()
        counts = await self.counter.hit(names, now)
        if counts is None:
            return None
        for name, count, limit in zip(names, counts, limits, strict=True):
            if count > limit:
                retry = max(1, math.ceil(WINDOW_S - now % WINDOW_S))
                who = "this API key" if name.startswith("key:") else "this address"
                return problem_response(
                    429,
                    f"more than {limit} requests in a minute from {who}",
                    f"at most {limit} requests per minute (FITE_RATE_LIMIT_PER_MIN); retry after {retry} s",
                    headers={"Retry-After": str(retry)},
                    instance=scope["path"],
                )
        return None


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers") or ():
        if name == b"content-length":
            text = value.decode("latin-1").strip()
            return int(text) if text.isdigit() else None
    return None


def _url_has_nul(scope: Scope) -> bool:
    raw = (scope.get("raw_path") or b"") + b"?" + (scope.get("query_string") or b"")
    return "\x00" in scope["path"] or b"%00" in raw or b"\x00" in raw


def _counting(receive: Receive, limit: int) -> Receive:
    """``receive`` that refuses a body over ``limit`` bytes (413) or holding an escaped NUL (422)."""
    seen = 0
    tail = b""

    async def wrapped() -> Message:
        nonlocal seen, tail
        message = await receive()
        if message["type"] == "http.request":
            chunk = message.get("body", b"")
            seen += len(chunk)
            if seen > limit:
                raise BodyTooLarge(limit)
            if _JSON_NUL.search(tail + chunk):
                raise NulInBody()
            tail = (tail + chunk)[-_NUL_TAIL:]
        return message

    return wrapped


def _problem_ref(description: str) -> dict[str, Any]:
    return {
        "description": description,
        "content": {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}},
    }


def document_limits(schema: dict[str, Any]) -> dict[str, Any]:
    """Add the limits' answers to an OpenAPI description (in place; idempotent): 429 with Retry-After on
    every limited operation, 400 (a body that cannot be parsed) and 413 on every operation with a body."""
    for path, ops in schema.get("paths", {}).items():
        for op in ops.values():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            responses = op["responses"]
            if "requestBody" in op:
                responses.setdefault("400", _problem_ref("Malformed request (a body that cannot be parsed)"))
                responses.setdefault("413", _problem_ref("Request body larger than the limit"))
            if path not in EXEMPT_PATHS:
                too_many = _problem_ref("Too many requests from this client (FITE_RATE_LIMIT_PER_MIN)")
                too_many["headers"] = {
                    "Retry-After": {"description": "seconds until the next window", "schema": {"type": "integer"}}
                }
                responses.setdefault("429", too_many)
    return schema


def install_limits(app: FastAPI, settings: Settings) -> None:
    """The limits middleware on ``app`` and their answers in its OpenAPI description (call after the
    routers are included)."""
    app.add_middleware(LimitsMiddleware, settings=settings, uploads=lambda: upload_route_patterns(app))
    base = app.openapi

    def openapi() -> dict[str, Any]:
        return document_limits(base())

    app.openapi = openapi  # type: ignore[method-assign]


__all__ = [
    "EXEMPT_PATHS",
    "BodyTooLarge",
    "LimitsMiddleware",
    "RateCounter",
    "client_id",
    "document_limits",
    "install_limits",
    "upload_route_patterns",
]

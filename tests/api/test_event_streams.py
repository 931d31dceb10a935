"""Bounded job event streams: at most FITE_TENANT_MAX_STREAMS open per tenant (counted in Redis, the
next one 429 with the numbers), a revoked key ends an open stream within seconds, a stream ends after
FITE_STREAM_MAX_S, the places of a crashed process run out, and a Redis outage still bounds streams
per process.

Streams that stay open need a real server: uvicorn in a thread of the test, on loopback, over a
socket bound to port 0 (TestClient gives a response only once the app has finished it)."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

import httpx
import pytest
import redis
import uvicorn
from fastapi.testclient import TestClient

from api.core import streams
from api.core.auth import create_key, create_tenant, revoke_key
from api.core.services import Services
from api.core.streams import KEY_PREFIX, StreamPlaces, StreamsFull
from api.http.app import create_app
from tests.api.test_routes_jobs import add_job, sse_events

WAIT_S = 10.0  # the bound of every wait below


@contextmanager
def live_server(services: Services) -> Iterator[str]:
    """The app on ``services``, served by uvicorn in a thread on 127.0.0.1 (a port the kernel chose)."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(services=services), log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + WAIT_S
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(WAIT_S)
        sock.close()


def key_of(services: Services, tenant: str) -> str:
    with services.db.session() as s:
        return create_key(s, tenant).key


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def next_event(lines: Iterator[str]) -> tuple[str, dict]:
    """The next event (name, data) of a stream (comments and the retry field skipped)."""
    block: list[str] = []
    for line in lines:
        if line:
            block.append(line)
            continue
        events = sse_events("\n".join(block))
        block = []
        if events:
            return events[0]
    raise AssertionError(f"the stream ended before an event ({block})")


class OpenStream:
    """A stream held open: its response and its line iterator (the first event read already)."""

    def __init__(self, stack: ExitStack, client: httpx.Client, job_id: str, headers: dict[str, str]) -> None:
        self.response = stack.enter_context(client.stream("GET", f"/v1/jobs/{job_id}/events", headers=headers))
        self.status = self.response.status_code
        if self.status == 200:
            self.lines = self.response.iter_lines()
            self.first = next_event(self.lines)

    def close(self) -> None:
        self.response.close()


def open_places(redis_url: str, tenant_id: str) -> int:
    client = redis.Redis.from_url(redis_url)
    try:
        return int(client.zcard(KEY_PREFIX + tenant_id))
    finally:
        client.close()


def wait_until(predicate, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


# ---- the cap -----------------------------------------------------------------------------------


def test_a_tenant_holds_at_most_n_streams_and_others_are_unaffected(make_services, redis_url: str) -> None:
    services = make_services(auth_mode="keys", tenant_max_streams=2, stream_recheck_s=0.2)
    with services.db.session() as s:
        other = create_tenant(s, "other").tenant.id
    mine, theirs = add_job(services), add_job(services, tenant_id=other)
    key, other_key = key_of(services, "local"), key_of(services, "other")
    with live_server(services) as url, httpx.Client(base_url=url, timeout=WAIT_S) as c, ExitStack() as stack:
        held = [OpenStream(stack, c, mine, bearer(key)) for _ in range(2)]
        assert [h.status for h in held] == [200, 200]
        assert all(h.first[0] == "progress" and h.first[1]["state"] == "queued" for h in held)
        assert open_places(redis_url, "local") == 2

        refused = c.get(f"/v1/jobs/{mine}/events", headers=bearer(key))
        assert refused.status_code == 429 and refused.headers["content-type"] == "application/problem+json"
        body = refused.json()
        assert (body["open_streams"], body["max_streams"]) == (2, 2)
        assert "2 job event streams open" in body["detail"] and "FITE_TENANT_MAX_STREAMS" in body["accepted"]
        assert int(refused.headers["Retry-After"]) >= 1
        # another key of the same tenant shares its places
        assert c.get(f"/v1/jobs/{mine}/events", headers=bearer(key_of(services, "local"))).status_code == 429

        theirs_stream = OpenStream(stack, c, theirs, bearer(other_key))
        assert theirs_stream.status == 200 and theirs_stream.first[1]["id"] == theirs
        assert open_places(redis_url, other) == 1

        held[0].close()  # the client goes away: its place is given back
        wait_until(lambda: open_places(redis_url, "local") == 1, "the closed stream's place was not given back")
        again = OpenStream(stack, c, mine, bearer(key))
        assert again.status == 200 and again.first[1]["id"] == mine
        assert open_places(redis_url, "local") == 2
    assert services.streams.held_here("local") == 0 and services.streams.held_here(other) == 0
    assert open_places(redis_url, "local") == open_places(redis_url, other) == 0


def test_a_stream_that_ends_gives_its_place_back_in_open_mode(make_services, redis_url: str) -> None:
    """Open mode (the tenant ``local``, no key): a finished job's stream ends after its one event, and
    its place is free; the cap holds too (limit 1: a stream of another job while one is open is 429)."""
    services = make_services(tenant_max_streams=1)
    done = add_job(services, state="succeeded")
    with TestClient(create_app(services=services), raise_server_exceptions=False) as c:
        for _ in range(3):  # more than the limit, one after the other
            with c.stream("GET", f"/v1/jobs/{done}/events") as r:
                assert r.status_code == 200
                ((name, data),) = sse_events(r.read().decode())
            assert (name, data["state"]) == ("end", "succeeded")
    assert open_places(redis_url, "local") == 0 and services.streams.held_here("local") == 0
    waiting = add_job(services)
    with (
        live_server(services) as url,
        httpx.Client(base_url=url, timeout=WAIT_S) as c,
        ExitStack() as stack,
    ):
        held = OpenStream(stack, c, waiting, {})  # (held: a dropped line iterator closes the stream)
        assert held.status == 200
        refused = c.get(f"/v1/jobs/{done}/events")
        assert refused.status_code == 429 and refused.json()["max_streams"] == 1


# ---- revocation and the longest life ---------------------------------------------------------


@pytest.mark.postgresql  # the key look-up of each re-check sees the revocation committed by another session
def test_a_revoked_key_ends_an_open_stream_within_seconds(make_services, redis_url: str) -> None:
    services = make_services(auth_mode="keys", stream_recheck_s=0.2)
    job_id = add_job(services)
    with services.db.session() as s:
        made = create_key(s, "local")
    with live_server(services) as url, httpx.Client(base_url=url, timeout=WAIT_S) as c, ExitStack() as stack:
        stream = OpenStream(stack, c, job_id, bearer(made.key))
        assert stream.status == 200 and stream.first[0] == "progress"
        with services.db.session() as s:
            revoke_key(s, made.id)
        revoked = time.monotonic()
        name, data = next_event(stream.lines)
        took = time.monotonic() - revoked
        assert (name, data["reason"]) == ("closed", "unauthorized")
        assert f"the API key {made.id} was revoked" in data["detail"]
        # re-checked every 0.2 s; without the re-check the stream would wait out the client's WAIT_S
        # timeout. The bound leaves room for a loaded machine (no timing is measured here).
        assert took < 0.8 * WAIT_S, f"the stream went on {took:.1f} s after the key was revoked"
        assert list(stream.lines) == [], "the stream did not end after its closed event"
        wait_until(lambda: open_places(redis_url, "local") == 0, "the revoked stream kept its place")
        assert c.get(f"/v1/jobs/{job_id}/events", headers=bearer(made.key)).status_code == 401


def test_a_stream_ends_after_its_longest_life(make_services, redis_url: str) -> None:
    services = make_services(auth_mode="keys", stream_max_s=1.0, stream_recheck_s=0.2)
    job_id = add_job(services)
    key = key_of(services, "local")
    with live_server(services) as url, httpx.Client(base_url=url, timeout=WAIT_S) as c, ExitStack() as stack:
        opened = time.monotonic()
        stream = OpenStream(stack, c, job_id, bearer(key))
        assert stream.status == 200 and stream.first[1]["state"] == "queued"
        name, data = next_event(stream.lines)
        lived = time.monotonic() - opened
        assert (name, data["reason"]) == ("closed", "max_duration") and "FITE_STREAM_MAX_S" in data["detail"]
        assert 0.9 <= lived < 0.8 * WAIT_S, f"the stream lived {lived:.1f} s with a longest life of 1 s"
        assert list(stream.lines) == []
        wait_until(lambda: open_places(redis_url, "local") == 0, "the ended stream kept its place")
        # the client reconnects: the job is still followed
        again = OpenStream(stack, c, job_id, bearer(key))
        assert again.status == 200 and again.first[1]["state"] == "queued"


# ---- the places themselves --------------------------------------------------------------------


def test_places_of_a_crashed_process_run_out_and_renewed_ones_do_not(
    services: Services, redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Leases of 6 re-check intervals (here 1 s: 6 s) on an injected wall clock: places never given
    back (their process died) stop counting once their leases run out; a renewed place keeps counting."""
    now = [10_000.0]
    monkeypatch.setattr(streams, "clock", lambda: now[0])
    client = redis.Redis.from_url(redis_url)
    crashed = StreamPlaces(lambda: client, limit=2, recheck_s=1.0)
    assert crashed.lease_s == 6.0
    crashed.take("t1")
    kept = crashed.take("t1")
    with pytest.raises(StreamsFull) as full:
        crashed.take("t1")
    assert (full.value.open, full.value.limit, full.value.shared) == (2, 2, True)
    assert 0 < client.pttl(KEY_PREFIX + "t1") <= 6000, "the tenant's key expires with its leases"

    other = StreamPlaces(lambda: client, limit=2, recheck_s=1.0)  # another API process
    now[0] += 5.0
    crashed.renew(kept)
    now[0] += 1.5  # the first place's lease has run out, the renewed one's has not
    other.take("t1")
    with pytest.raises(StreamsFull):
        other.take("t1")
    now[0] += 5.0  # the renewed place was not renewed again: it runs out too
    other.take("t1")
    assert client.zcard(KEY_PREFIX + "t1") == 2
    client.close()


def test_with_redis_down_streams_are_bounded_per_process(make_services, caplog: pytest.LogCaptureFixture) -> None:
    """Redis unreachable (nothing listens on loopback port 1): the places are counted by the process,
    to the same limit; the 429 says so; a stream given back frees its place."""
    services = make_services(auth_mode="keys", redis_url="redis://127.0.0.1:1/0", tenant_max_streams=2)
    places = services.streams
    first, _ = places.take("local"), places.take("local")
    assert not first.shared and places.held_here("local") == 2
    with pytest.raises(StreamsFull) as full:
        places.take("local")
    assert (full.value.open, full.value.limit, full.value.shared) == (2, 2, False)
    assert any("event streams counted per process" in r.getMessage() for r in caplog.records)
    places.give_back(first)
    assert places.held_here("local") == 1
    places.take("local")
    job_id = add_job(services)
    with TestClient(create_app(services=services), raise_server_exceptions=False) as c:
        r = c.get(f"/v1/jobs/{job_id}/events", headers=bearer(key_of(services, "local")))
    assert r.status_code == 429 and "in this API process (Redis is unreachable)" in r.json()["detail"]
    assert json.loads(r.text)["open_streams"] == 2

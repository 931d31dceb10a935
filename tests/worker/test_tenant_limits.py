"""Per-tenant limits on concurrently running training jobs, enforced at the worker's claim: a job over
its tenant's limit stays ``queued`` with a message saying why, its task comes back with a countdown,
and it starts once a slot frees. Two workers claiming at once never both take the last slot (SQLite
and PostgreSQL). Plus what the API shows of a waiting job."""

from __future__ import annotations

import json
import threading
from datetime import timedelta
from http.server import BaseHTTPRequestHandler, HTTPServer

import pytest
import redis
from fastapi.testclient import TestClient

from api.core.auth import create_key, create_tenant
from api.core.db.models import Job, Tenant, utcnow
from api.core.queue import TRAIN_QUEUE
from api.http.app import create_app
from tests.api.routes_support import add_scan_rows
from worker import runner
from worker.runner import WAIT_RETRY_S, claim, run_job

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)


@pytest.fixture
def services(make_services):
    return make_services(tenant_max_training_jobs=2, lease_timeout_s=30)


def tenant(services, name: str, limit: int | None = None) -> str:
    with services.db.session() as s:
        return create_tenant(s, name, limit).tenant.id


def add_job(services, tenant_id: str, kind: str = "template", **fields) -> str:
    with services.db.transaction() as s:
        job = Job(tenant_id=tenant_id, kind=kind, target_id="out_x", params={}, **fields)
        s.add(job)
        s.flush()
        return job.id


def running(services, tenant_id: str, kind: str = "template", **fields) -> str:
    """A job running under a live worker (fresh heartbeat)."""
    return add_job(
        services, tenant_id, kind, state="running", worker="w:1", heartbeat_at=utcnow(), attempts=1, **fields
    )


def read(services, job_id: str) -> Job:
    with services.db.session() as s:
        return s.get(Job, job_id)


def queued_messages(redis_url: str, queue: str = TRAIN_QUEUE) -> list[dict]:
    r = redis.Redis.from_url(redis_url)
    try:
        return [json.loads(m)["headers"] for m in r.lrange(queue, 0, -1)]
    finally:
        r.close()


@BOTH_DATABASES
def test_a_job_over_the_limit_waits_queued_and_its_task_comes_back_later(services, redis_url) -> None:
    acme = tenant(services, "acme", limit=1)
    running(services, acme)
    job_id = add_job(services, acme)
    assert claim(services, job_id) is None
    row = read(services, job_id)
    assert row.state == "queued" and row.attempts == 0 and row.worker is None
    assert row.message == "waiting: 1 of 1 training jobs of this tenant are running"
    (msg,) = queued_messages(redis_url)
    assert (msg["id"], msg["task"], msg["argsrepr"]) == (job_id, "fite.template", repr([job_id]))
    assert msg["eta"] is not None  # sent with a countdown of WAIT_RETRY_S
    from datetime import datetime

    delay = (datetime.fromisoformat(msg["eta"]) - utcnow()).total_seconds()
    assert 0 < delay <= WAIT_RETRY_S


@BOTH_DATABASES
def test_the_job_starts_when_a_slot_frees(services, redis_url) -> None:
    acme = tenant(services, "acme", limit=1)
    first = running(services, acme)
    job_id = add_job(services, acme)
    assert claim(services, job_id) is None
    with services.db.transaction() as s:
        s.get(Job, first).state = "succeeded"
    job = claim(services, job_id)
    assert job is not None and job.state == "running" and job.attempts == 1
    assert read(services, job_id).message is None  # the waiting message goes


def test_the_settings_default_applies_without_a_tenant_limit_and_a_tenant_limit_overrides_it(services) -> None:
    plain, big = tenant(services, "plain"), tenant(services, "big", limit=3)
    for t in (plain, big):
        running(services, t)
        running(services, t)
    waiting = add_job(services, plain)
    assert claim(services, waiting) is None
    assert read(services, waiting).message == "waiting: 2 of 2 training jobs of this tenant are running"
    assert claim(services, add_job(services, big)) is not None  # its own limit is 3


def test_only_the_tenants_live_training_jobs_count(services) -> None:
    acme, other = tenant(services, "acme", limit=1), tenant(services, "other", limit=1)
    running(services, other)  # another tenant's
    running(services, acme, kind="animation")  # animations are not training jobs
    stale = utcnow() - timedelta(seconds=120)  # a silent worker's job (presumed dead) holds no slot
    add_job(services, acme, state="running", worker="dead:1", heartbeat_at=stale, attempts=1)
    assert claim(services, add_job(services, acme)) is not None
    # animations are never held back by the limit
    assert claim(services, add_job(services, acme, kind="animation")) is not None


def test_a_waiting_job_never_runs_its_body(services, redis_url) -> None:
    acme = tenant(services, "acme", limit=1)
    running(services, acme)
    job_id = add_job(services, acme)
    calls = []
    run_job(services, job_id, lambda ctx: calls.append(ctx) or {})
    assert calls == [] and read(services, job_id).state == "queued"
    assert [m["id"] for m in queued_messages(redis_url)] == [job_id]


def test_cancelling_a_waiting_job_ends_it(services) -> None:
    acme = tenant(services, "acme", limit=1)
    running(services, acme)
    job_id = add_job(services, acme)
    assert claim(services, job_id) is None
    with services.db.transaction() as s:
        s.get(Job, job_id).cancel_requested = True
    assert claim(services, job_id) is None
    assert read(services, job_id).state == "cancelled"


@BOTH_DATABASES
def test_two_workers_claiming_at_once_never_both_take_the_last_slot(services, monkeypatch) -> None:
    """Each claim pauses between counting the running jobs and marking its own running: without the
    tenant's row lock both would count none and both start."""
    acme = tenant(services, "acme", limit=1)
    jobs = [add_job(services, acme), add_job(services, acme)]
    count = runner.running_training_jobs
    counted = threading.Barrier(2, timeout=3)

    def slow_count(*args, **kwargs):
        n = count(*args, **kwargs)
        try:
            counted.wait()  # both claims inside the critical section at once: only possible without the lock
        except threading.BrokenBarrierError:
            pass  # the other claim waits on the lock: go on alone
        return n

    monkeypatch.setattr(runner, "running_training_jobs", slow_count)
    monkeypatch.setattr(runner, "send_later", lambda *a, **k: None)
    start = threading.Barrier(2)
    results: dict[str, object] = {}

    def work(job_id: str) -> None:
        start.wait()
        results[job_id] = claim(services, job_id)

    threads = [threading.Thread(target=work, args=(j,)) for j in jobs]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    assert len(results) == 2
    states = sorted(read(services, j).state for j in jobs)
    assert states == ["queued", "running"], states
    assert sum(r is not None for r in results.values()) == 1


@BOTH_DATABASES
def test_the_api_shows_a_waiting_job_as_queued_with_the_reason(make_services, redis_url) -> None:
    services = make_services(auth_mode="keys", tenant_max_training_jobs=1)
    with services.db.session() as s:
        create_tenant(s, "acme")
        key = create_key(s, "acme").key
    headers = {"Authorization": f"Bearer {key}"}
    with TestClient(create_app(services=services), raise_server_exceptions=False, headers=headers) as c:
        sub = c.post("/v1/subjects", json={"name": "a"}).json()
        outfit = c.post(f"/v1/subjects/{sub['id']}/outfits", json={"name": "skirt"}).json()
        add_scan_rows(services, outfit["id"], 2)
        first, second = (c.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={}).json() for _ in range(2))
        assert claim(services, first["id"]) is not None  # a worker takes the first
        assert claim(services, second["id"]) is None  # another worker finds the tenant's slot taken
        job = c.get(f"/v1/jobs/{second['id']}").json()
        assert job["state"] == "queued"
        assert job["progress"]["message"] == "waiting: 1 of 1 training jobs of this tenant are running"
        assert c.get(f"/v1/jobs/{first['id']}").json()["state"] == "running"


def test_the_worker_signs_a_tenants_webhook_with_the_tenants_secret(services, monkeypatch) -> None:
    """The webhook a worker sends on the terminal state: the job's tenant's secret, not FITE_WEBHOOK_SECRET;
    sent by the background sender, so the job's run does not wait for the receiver."""
    from api.core.webhooks import SIGNATURE_HEADER, verify

    acme = tenant(services, "acme")
    with services.db.session() as s:
        secret = s.get(Tenant, acme).webhook_secret
    monkeypatch.setattr(services.settings, "webhook_allow_private", True)  # the receiver is on loopback
    sent: list[tuple[bytes, dict]] = []
    answer = threading.Event()

    class Hook(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 (http.server's name)
            sent.append((self.rfile.read(int(self.headers["Content-Length"])), dict(self.headers)))
            answer.wait(10)  # a slow receiver: the job ends before it answers
            self.send_response(204)
            self.end_headers()

        def log_message(self, *args: object) -> None:
            pass

    server = HTTPServer(("127.0.0.1", 0), Hook)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        job_id = add_job(services, acme, kind="animation", webhook_url=f"http://127.0.0.1:{server.server_port}/hook")
        run_job(services, job_id, lambda ctx: {"ok": True})
        assert read(services, job_id).state == "succeeded" and read(services, job_id).webhook_status is None
        answer.set()
        assert services.webhooks.join(10)
    finally:
        answer.set()
        server.shutdown()
        thread.join(timeout=10)
        server.server_close()
    ((body, headers),) = sent
    assert verify(secret, body, headers[SIGNATURE_HEADER])
    assert not verify(services.settings.webhook_secret, body, headers[SIGNATURE_HEADER])
    assert read(services, job_id).webhook_status == "delivered"

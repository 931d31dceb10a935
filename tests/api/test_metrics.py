"""``GET /metrics``: the Prometheus exposition parses, request latency counts by route template (not
raw path), a queued job shows in the queue depth and in jobs by state, finished jobs in the
duration histogram, a broker outage is reported not raised, two uvicorn processes add up, and the
job figures are read once per ``FITE_METRICS_CACHE_S`` however many scrapes come."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from datetime import timedelta
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import event

from api.core.db.models import Job, utcnow
from api.core.queue import ANIMATE_QUEUE, TRAIN_QUEUE
from api.core.services import Services
from api.http import metrics
from api.serve import api_args, wait_until_ok
from tests.api.routes_support import (  # noqa: F401
    client_for,
    outfit_fixture,
    subject_fixture,
    train_paths_fixture,
    zip_bytes,
)

Samples = dict[tuple[str, frozenset], float]


@pytest.fixture
def services(make_services):
    """The job figures read at every scrape (FITE_METRICS_CACHE_S=0): these tests change rows between
    scrapes. The cache has its own tests (the end of this file)."""
    return make_services(auth_mode="keys", metrics_cache_s=0)


def parse(text: str) -> Samples:
    out: Samples = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def scrape(client: TestClient | httpx.Client) -> Samples:
    r = client.get("/metrics")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain; version=0.0.4")
    return parse(r.text)


def value(samples: Samples, name: str, **labels: str) -> float:
    return samples.get((name, frozenset(labels.items())), 0.0)


def requests_of(samples: Samples, route: str, status: str, method: str = "GET") -> float:
    return value(samples, "fite_http_request_duration_seconds_count", method=method, route=route, status=status)


def test_a_request_raises_the_count(client: TestClient) -> None:
    before = requests_of(scrape(client), "/healthz", "200")
    for _ in range(3):
        assert client.get("/healthz").status_code == 200
    after = scrape(client)
    assert requests_of(after, "/healthz", "200") == before + 3
    assert value(after, "fite_http_request_duration_seconds_bucket", method="GET", route="/healthz", status="200",
                 le="+Inf") == before + 3  # fmt: skip
    assert value(after, "fite_http_request_duration_seconds_sum", method="GET", route="/healthz", status="200") > 0


def test_routes_are_labelled_by_template_not_path(client: TestClient) -> None:
    r = client.get("/v1/jobs/job_0123456789abcdef")
    before = scrape(client)
    client.get("/v1/jobs/job_0123456789abcdef")
    client.get("/no/such/path/42")
    r2 = client.get("/metrics")
    after = parse(r2.text)
    assert requests_of(after, "/v1/jobs/{job_id}", str(r.status_code)) == (
        requests_of(before, "/v1/jobs/{job_id}", str(r.status_code)) + 1
    )
    assert requests_of(after, "<unmatched>", "404") >= 1
    assert "job_0123456789abcdef" not in r2.text and "/no/such/path" not in r2.text


def test_requests_carry_an_id(client: TestClient) -> None:
    r = client.get("/healthz", headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    r = client.get("/healthz", headers={"X-Request-ID": "bad id with spaces\t"})
    assert r.headers["x-request-id"] != "bad id with spaces" and len(r.headers["x-request-id"]) == 16
    assert client.get("/healthz").headers["x-request-id"] != client.get("/healthz").headers["x-request-id"]


def test_a_queued_job_shows_in_queue_depth_and_jobs_by_state(
    client: TestClient, services: Services, outfit: dict, train_paths: list[Path]
) -> None:
    before = scrape(client)
    assert (
        value(before, "fite_queue_depth", queue=TRAIN_QUEUE) == 0
        and value(before, "fite_queue_depth", queue=ANIMATE_QUEUE) == 0
    )
    assert value(before, "fite_jobs", kind="template", state="queued") == 0
    assert ("fite_jobs", frozenset({("kind", "avatar"), ("state", "running")})) in before, "zeros are listed"
    body = zip_bytes([(p.name, p.read_bytes()) for p in train_paths])
    assert client.post(f"/v1/outfits/{outfit['id']}/scans", files={"file": ("s.zip", body)}).status_code == 201
    r = client.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={"preset": "tiny", "steps": 10})
    assert r.status_code == 202, r.text
    after = scrape(client)
    assert value(after, "fite_queue_depth", queue=TRAIN_QUEUE) == 1
    assert value(after, "fite_queue_depth", queue=ANIMATE_QUEUE) == 0
    assert value(after, "fite_jobs", kind="template", state="queued") == 1
    assert value(after, "fite_dependency_up", dependency="broker") == 1
    assert value(after, "fite_dependency_up", dependency="database") == 1

    with services.db.transaction() as s:  # as a worker leaves it: started after 5 s, ran 42 s
        job = s.get(Job, r.json()["id"])
        job.started_at = job.created_at + timedelta(seconds=5)
        job.finished_at = job.started_at + timedelta(seconds=42)
        job.state = "succeeded"
    done = scrape(client)
    assert value(done, "fite_jobs", kind="template", state="queued") == 0
    assert value(done, "fite_jobs", kind="template", state="succeeded") == 1
    labels = {"kind": "template", "state": "succeeded"}
    assert value(done, "fite_job_duration_seconds_count", **labels) == 1
    assert value(done, "fite_job_duration_seconds_sum", **labels) == pytest.approx(42.0, abs=2e-3)  # SQLite: ms
    assert value(done, "fite_job_duration_seconds_bucket", le="30.0", **labels) == 0
    assert value(done, "fite_job_duration_seconds_bucket", le="60.0", **labels) == 1
    assert value(done, "fite_job_queue_wait_seconds_sum", kind="template") == pytest.approx(5.0, abs=2e-3)


@pytest.mark.postgresql  # (the same SQL)
def test_a_running_job_has_no_duration_yet(client: TestClient, services: Services) -> None:
    with services.db.transaction() as s:
        s.add(Job(tenant_id="local", kind="avatar", state="running", target_id="ava_x", started_at=utcnow()))
    got = scrape(client)
    assert value(got, "fite_jobs", kind="avatar", state="running") == 1
    assert value(got, "fite_job_duration_seconds_count", kind="avatar", state="running") == 0
    assert value(got, "fite_job_queue_wait_seconds_count", kind="avatar") == 1


def test_broker_down_is_reported_not_raised(make_services, caplog: pytest.LogCaptureFixture) -> None:
    broken = make_services(redis_url="redis://127.0.0.1:1/0")
    with client_for(broken) as c, caplog.at_level(logging.WARNING, logger="api"):
        r = c.get("/metrics", headers={"X-Request-ID": "req-broker-down"})
    got = parse(r.text)
    (line,) = [rec for rec in caplog.records if "queue depths unreadable" in rec.getMessage()]
    assert line.request_id == "req-broker-down", "the API's log lines name their request"
    assert value(got, "fite_dependency_up", dependency="broker") == 0
    assert value(got, "fite_dependency_up", dependency="database") == 1
    assert not any(name == "fite_queue_depth" for name, _ in got)


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_two_api_processes_add_up(tmp_path: Path, db_url: str, redis_url: str) -> None:
    """uvicorn --workers 2 with PROMETHEUS_MULTIPROC_DIR (as ``fite serve`` runs it): whichever
    process answers a scrape counts the requests both answered."""
    from testkit.ports import free_port

    port = free_port()
    mp = tmp_path / "metrics"
    env = dict(os.environ, FITE_DATA_DIR=str(tmp_path / "data"), DATABASE_URL=db_url, REDIS_URL=redis_url)
    env["PROMETHEUS_MULTIPROC_DIR"] = str(mp)
    proc = subprocess.Popen([sys.executable, *api_args("127.0.0.1", port, workers=2)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    try:
        url = f"http://127.0.0.1:{port}"
        wait_until_ok(url + "/healthz", [("api", proc)], timeout_s=60, poll_s=0.2)
        # wait until both processes have answered something (each writes its own file)
        for _ in range(400):
            if len(list(mp.glob("histogram_*.db"))) >= 2:
                break
            httpx.get(url + "/healthz", headers={"Connection": "close"})
        assert len(list(mp.glob("histogram_*.db"))) == 2, list(mp.iterdir())
        counts = []
        for _ in range(6):  # fresh connections: the kernel hands them to either process
            with httpx.Client(base_url=url, headers={"Connection": "close"}) as c:
                got = scrape(c)
                counts.append(requests_of(got, "/healthz", "200"))
        first = counts[0]
        assert counts == [first] * 6, f"scrapes disagree (answered by different processes): {counts}"
        for _ in range(10):
            httpx.get(url + "/healthz", headers={"Connection": "close"})
        with httpx.Client(base_url=url, headers={"Connection": "close"}) as c:
            assert requests_of(scrape(c), "/healthz", "200") == first + 10
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(timeout=20)


@pytest.mark.postgresql  # the durations are computed in SQL, one expression per dialect
def test_job_histograms_in_sql_match_the_reference(services: Services) -> None:
    """The database's aggregation (julianday on SQLite, extract(epoch) on PostgreSQL) against the
    Python reference, over jobs of every kind and state with random times (off the bucket bounds)."""
    import numpy as np

    from api.http.metrics import job_histograms, job_histograms_reference

    rng = np.random.default_rng(7)
    now = utcnow()
    kinds, states = ("template", "avatar", "animation"), ("queued", "running", "succeeded", "failed", "cancelled")
    with services.db.transaction() as s:
        for i in range(300):
            state = states[i % 5]
            created = now - timedelta(seconds=float(rng.uniform(0, 20000)))
            started = None if state == "queued" else created + timedelta(seconds=float(rng.exponential(50)) + 1e-3)
            finished = started + timedelta(seconds=float(rng.exponential(900)) + 1e-3) if state in states[2:] else None
            s.add(Job(tenant_id="local", kind=kinds[i % 3], state=state, target_id="x", created_at=created,
                      started_at=started, finished_at=finished))  # fmt: skip
        s.add(Job(tenant_id="local", kind="avatar", state="succeeded", target_id="y", created_at=now,
                  started_at=now + timedelta(seconds=3), finished_at=now + timedelta(seconds=2)))  # fmt: skip
    with services.db.session() as s:
        fast, reference = job_histograms(s), job_histograms_reference(s)
    for got, want in zip(fast, reference, strict=True):
        assert set(got) == set(want) and want
        for key in want:
            assert got[key].buckets == want[key].buckets and got[key].count == want[key].count, key
            # SQLite's julianday() keeps milliseconds: 1 ms per job at most
            assert got[key].total == pytest.approx(want[key].total, rel=1e-12, abs=1e-3 * want[key].count), key
    assert fast[0][("template", "succeeded")].count == 20


def test_fite_serve_empties_the_multiprocess_folder(tmp_path: Path) -> None:
    from api.serve import metrics_dir

    folder = tmp_path / "metrics"
    folder.mkdir()
    (folder / "histogram_123.db").write_bytes(b"an earlier run's counts")
    assert metrics_dir(folder) == folder and not any(folder.iterdir())
    assert metrics_dir(tmp_path / "new" / "metrics").is_dir()


# ---- the job figures' cache --------------------------------------------------------------------


class StatementCounter:
    """Counts the SQL statements an engine runs (a SQLAlchemy ``before_cursor_execute`` listener)."""

    def __init__(self, engine) -> None:
        self.engine, self.n = engine, 0
        event.listen(engine, "before_cursor_execute", self._count)

    def _count(self, *args) -> None:
        self.n += 1

    def take(self) -> int:
        n, self.n = self.n, 0
        return n

    def close(self) -> None:
        event.remove(self.engine, "before_cursor_execute", self._count)


def test_job_figures_are_read_once_per_interval(make_services, monkeypatch: pytest.MonkeyPatch) -> None:
    """FITE_METRICS_CACHE_S=15 on an injected clock: a flood of scrapes runs the job queries once; a
    new job shows only once the figures are 15 s old, then at the next scrape."""
    now = [1000.0]
    monkeypatch.setattr(metrics, "clock", lambda: now[0])
    services = make_services(auth_mode="keys", metrics_cache_s=15)
    counter = StatementCounter(services.db.engine)
    try:
        with client_for(services) as c:
            counter.take()  # the key made for the client
            first = scrape(c)
            per_read = counter.take()
            assert per_read == 3, "jobs by state and the two histograms: one grouped query each"
            assert value(first, "fite_jobs", kind="template", state="queued") == 0
            with services.db.transaction() as s:
                s.add(Job(tenant_id="local", kind="template", state="queued", target_id="out_x"))
            counter.take()
            now[0] += 14.9
            for _ in range(20):
                got = scrape(c)
                assert value(got, "fite_jobs", kind="template", state="queued") == 0, "read before 15 s"
                assert value(got, "fite_dependency_up", dependency="database") == 1
            assert counter.take() == 0, "20 scrapes within the interval ran queries"
            now[0] += 0.2  # 15.1 s after the read
            assert value(scrape(c), "fite_jobs", kind="template", state="queued") == 1
            assert counter.take() == per_read
            for _ in range(5):
                assert value(scrape(c), "fite_jobs", kind="template", state="queued") == 1
            assert counter.take() == 0
    finally:
        counter.close()


def test_the_cache_reads_once_for_concurrent_scrapes_and_keeps_no_failure(monkeypatch: pytest.MonkeyPatch) -> None:
    """A scrape that comes while another reads the figures waits for that read and gets its figures
    (it does not run the queries again); a failed read is not kept."""
    monkeypatch.setattr(metrics, "clock", lambda: 50.0)
    cache = metrics.FiguresCache(15.0)
    figures = metrics.JobFigures({("template", "queued"): 1}, {}, {})
    reads: list[str] = []
    entered, release = threading.Event(), threading.Event()
    second: list[metrics.JobFigures] = []

    def slow_read() -> metrics.JobFigures:
        reads.append("slow")
        entered.set()
        assert release.wait(10)
        return figures

    def other_scrape() -> None:
        second.append(cache.get(lambda: reads.append("other") or figures))

    first = threading.Thread(target=lambda: cache.get(slow_read))
    first.start()
    assert entered.wait(10)
    waiter = threading.Thread(target=other_scrape)
    waiter.start()
    waiter.join(0.3)
    assert waiter.is_alive() and reads == ["slow"], "a second scrape read while the first was reading"
    release.set()
    first.join(10)
    waiter.join(10)
    assert reads == ["slow"] and second == [figures]

    def broken() -> metrics.JobFigures:
        raise RuntimeError("database down")

    cold = metrics.FiguresCache(15.0)
    with pytest.raises(RuntimeError):
        cold.get(broken)
    assert cold.get(lambda: figures) is figures, "the failure was kept"

"""Faults on the real stack (loopback only), continued: PostgreSQL restarted mid-job (a throwaway cluster
of the test's own, never the machine's shared server), and the data volume full during an upload and
during a job (a size-limited tmpfs in a private mount namespace, testkit/volume.py). In each the job
ends succeeded or failed with a reason, nothing is left ``running``, no partial artefact is visible,
and the API keeps answering (a 5xx problem+json while a dependency is down, never a hang)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from api.client import FiteClient
from api.core.db.migrate import upgrade
from testkit import pgcluster, volume
from testkit.pgcluster import PgCluster
from testkit.volume import SmallVolume
from tests.e2e.conftest import upload_outfit
from tests.e2e.stack import ServiceStack, seed_skinning_field
from tests.e2e.test_failures import LEASE_S, REAP_INTERVAL_S, training, wait_for

pytestmark = pytest.mark.slow

STEPS = 30  # the tiny preset checkpoints every 5 steps
TERMINAL = ("succeeded", "failed", "cancelled")
PROBLEM = "application/problem+json"
VOLUME_BYTES = 48 << 20  # the stack's data volume: room for the scans, the skinning field and a job's checkpoints


@pytest.fixture
def own_pg() -> Iterator[PgCluster]:
    reason = pgcluster.unavailable()
    if reason is not None:
        pytest.skip(f"a throwaway PostgreSQL cluster cannot be made here: {reason}")
    cluster = PgCluster()
    try:
        cluster.start()
        upgrade(cluster.url)
        yield cluster
    finally:
        cluster.remove()


@pytest.fixture
def small_volume(tmp_path: Path) -> Iterator[SmallVolume]:
    reason = volume.unavailable()
    if reason is not None:
        pytest.skip(f"a size-limited data volume cannot be made here: {reason}")
    vol = SmallVolume(tmp_path / "volume", VOLUME_BYTES)
    try:
        vol.start()
    except RuntimeError as err:  # root without CAP_SYS_ADMIN (an unprivileged container)
        pytest.skip(f"a size-limited data volume cannot be made here: {err}")
    try:
        yield vol
    finally:
        vol.stop()


def _no_running(c: FiteClient) -> list[dict]:
    jobs = c._json("GET", "/v1/jobs")["items"]
    assert not any(j["state"] in ("running", "queued") for j in jobs), jobs
    return jobs


def _terminal(c: FiteClient, job_id: str, timeout_s: float) -> dict:
    return wait_for(lambda: (j := c.job(job_id))["state"] in TERMINAL and j, timeout_s, poll_s=0.5, what="the end")


@pytest.fixture
def pg_stack(tmp_path: Path, own_pg: PgCluster, redis_url: str) -> Iterator[ServiceStack]:
    """A stack on the throwaway cluster (not through ``stack_factory``, whose SQLite database it does not need)."""
    env = dict(FITE_LEASE_TIMEOUT_S=LEASE_S, FITE_REAP_INTERVAL_S=REAP_INTERVAL_S)
    stack = ServiceStack(tmp_path / "data", own_pg.url, redis_url, env_extra=env)
    try:
        yield stack
    finally:
        stack.stop()


def test_postgresql_restarted_mid_job(pg_stack, own_pg, synth_root, dump_logs, skinning_field):
    """The database stops (fast shutdown: every connection cut) while a template job trains and comes back
    a few seconds later. Meanwhile /healthz answers 200, /readyz 503 naming the database, a job read 503
    problem+json at once; afterwards the job ends succeeded (or failed with a reason), nothing stays
    ``running``, and the API reads and writes again."""
    stack = pg_stack
    dump_logs.append(stack)
    stack.start_api()
    stack.start_worker("train", name="worker")
    with FiteClient(stack.url) as c:
        subject, outfit = upload_outfit(c, synth_root)
        seed_skinning_field(stack, subject["id"], skinning_field)
        job = c.start_template(outfit["id"], preset="tiny", steps=STEPS)
        wait_for(lambda: training(c, job["id"], 3), 240, poll_s=0.05, what="training")
        own_pg.stop("fast")
        down_at = time.monotonic()
        assert c.http.get("/healthz").status_code == 200
        ready = c.http.get("/readyz", timeout=30)
        assert ready.status_code == 503 and ready.json()["checks"]["database"]["ok"] is False
        read = c.http.get(f"/v1/jobs/{job['id']}", timeout=30)
        assert read.status_code == 503 and read.headers["content-type"] == PROBLEM, read.text
        assert "database" in read.json()["detail"] and "Retry-After" in read.headers
        listed = c.http.get("/v1/jobs", timeout=30)
        assert listed.status_code == 503 and listed.headers["content-type"] == PROBLEM
        time.sleep(max(0.0, 4.0 - (time.monotonic() - down_at)))  # the worker's writes meet the outage too
        own_pg.start()
        wait_for(lambda: c.http.get("/readyz").status_code == 200, 30, what="ready again")
        done = _terminal(c, job["id"], 300)
        jobs = _no_running(c)
        subject = c.create_subject("after")  # writes again
    if done["state"] == "failed":
        assert done["error"]["what"] and done["error"]["why"], done
    else:
        assert done["state"] == "succeeded" and done["result"]["steps"] == STEPS, done
    assert not any("Traceback" in line for line in done["log_tail"])
    assert subject["id"] and len(jobs) == 1


def _upload(c: FiteClient, outfit_id: str, path: Path) -> httpx.Response:
    with path.open("rb") as f:
        return c.http.post(f"/v1/outfits/{outfit_id}/scans", files={"file": (path.name, f)}, timeout=60)


def test_data_volume_full_during_an_upload(stack_factory, small_volume, synth_root, dump_logs):
    """With the data volume full, a scan upload answers 507 problem+json naming the full volume, nothing of
    it stays on the volume (no upload folder, no blob, no temporary file) nor in the database, the API
    answers on; once space is freed the same upload is stored."""
    stack = stack_factory(prefix=small_volume.prefix, FITE_DATA_DIR=str(small_volume.mount_point))
    dump_logs.append(stack)
    stack.start_api()
    scans = sorted((synth_root / "skirt" / "train").glob("*.npz"))
    with FiteClient(stack.url) as c:
        subject = c.create_subject("full")
        outfit = c.create_outfit(subject["id"], "skirt")
        assert _upload(c, outfit["id"], scans[0]).status_code == 201
        before = small_volume.files()
        small_volume.fill(leave_bytes=scans[1].stat().st_size // 2)  # the body no longer fits
        answer = _upload(c, outfit["id"], scans[1])
        assert answer.status_code == 507, answer.text
        assert answer.headers["content-type"] == PROBLEM
        problem = answer.json()
        assert "data volume is full" in problem["detail"] and "nothing was stored" in problem["detail"]
        assert str(small_volume.mount_point) not in answer.text
        assert small_volume.files() == before  # nothing partial: uploads/ and artefacts/.tmp hold nothing new
        assert len(c._json("GET", f"/v1/outfits/{outfit['id']}/scans")["items"]) == 1
        assert c.http.get("/healthz").status_code == 200
        small_volume.free()
        assert _upload(c, outfit["id"], scans[1]).status_code == 201
        assert len(c._json("GET", f"/v1/outfits/{outfit['id']}/scans")["items"]) == 2
    assert "Traceback" not in stack.tail("api", 400)


def test_data_volume_full_during_a_job(stack_factory, small_volume, synth_root, dump_logs):
    """The data volume fills while a template job trains, before its first checkpoint: the job ends
    ``failed`` with "no space left on the data volume" (no traceback, no path in its log tail), its
    scratch folder and temporary files are gone, no template is listed, the API answers on. (Before, the
    checkpoint's torch.save raised "RuntimeError: ... unexpected pos N vs M" and the job failed as an
    "internal error" saying so.)"""
    stack = stack_factory(prefix=small_volume.prefix, FITE_DATA_DIR=str(small_volume.mount_point))
    dump_logs.append(stack)
    stack.start_api()
    stack.start_worker("train", name="worker")
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        job = c.start_template(outfit["id"], preset="tiny", steps=STEPS)
        wait_for(lambda: training(c, job["id"], 1), 240, poll_s=0.05, what="training")
        small_volume.fill()
        done = _terminal(c, job["id"], 240)
        assert c.http.get("/healthz").status_code == 200
        _no_running(c)
        listed = c._json("GET", f"/v1/outfits/{outfit['id']}")
        files = small_volume.files()
    assert done["state"] == "failed", done
    assert done["error"]["what"] == "no space left on the data volume", done["error"]
    assert "FITE_DATA_DIR" in done["error"]["why"]
    tail = "\n".join(done["log_tail"])
    assert "Traceback" not in tail and "Errno" not in tail and "unexpected pos" not in tail, tail
    assert str(small_volume.mount_point) not in tail + done["error"]["what"] + done["error"]["why"]
    assert "$FITE_DATA_DIR/scratch/" in tail  # fite_core's "loaded 3 scans from ..." line, the data dir named
    assert listed["template_id"] is None and not done["result"]
    assert not any(f.startswith(("scratch/", "artefacts/.tmp/", "uploads/")) for f in files), files
    assert not any(".tmp" in Path(f).name for f in files), files

"""Failure paths against the real service: cancellation of a running job, kill -9 of a worker in
the middle of training with the default visibility timeout (the reaper sends the job again, the
next worker resumes it from its checkpoint), inputs deleted before a job runs, and the broker down."""

from __future__ import annotations

import json
import os
import threading
import time

import pytest

from api.client import FiteClient, JobFailed
from tests.e2e.conftest import upload_outfit

pytestmark = pytest.mark.slow

TINY_CHECKPOINT_EVERY = 5  # the tiny stage-one preset's checkpoint period


def wait_for(predicate, timeout_s: float, poll_s: float = 0.1, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"{what} not reached within {timeout_s} s")


def training(c: FiteClient, job_id: str, min_step: int = 1):
    job = c.job(job_id)
    stage = job["progress"]["stage"] or ""
    return job if stage.startswith("template.train") and (job["progress"]["step"] or 0) >= min_step else None


def test_cancel_running_job_ends_cancelled_within_10s(stack_factory, synth_root, dump_logs):
    stack = stack_factory()
    dump_logs.append(stack)
    stack.start_api()
    stack.start_worker("train")
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        job = c.start_template(outfit["id"], preset="tiny", steps=100_000)
        events: list[dict] = []

        def listen() -> None:
            with c.http.stream("GET", f"/v1/jobs/{job['id']}/events", timeout=300) as r:
                for line in r.iter_lines():
                    if line.startswith("data: "):
                        events.append(json.loads(line[6:]))

        listener = threading.Thread(target=listen, daemon=True)
        listener.start()
        wait_for(lambda: training(c, job["id"], 3), 240, what="training")
        t0 = time.monotonic()
        assert c.cancel(job["id"])["cancel_requested"] is True
        done = wait_for(lambda: (j := c.job(job["id"]))["state"] in ("cancelled", "failed", "succeeded") and j, 10)
        elapsed = time.monotonic() - t0
        assert done["state"] == "cancelled", done
        assert elapsed <= 10.0
        assert done["finished_at"] is not None
        listener.join(timeout=10)
    states = [e["state"] for e in events]
    assert "running" in states and states[-1] == "cancelled"
    assert any((e["progress"]["stage"] or "").startswith("template.train") for e in events)


# The reaper's lease and interval of the kill -9 tests: short, so that each test stays well under two
# minutes; the visibility timeout keeps its default (8.5 h), so only the reaper can bring the job back.
# The lease stays well above the longest heartbeat gap of a live worker on a loaded machine: 5 s while
# the skinning solve runs on 2 idle cores, 15 s seen with the box oversubscribed (a 3 s lease, and once
# a 15 s one, re-queued a live worker). FITE_E2E_LEASE_S=60 FITE_E2E_REAP_INTERVAL_S=15 runs them with
# the service's defaults (the README's figure).
LEASE_S = os.environ.get("FITE_E2E_LEASE_S", "30")
REAP_INTERVAL_S = os.environ.get("FITE_E2E_REAP_INTERVAL_S", "1")
RECOVERY_GOAL_S = 120.0
KILL_STEPS = 60  # the template job's steps: killed after its third checkpoint, it has 45 steps left to resume


def reaper_stack(stack_factory, dump_logs):
    stack = stack_factory(
        FITE_LEASE_TIMEOUT_S=LEASE_S, FITE_REAP_INTERVAL_S=REAP_INTERVAL_S, FITE_SKINNING_RESOLUTION="16"
    )
    assert "FITE_VISIBILITY_TIMEOUT_S" not in stack.env  # the default: Redis gives the task back after 8.5 h
    dump_logs.append(stack)
    return stack


def running_again(c: FiteClient, job_id: str, attempt: int):
    job = c.job(job_id)
    return job if job["state"] == "running" and job["attempts"] >= attempt else None


def check_resumed(done: dict, seen: dict, step_at_kill: int) -> None:
    assert done["state"] == "succeeded" and done["attempts"] == 2
    resumed = done["resumed_from_step"]
    assert resumed is not None and resumed >= seen["progress"]["step"] - TINY_CHECKPOINT_EVERY
    assert resumed % TINY_CHECKPOINT_EVERY == 0 and 0 < resumed <= max(step_at_kill, seen["progress"]["step"]) + 1
    assert done["result"]["steps"] == KILL_STEPS and done["result"]["resumed_from_step"] == resumed
    assert any("went silent" in line and "re-queued" in line for line in done["log_tail"])
    assert any("takes the job over" in line for line in done["log_tail"])


def test_kill9_with_another_worker_idle_runs_again_within_two_minutes(stack_factory, synth_root, dump_logs):
    """kill -9 of the worker running a template job, a second worker idle on the same queue: the reaper
    re-queues the job once its heartbeat is older than the lease, the idle worker resumes it from its
    checkpoint, and it succeeds."""
    stack = reaper_stack(stack_factory, dump_logs)
    stack.start_api()
    workers = {name: stack.start_worker("train", name=name) for name in ("first", "second")}
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        job = c.start_template(outfit["id"], preset="tiny", steps=KILL_STEPS)
        seen = wait_for(lambda: training(c, job["id"], 3 * TINY_CHECKPOINT_EVERY), 240, poll_s=0.05)
        pid = _worker_pid(stack, job["id"])
        victim = next(name for name, proc in workers.items() if proc.pid == pid)
        stack.kill_worker(victim)
        t_kill = time.monotonic()
        step_at_kill = c.job(job["id"])["progress"]["step"]
        assert c.job(job["id"])["state"] == "running"  # nobody has noticed yet
        wait_for(lambda: running_again(c, job["id"], 2), RECOVERY_GOAL_S, poll_s=0.1, what="running again")
        recovery_s = time.monotonic() - t_kill
        print(f"kill -9 -> running again on the idle worker: {recovery_s:.1f} s (lease {LEASE_S} s)")
        done = c.wait(job["id"], timeout_s=300, poll_s=0.5)
    assert recovery_s < RECOVERY_GOAL_S
    check_resumed(done, seen, step_at_kill)


def test_kill9_of_the_only_worker_runs_again_once_a_worker_comes_back(stack_factory, synth_root, dump_logs):
    """kill -9 of the only worker: the reaper (in the API process) re-queues the job, which waits
    ``queued`` saying why; a worker that starts later resumes it from its checkpoint."""
    stack = reaper_stack(stack_factory, dump_logs)
    stack.start_api()
    stack.start_worker("train", name="first")
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        job = c.start_template(outfit["id"], preset="tiny", steps=KILL_STEPS)
        seen = wait_for(lambda: training(c, job["id"], 3 * TINY_CHECKPOINT_EVERY), 240, poll_s=0.05)
        stack.kill_worker("first")
        t_kill = time.monotonic()
        step_at_kill = c.job(job["id"])["progress"]["step"]
        waiting = wait_for(
            lambda: (j := c.job(job["id"]))["state"] == "queued" and j, RECOVERY_GOAL_S, what="re-queued"
        )
        assert waiting["progress"]["message"].startswith("re-queued: worker ")
        stack.start_worker("train", name="second")
        wait_for(lambda: running_again(c, job["id"], 2), RECOVERY_GOAL_S, poll_s=0.1, what="running again")
        print(f"kill -9 of the only worker -> re-queued and running again: {time.monotonic() - t_kill:.1f} s")
        done = c.wait(job["id"], timeout_s=300, poll_s=0.5)
    check_resumed(done, seen, step_at_kill)


def _worker_pid(stack, job_id: str) -> int:
    """The pid of the worker that runs the job (the row's ``worker`` is ``host:pid``), read in the database."""
    from sqlalchemy import create_engine, text

    engine = create_engine(stack.db_url)
    try:
        with engine.connect() as conn:
            worker = conn.execute(text("SELECT worker FROM jobs WHERE id = :id"), {"id": job_id}).scalar_one()
    finally:
        engine.dispose()
    return int(worker.rsplit(":", 1)[1])


def test_job_whose_inputs_were_deleted_fails_with_a_reason(stack_factory, synth_root, dump_logs):
    stack = stack_factory()
    dump_logs.append(stack)
    stack.start_api()
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        scans = c._json("GET", f"/v1/outfits/{outfit['id']}/scans")["items"]
        job = c.start_template(outfit["id"], preset="tiny")  # queued: no worker runs yet
        for scan in scans:
            assert c.http.delete(f"/v1/scans/{scan['id']}").status_code == 204
        stack.start_worker("train")
        with pytest.raises(JobFailed) as info:
            c.wait(job["id"], timeout_s=120)
    failed = info.value.job
    assert failed["state"] == "failed"
    assert failed["error"]["what"] == "an input of the job is missing"
    assert "no training scans" in failed["error"]["why"]


def test_job_whose_stored_file_vanished_fails_with_a_reason(stack_factory, synth_root, dump_logs):
    stack = stack_factory()
    dump_logs.append(stack)
    stack.start_api()
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        for blob in (stack.data_dir / "artefacts" / "scans").rglob("*.npz"):
            blob.unlink()
        stack.start_worker("train")
        with pytest.raises(JobFailed) as info:
            c.wait(c.start_template(outfit["id"], preset="tiny")["id"], timeout_s=120)
    assert "missing from the artefact store" in info.value.job["error"]["why"]


def test_broker_down_answers_503_quickly_and_readyz_names_it(stack_factory, synth_root, dump_logs):
    stack = stack_factory(redis="redis://127.0.0.1:1/0")
    dump_logs.append(stack)
    stack.start_api()
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        t0 = time.monotonic()
        r = c.http.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={"preset": "tiny"})
        elapsed = time.monotonic() - t0
        assert r.status_code == 503 and r.headers["content-type"].startswith("application/problem+json")
        assert elapsed < 2.0
        assert c._json("GET", "/v1/jobs")["total"] == 0
        ready = c.http.get("/readyz")
        assert ready.status_code == 503
        body = ready.json()
        assert body["checks"]["broker"]["ok"] is False and "broker" in body["status"]
        assert body["checks"]["database"]["ok"] is True

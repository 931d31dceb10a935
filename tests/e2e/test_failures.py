"""Failure paths against the real service: cancellation of a running job, kill -9 of a worker in
the middle of training (the job resumes from its checkpoint), inputs deleted before a job runs,
and the broker down."""

from __future__ import annotations

import json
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


def test_kill9_mid_training_resumes_from_checkpoint(stack_factory, synth_root, dump_logs):
    # a short visibility timeout and lease, so that the redelivery happens within the test
    stack = stack_factory(FITE_VISIBILITY_TIMEOUT_S="3", FITE_LEASE_TIMEOUT_S="3")
    dump_logs.append(stack)
    stack.start_api()
    stack.start_worker("train", name="first")
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        job = c.start_template(outfit["id"], preset="tiny", steps=150)
        seen = wait_for(lambda: training(c, job["id"], 3 * TINY_CHECKPOINT_EVERY), 240, poll_s=0.05)
        stack.kill_worker("first")
        step_at_kill = c.job(job["id"])["progress"]["step"]
        assert c.job(job["id"])["state"] == "running"  # nobody has noticed yet
        time.sleep(3.5)  # the dead worker's lease and the message's visibility run out
        stack.start_worker("train", name="second")
        done = c.wait(job["id"], timeout_s=300, poll_s=0.5)
    assert done["attempts"] == 2
    resumed = done["resumed_from_step"]
    assert resumed is not None and resumed >= seen["progress"]["step"] - TINY_CHECKPOINT_EVERY
    assert resumed % TINY_CHECKPOINT_EVERY == 0 and 0 < resumed <= max(step_at_kill, seen["progress"]["step"]) + 1
    assert done["result"]["steps"] == 150 and done["result"]["resumed_from_step"] == resumed
    assert any("takes the job over" in line for line in done["log_tail"])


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

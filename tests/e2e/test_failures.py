"""Failure paths against the real service: cancellation of a running job, kill -9 of a worker in
the middle of training with the default visibility timeout (the reaper sends the job again, the
next worker resumes it from its checkpoint). Inputs deleted before a job runs and the broker down:
tests/e2e/test_missing_inputs.py."""

from __future__ import annotations

import json
import os
import threading
import time

import pytest

from api.client import FiteClient
from tests.e2e.conftest import SHARED_GROUP, SharedStack, upload_outfit
from tests.e2e.stack import seed_skinning_field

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


@SHARED_GROUP
def test_cancel_running_job_ends_cancelled_within_10s(shared_stack: SharedStack, synth_root, dump_logs, skinning_field):
    """On the run's shared stack (tests/e2e/conftest.py), as a tenant of its own."""
    dump_logs.append(shared_stack.stack)
    with shared_stack.client(shared_stack.tenant("cancel"), timeout=60) as c:
        subject, outfit = upload_outfit(c, synth_root)
        seed_skinning_field(shared_stack.stack, subject["id"], skinning_field)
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


# The kill -9 with another worker idle runs with the service's defaults (issue 18's Done-when: the 60 s lease,
# a reaper scan every 15 s, Redis's visibility timeout of 8.5 h, so that only the reaper can bring the job
# back). The other tests where a worker dies (here and in test_faults*.py) use a shorter lease and interval,
# so that each stays well under two minutes. The lease stays well above the longest heartbeat gap of a live
# worker on a loaded machine: 5 s while the skinning solve runs on 2 idle cores, 15 s seen with the box
# oversubscribed (a 3 s lease, and once a 15 s one, re-queued a live worker).
LEASE_S = os.environ.get("FITE_E2E_LEASE_S", "30")
REAP_INTERVAL_S = os.environ.get("FITE_E2E_REAP_INTERVAL_S", "1")
RECOVERY_GOAL_S = 120.0
KILL_STEPS = 30  # the template job's steps: killed after its second checkpoint, it has 20 steps left to resume


def reaper_stack(stack_factory, dump_logs, defaults: bool = False):
    """A stack for a kill -9 test: the reaper's defaults, or the short lease above (the visibility timeout
    keeps its default either way: Redis gives the task back after 8.5 h)."""
    env = {} if defaults else {"FITE_LEASE_TIMEOUT_S": LEASE_S, "FITE_REAP_INTERVAL_S": REAP_INTERVAL_S}
    stack = stack_factory(**env)
    assert "FITE_VISIBILITY_TIMEOUT_S" not in stack.env
    if defaults:
        assert not {"FITE_LEASE_TIMEOUT_S", "FITE_REAP_INTERVAL_S"} & set(stack.env)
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


def test_kill9_with_another_worker_idle_runs_again_within_two_minutes(
    stack_factory, synth_root, dump_logs, skinning_field
):
    """kill -9 of the worker running a template job, a second worker idle on the same queue, the service's
    default lease, reaper interval and visibility timeout: the reaper re-queues the job once its heartbeat
    is older than the lease, the idle worker resumes it from its checkpoint within two minutes, and it
    succeeds."""
    stack = reaper_stack(stack_factory, dump_logs, defaults=True)
    stack.start_api()
    workers = {name: stack.start_worker("train", name=name) for name in ("first", "second")}
    with FiteClient(stack.url) as c:
        subject, outfit = upload_outfit(c, synth_root)
        seed_skinning_field(stack, subject["id"], skinning_field)
        job = c.start_template(outfit["id"], preset="tiny", steps=KILL_STEPS)
        seen = wait_for(lambda: training(c, job["id"], 2 * TINY_CHECKPOINT_EVERY), 240, poll_s=0.05)
        pid = _worker_pid(stack, job["id"])
        victim = next(name for name, proc in workers.items() if proc.pid == pid)
        stack.kill_worker(victim)
        t_kill = time.monotonic()
        step_at_kill = c.job(job["id"])["progress"]["step"]
        assert c.job(job["id"])["state"] == "running"  # nobody has noticed yet
        wait_for(lambda: running_again(c, job["id"], 2), RECOVERY_GOAL_S, poll_s=0.1, what="running again")
        recovery_s = time.monotonic() - t_kill
        print(f"kill -9 -> running again on the idle worker: {recovery_s:.1f} s (default lease and interval)")
        done = c.wait(job["id"], timeout_s=300, poll_s=0.5)
    assert recovery_s < RECOVERY_GOAL_S
    check_resumed(done, seen, step_at_kill)


def test_kill9_of_the_only_worker_runs_again_once_a_worker_comes_back(
    stack_factory, synth_root, dump_logs, skinning_field
):
    """kill -9 of the only worker: the reaper (in the API process) re-queues the job, which waits
    ``queued`` saying why; a worker that starts later resumes it from its checkpoint."""
    stack = reaper_stack(stack_factory, dump_logs)
    stack.start_api()
    stack.start_worker("train", name="first")
    with FiteClient(stack.url) as c:
        subject, outfit = upload_outfit(c, synth_root)
        seed_skinning_field(stack, subject["id"], skinning_field)
        job = c.start_template(outfit["id"], preset="tiny", steps=KILL_STEPS)
        seen = wait_for(lambda: training(c, job["id"], 2 * TINY_CHECKPOINT_EVERY), 240, poll_s=0.05)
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

"""The job reaper (api/core/reaper.py) against the machine's Redis and both databases: jobs of silent workers
re-queued and sent again, lost queued tasks sent again, abandoned jobs failed, the lock held by one
process; and the worker's side: writes fenced by the delivery's attempt, the final write tried again."""

from __future__ import annotations

import threading
import time
from datetime import timedelta

import pytest
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import event
from sqlalchemy.exc import OperationalError

from api.core.db.models import Job, utcnow
from api.core.reaper import MAX_ATTEMPTS, Reaper, pending_task_ids, scan
from api.http import metrics
from worker import runner
from worker.progress import JobReporter
from worker.runner import claim, run_job

pytestmark = pytest.mark.postgresql  # conditional updates and a Redis lock: on both databases

LEASE_S = 3.0
GRACE_S = 5.0


@pytest.fixture
def services(make_services):
    return make_services(progress_interval_s=0.1, lease_timeout_s=LEASE_S, reap_queued_grace_s=GRACE_S)


def add_job(services, **fields) -> str:
    with services.db.transaction() as s:
        job = Job(tenant_id="local", kind=fields.pop("kind", "template"), target_id="out_x", params={}, **fields)
        s.add(job)
        s.flush()
        return job.id


def read(services, job_id: str) -> Job:
    with services.db.session() as s:
        return s.get(Job, job_id)


def is_final_write(statement: str) -> bool:
    text = statement.lstrip().upper()
    return text.startswith("UPDATE JOBS SET STATE") and "FINISHED_AT" in text


def later(seconds: float):
    return utcnow() + timedelta(seconds=seconds)


def silent_job(services, attempts: int = 1, silent_s: float = 10.0) -> str:
    beat = utcnow() - timedelta(seconds=silent_s)
    return add_job(services, state="running", worker="dead:1", heartbeat_at=beat, attempts=attempts, log_tail="x")


def test_a_job_whose_worker_went_silent_is_requeued_and_sent_once(services):
    job_id = silent_job(services)
    live = add_job(services, state="running", worker="live:1", heartbeat_at=utcnow(), attempts=1)
    done = scan(services)
    assert [(r.job_id, r.reason) for r in done] == [(job_id, "lease")]
    row = read(services, job_id)
    assert row.state == "queued" and row.attempts == 1
    assert row.message.startswith("re-queued: worker dead:1 went silent")
    assert "re-queued (attempt 1 of 3 ended)" in row.log_tail and row.log_tail.startswith("x\n")
    assert pending_task_ids(services.redis) == {job_id}
    assert read(services, live).state == "running"  # a live worker's job is left alone
    # the next scans see its task waiting (or the row fresh): nothing is sent twice
    assert scan(services) == []
    assert job_id not in {r.job_id for r in scan(services, now=later(2 * GRACE_S))}
    assert pending_task_ids(services.redis) == {job_id, live} and services.redis.llen("train") == 2
    # the next worker claims it with the next attempt and says it took the job over
    job = claim(services, job_id)
    assert job is not None and job.attempts == 2 and job.state == "running"
    row = read(services, job_id)
    assert row.message is None and "takes the job over (attempt 2)" in row.log_tail


def test_the_reaps_are_counted_in_the_metrics(services):
    silent_job(services)
    scan(services)
    body, _ = metrics.render(services)
    samples = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(body.decode())
        for s in family.samples
    }
    assert samples[("fite_jobs_reaped_total", (("kind", "template"), ("reason", "lease")))] == 1
    assert samples[("fite_jobs_reaped_total", (("kind", "avatar"), ("reason", "lost")))] == 0
    assert abs(samples[("fite_reaper_last_scan_timestamp_seconds", ())] - time.time()) < 60


def test_a_job_whose_worker_died_the_last_allowed_time_fails_saying_so(services):
    job_id = silent_job(services, attempts=MAX_ATTEMPTS)
    sent: list[str] = []
    services.__dict__["webhooks"] = type("Sender", (), {"submit": lambda self, j: sent.append(j) or True})()
    assert [r.reason for r in scan(services)] == ["abandoned"]
    assert sent == [job_id]  # its webhook (when it has one) goes out as for any terminal state
    row = read(services, job_id)
    assert row.state == "failed" and row.finished_at is not None
    assert row.error_what == "the job was abandoned" and f"died {MAX_ATTEMPTS} times" in row.error_why
    assert services.redis.llen("train") == 0


def test_a_queued_job_whose_task_was_lost_is_sent_again_after_the_grace_period(services):
    lost = add_job(services)  # committed, never sent (the API died before sending, say)
    waiting = add_job(services)
    services.send("fite.template", [waiting], "train", task_id=waiting)  # its task waits in Redis
    cancelled = add_job(services, cancel_requested=True)
    assert scan(services) == []  # within the grace period: nothing yet
    done = scan(services, now=later(GRACE_S + 1))
    assert [(r.job_id, r.reason) for r in done] == [(lost, "lost")]
    assert pending_task_ids(services.redis) == {lost, waiting}
    assert read(services, lost).state == "queued" and "sent again" in read(services, lost).log_tail
    assert read(services, cancelled).heartbeat_at is None
    # the re-send touched the row: not again until another grace period passes with no task waiting
    services.redis.delete("train")
    assert scan(services, now=later(GRACE_S / 2)) == []
    assert {r.job_id for r in scan(services, now=later(2 * GRACE_S + 1))} == {lost, waiting}


def test_a_broker_error_when_a_waiting_job_is_sent_again_leaves_it_to_the_reaper(services, monkeypatch):
    job_id = add_job(services, created_at=utcnow() - timedelta(seconds=60))

    def broken(*args, **kwargs):
        raise ConnectionError("redis went away")

    monkeypatch.setattr(services.celery, "send_task", broken)
    runner.send_later(services, job_id, runner.JobKind.TEMPLATE, 5.0)  # logged, not raised
    monkeypatch.undo()
    assert [r.job_id for r in scan(services)] == [job_id]
    assert pending_task_ids(services.redis) == {job_id}


def test_one_reaper_holds_the_lock_and_another_takes_it_when_it_stops_renewing(services):
    first, second = Reaper(services, "a"), Reaper(services, "b")
    first.interval_s = second.interval_s = 0.25  # a lock TTL of 1 s (its floor)
    assert first.hold() and first.hold()  # taken, then renewed
    assert not second.hold()
    deadline = time.monotonic() + 5
    while not second.hold():  # the first stops renewing: its TTL runs out
        assert time.monotonic() < deadline, "the lock was never freed"
        time.sleep(0.1)
    assert not first.hold()
    second.stop()  # releases it at once
    assert first.hold()
    first.stop()


def test_the_reaper_thread_scans_while_it_holds_the_lock(make_services):
    services = make_services(lease_timeout_s=LEASE_S, reap_interval_s=0.2)
    job_id = silent_job(services)
    reaper = Reaper(services, "test").start()
    try:
        deadline = time.monotonic() + 10
        while read(services, job_id).state != "queued":
            assert time.monotonic() < deadline, "the reaper did not re-queue the job"
            time.sleep(0.05)
    finally:
        reaper.stop()
    assert reaper.scans >= 1 and not reaper._thread.is_alive()


# ---- the worker's side: fencing by attempt, retried writes ----------------------------------------------------


def test_a_zombie_attempt_changes_nothing_once_the_job_was_requeued_and_taken_over(services):
    """The first delivery's worker goes silent; the reaper re-queues the job; another delivery claims it.
    The first one then wakes up: its reporter is fenced out and stops the work, its outcome is dropped,
    and the scratch folder (the new attempt's checkpoint) stays."""
    job_id = add_job(services)
    marker = services.settings.scratch_dir / job_id / "train.ckpt.pt"

    def zombie(ctx):
        marker.write_bytes(b"checkpoint")
        with services.db.transaction() as s:  # its heartbeats stop for longer than the lease
            s.get(Job, job_id).heartbeat_at = utcnow() - timedelta(seconds=2 * LEASE_S)
        assert [r.reason for r in scan(services)] == ["lease"]
        assert claim(services, job_id).attempts == 2  # the next worker
        deadline = time.monotonic() + 10
        while not ctx.progress.cancelled():  # the zombie's next write finds the row taken: it stops
            ctx.progress.update("template.train", 7, 100)
            assert time.monotonic() < deadline, "the zombie was never stopped"
            time.sleep(0.05)
        return {"steps": 7}

    run_job(services, job_id, zombie)
    row = read(services, job_id)
    assert (row.state, row.attempts, row.step, row.result) == ("running", 2, None, {})
    assert marker.is_file()


def test_a_reporter_of_an_older_attempt_is_fenced_out(services):
    job_id = add_job(services, state="running", attempts=2, heartbeat_at=utcnow())
    before = read(services, job_id).heartbeat_at
    reporter = JobReporter(services.db, job_id, interval_s=0.1, tail_lines=10, lease_timeout_s=60, attempt=1)
    reporter.progress.update("template.train", 5, 10)
    reporter.flush()
    assert reporter.superseded and reporter.progress.cancelled()
    row = read(services, job_id)
    assert row.step is None and row.heartbeat_at == before
    current = JobReporter(services.db, job_id, interval_s=0.1, tail_lines=10, lease_timeout_s=60, attempt=2)
    current.progress.update("template.train", 5, 10)
    current.flush()
    assert not current.superseded and read(services, job_id).step == 5


def test_the_final_write_is_tried_again_on_a_database_error(services, monkeypatch):
    monkeypatch.setattr(runner, "FINAL_WRITE_DELAYS_S", (0.05, 0.05, 0.05))
    job_id = add_job(services)
    failures = {"left": 2, "seen": 0}

    def flaky(conn, cursor, statement, params, context, executemany):
        if is_final_write(statement):
            failures["seen"] += 1
            if failures["left"] > 0:
                failures["left"] -= 1
                raise OperationalError(statement, params, Exception("the database went away"))

    event.listen(services.db.engine, "before_cursor_execute", flaky)
    try:
        run_job(services, job_id, lambda ctx: {"steps": 3})
    finally:
        event.remove(services.db.engine, "before_cursor_execute", flaky)
    row = read(services, job_id)
    assert failures["seen"] == 3 and row.state == "succeeded" and row.result == {"steps": 3}
    assert not (services.settings.scratch_dir / job_id).exists()


def test_a_final_write_that_never_lands_leaves_the_job_to_the_reaper(services, monkeypatch):
    monkeypatch.setattr(runner, "FINAL_WRITE_DELAYS_S", (0.05,))
    job_id = add_job(services)

    def down(conn, cursor, statement, params, context, executemany):
        if is_final_write(statement):
            raise OperationalError(statement, params, Exception("the database went away"))

    event.listen(services.db.engine, "before_cursor_execute", down)
    try:
        run_job(services, job_id, lambda ctx: {"steps": 3})  # logged, not raised
    finally:
        event.remove(services.db.engine, "before_cursor_execute", down)
    assert read(services, job_id).state == "running"
    assert (services.settings.scratch_dir / job_id).is_dir()  # the checkpoint stays for the next attempt
    assert [r.reason for r in scan(services, now=later(2 * LEASE_S))] == ["lease"]


def test_a_claim_is_tried_again_on_a_database_error(services, monkeypatch):
    monkeypatch.setattr(runner, "CLAIM_DELAYS_S", (0.05,))
    job_id = add_job(services)
    real = runner._claim
    calls = threading.local()
    calls.n = 0

    def flaky(*args):
        calls.n += 1
        if calls.n == 1:
            raise OperationalError("SELECT", {}, Exception("the database went away"))
        return real(*args)

    monkeypatch.setattr(runner, "_claim", flaky)
    assert claim(services, job_id).attempts == 1 and calls.n == 2


def test_requeue_at_start_up_sends_only_the_tasks_missing_from_redis(services):
    from api.http.jobs import requeue_orphans

    waiting, lost, running = add_job(services), add_job(services), silent_job(services)
    add_job(services, state="succeeded")
    services.send("fite.template", [waiting], "train", task_id=waiting)
    assert requeue_orphans(services) == 2
    assert pending_task_ids(services.redis) == {waiting, lost, running}
    assert services.redis.llen("train") == 3

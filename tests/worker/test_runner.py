"""The job runner without Celery: claiming rows, outcomes, throttled progress writes, cancellation."""

from __future__ import annotations

import time
from datetime import timedelta

import pytest
from sqlalchemy import event

from api.core.db.models import Job, JobState, utcnow
from fite_core.errors import InvalidInputError
from worker import runner
from worker.progress import JobReporter
from worker.runner import InputMissingError, claim, run_job

# the claim takes the job's row lock (SELECT ... FOR UPDATE on PostgreSQL, a write lock on SQLite)
pytestmark = pytest.mark.postgresql


@pytest.fixture
def services(make_services):
    return make_services(progress_interval_s=0.2, lease_timeout_s=3)


def add_job(services, **fields) -> str:
    with services.db.transaction() as s:
        job = Job(tenant_id=fields.pop("tenant_id", "local"), kind="template", target_id="out_x", params={}, **fields)
        s.add(job)
        s.flush()
        return job.id


def read(services, job_id) -> Job:
    with services.db.session() as s:
        return s.get(Job, job_id)


def test_claim_marks_running_and_counts_the_attempt(services):
    job_id = add_job(services)
    job = claim(services, job_id)
    assert job is not None and job.state == "running" and job.attempts == 1
    row = read(services, job_id)
    assert row.worker == runner.WORKER_NAME and row.started_at is not None and row.heartbeat_at is not None


@pytest.mark.parametrize("state", ["succeeded", "failed", "cancelled"])
def test_claim_ignores_a_delivery_of_a_finished_job(services, state):
    job_id = add_job(services, state=state)
    assert claim(services, job_id) is None
    assert read(services, job_id).attempts == 0


def test_claim_ignores_a_duplicate_delivery_while_a_live_worker_runs_it(services):
    job_id = add_job(services, state="running", worker="other:1", heartbeat_at=utcnow(), attempts=1)
    assert claim(services, job_id) is None
    assert read(services, job_id).worker == "other:1"


def test_claim_takes_over_a_job_whose_worker_went_silent(services):
    stale = utcnow() - timedelta(seconds=10)
    job_id = add_job(services, state="running", worker="dead:1", heartbeat_at=stale, attempts=1)
    job = claim(services, job_id)
    assert job is not None and job.attempts == 2
    assert "dead:1 was lost" in read(services, job_id).log_tail


def test_a_job_whose_worker_died_three_times_fails_for_good(services):
    stale = utcnow() - timedelta(seconds=10)
    job_id = add_job(services, state="running", worker="dead:1", heartbeat_at=stale, attempts=3)
    assert claim(services, job_id) is None
    row = read(services, job_id)
    assert row.state == "failed" and "died 3 times" in row.error_why


def test_a_cancel_before_the_start_ends_the_job_cancelled(services):
    job_id = add_job(services, cancel_requested=True)
    assert claim(services, job_id) is None
    assert read(services, job_id).state == "cancelled"


@pytest.mark.parametrize(
    ("error", "what"),
    [
        (InvalidInputError("pose has 69 values", "72"), "the job's inputs were refused"),
        (InputMissingError("scan scn_1 was deleted"), "an input of the job is missing"),
        (ZeroDivisionError("boom"), "internal error"),
    ],
)
def test_failures_say_what_and_why_and_never_leave_the_job_running(services, error, what):
    job_id = add_job(services)

    def body(ctx):
        raise error

    run_job(services, job_id, body)
    row = read(services, job_id)
    assert row.state == "failed" and row.error_what == what and str(error.args[0]) in row.error_why
    assert row.finished_at is not None
    assert not (services.settings.scratch_dir / job_id).exists()


def test_success_records_the_result(services):
    job_id = add_job(services)
    run_job(services, job_id, lambda ctx: {"steps": 3})
    row = read(services, job_id)
    assert row.state == "succeeded" and row.result == {"steps": 3}


def test_progress_writes_are_throttled_and_a_cancel_reaches_the_work(services):
    job_id = add_job(services, state="running")
    writes: list[float] = []

    def count(conn, cursor, statement, *args):
        if statement.lstrip().upper().startswith("UPDATE JOBS"):
            writes.append(time.monotonic())

    event.listen(services.db.engine, "before_cursor_execute", count)
    reporter = JobReporter(services.db, job_id, interval_s=1.0, tail_lines=50, lease_timeout_s=60)
    t0 = time.monotonic()
    with reporter:
        for step in range(400):  # 400 reports in ~2 s
            reporter.progress.update("template.train", step + 1, 400, loss=1.0 / (step + 1))
            time.sleep(0.005)
        elapsed = time.monotonic() - t0
    event.remove(services.db.engine, "before_cursor_execute", count)
    # one write per interval while running, plus the final flush on exit
    assert len(writes) <= elapsed / 1.0 + 2
    gaps = [b - a for a, b in zip(writes[:-1], writes[1:-1], strict=False)]
    assert all(g >= 0.9 for g in gaps), gaps
    row = read(services, job_id)
    assert (row.stage, row.step, row.total) == ("template.train", 400, 400)
    assert "stage template.train (400 steps)" in row.log_tail

    with services.db.transaction() as s:
        s.get(Job, job_id).cancel_requested = True
    reporter = JobReporter(services.db, job_id, interval_s=0.1, tail_lines=50, lease_timeout_s=60)
    with reporter:
        deadline = time.monotonic() + 5
        while not reporter.progress.cancelled() and time.monotonic() < deadline:
            time.sleep(0.05)
    assert reporter.progress.cancelled()


def test_a_cancelled_run_ends_cancelled(services):
    from fite_core.errors import CancelledError

    job_id = add_job(services)

    def body(ctx):
        raise CancelledError("cancelled during stage template.train")

    run_job(services, job_id, body)
    assert read(services, job_id).state == JobState.CANCELLED.value


def test_failing_progress_writes_are_logged_once_per_interval_and_their_end_once() -> None:
    """A database outage fails every tick's write: the first failure is logged, then one per
    FAILURE_LOG_EVERY_S, and the first write that works again says how long and how many."""
    from worker.progress import FAILURE_LOG_EVERY_S, WriteFailures

    failures = WriteFailures()
    assert failures.recovered(0.0) is None  # no outage: nothing to say
    ticks = [0.2 * i for i in range(int(2.5 * FAILURE_LOG_EVERY_S / 0.2))]
    logged = [t for t in ticks if failures.failed(100.0 + t)]
    assert [round(t, 1) for t in logged] == [0.0, FAILURE_LOG_EVERY_S, 2 * FAILURE_LOG_EVERY_S]
    seconds, count = failures.recovered(100.0 + ticks[-1] + 0.2)
    assert count == len(ticks) and abs(seconds - (ticks[-1] + 0.2)) < 1e-9
    assert failures.recovered(200.0) is None and failures.failed(300.0)  # a new outage is logged at once

"""Time limits per job kind: enforced at fite_core's safe points through the job's reporter, ending the
job ``failed`` with what and why naming the limit and the setting that raises it."""

from __future__ import annotations

import pytest

from api.core.db.models import LOCAL_TENANT, Job, JobKind, JobState
from fite_core.errors import CancelledError
from worker import progress as worker_progress
from worker.progress import JobReporter, TimeLimit
from worker.runner import run_job


def add_job(services, kind: str) -> str:
    with services.db.transaction() as s:
        job = Job(kind=kind, target_id="x_1", params={}, tenant_id=LOCAL_TENANT)
        s.add(job)
        s.flush()
        return job.id


def read(services, job_id: str) -> Job:
    with services.db.session() as s:
        return s.get(Job, job_id)


def test_every_job_kind_has_a_time_limit_setting(make_services):
    services = make_services(time_limit_animation_s=90)
    for kind in JobKind:
        seconds, name = services.settings.time_limit_s(kind.value)
        assert seconds > 0 and name == f"FITE_TIME_LIMIT_{kind.value.upper()}_S"
    assert services.settings.time_limit_s("animation") == (90.0, "FITE_TIME_LIMIT_ANIMATION_S")
    defaults = make_services().settings
    assert defaults.time_limit_s("template")[0] >= 3600 and defaults.time_limit_s("animation")[0] <= 3600


def test_a_job_over_its_limit_fails_naming_the_limit_and_its_setting(make_services, monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(worker_progress, "clock", lambda: now[0])  # the run's time, not the machine's load
    services = make_services(time_limit_template_s=0.01)
    job_id = add_job(services, "template")
    steps: list[int] = []

    def body(ctx):
        for step in range(1000):
            ctx.progress.check_cancelled()  # fite_core's safe point
            steps.append(step)
            now[0] += 0.004  # the work: the third step ends at 0.012 s, over the limit
            ctx.progress.update("template.train", step + 1, 1000)
        return {"steps": 1000}

    run_job(services, job_id, body)
    row = read(services, job_id)
    assert row.state == JobState.FAILED.value and row.finished_at is not None
    assert row.error_what == "the job ran over its time limit (0.01 s)"
    assert "FITE_TIME_LIMIT_TEMPLATE_S" in row.error_why and "stage template.train" in row.error_why
    assert steps == [0, 1, 2]


def test_the_limit_is_per_kind_and_counts_from_the_start_of_the_run(make_services, monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(worker_progress, "clock", lambda: now[0])
    services = make_services(time_limit_animation_s=60, time_limit_template_s=3600)
    seen: list[float] = []

    def body(ctx):
        for t in (1.0, 59.0, 61.0, 200.0):  # seconds since the run began, on the injected clock
            now[0] = 1000.0 + t
            ctx.progress.check_cancelled()
            seen.append(t)
        return {}

    animation = add_job(services, "animation")
    run_job(services, animation, body)
    assert seen == [1.0, 59.0]
    row = read(services, animation)
    assert row.state == "failed" and "FITE_TIME_LIMIT_ANIMATION_S" in row.error_why and "61.0 s" in row.error_why

    seen.clear()
    now[0] = 1000.0
    template = add_job(services, "template")  # an hour's limit: the same run succeeds
    run_job(services, template, body)
    assert seen == [1.0, 59.0, 61.0, 200.0] and read(services, template).state == "succeeded"


def test_a_users_cancel_is_still_a_cancel(make_services):
    services = make_services()
    reporter = JobReporter(services.db, "job_x", 0.1, 10, 60, time_limit=TimeLimit(3600, "FITE_TIME_LIMIT_AVATAR_S"))
    reporter.token.cancel()
    with pytest.raises(CancelledError):
        reporter.progress.check_cancelled()
    assert reporter.over_time is None

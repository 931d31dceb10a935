"""Worker log lines carry the job id: on the log record (any logger, any format can name
``%(job_id)s``), in the job's log tail, and never outside the job."""

from __future__ import annotations

import logging

import pytest

from api.core.db.models import Job
from api.core.logcontext import WORKER_FORMAT, job_id_var
from worker.runner import run_job

log = logging.getLogger("fite_core.test_job_logs")


@pytest.fixture
def services(make_services, caplog: pytest.LogCaptureFixture):
    caplog.set_level(logging.INFO)  # whatever level an earlier test left on the root logger
    return make_services(progress_interval_s=0.2, lease_timeout_s=3)


def add_job(services) -> str:
    with services.db.transaction() as s:
        job = Job(tenant_id="local", kind="template", target_id="out_x", params={})
        s.add(job)
        s.flush()
        return job.id


def test_a_worker_log_record_has_the_job_id(services, caplog: pytest.LogCaptureFixture) -> None:
    job_id = add_job(services)

    def body(ctx):
        log.info("training step of the job body")
        return {}

    with caplog.at_level(logging.INFO):
        run_job(services, job_id, body)
        log.info("after the job")
    (inside,) = [r for r in caplog.records if r.getMessage() == "training step of the job body"]
    assert inside.job_id == job_id
    runner_lines = [r for r in caplog.records if r.name == "worker.runner" and job_id in r.getMessage()]
    assert runner_lines and all(r.job_id == job_id for r in runner_lines)
    (after,) = [r for r in caplog.records if r.getMessage() == "after the job"]
    assert after.job_id == "-" and job_id_var.get() is None
    formatted = logging.Formatter(WORKER_FORMAT).format(inside)
    assert f"[job {job_id}]" in formatted


def test_the_log_tail_names_the_job(services) -> None:
    job_id = add_job(services)

    def body(ctx):
        log.warning("something the user should see")
        return {}

    run_job(services, job_id, body)
    with services.db.session() as s:
        tail = s.get(Job, job_id).log_tail
    (line,) = [x for x in tail.splitlines() if "something the user should see" in x]
    assert f"[job {job_id}]" in line


def test_a_failing_job_logs_its_id(services, caplog: pytest.LogCaptureFixture) -> None:
    job_id = add_job(services)

    def body(ctx):
        raise RuntimeError("boom")

    with caplog.at_level(logging.INFO):
        run_job(services, job_id, body)
    (crash,) = [r for r in caplog.records if "crashed" in r.getMessage()]
    assert crash.job_id == job_id and crash.levelno == logging.ERROR


def test_a_crash_keeps_its_traceback_in_the_operators_log_only(services, caplog: pytest.LogCaptureFixture) -> None:
    """The tenant's log_tail and error say what failed and why; the traceback is the operator's."""
    job_id = add_job(services)

    def body(ctx):
        raise RuntimeError("boom in a helper")

    with caplog.at_level(logging.INFO):
        run_job(services, job_id, body)
    (crash,) = [r for r in caplog.records if "crashed" in r.getMessage()]
    assert crash.exc_info is not None and "Traceback" in caplog.text  # the operator's log
    with services.db.session() as s:
        row = s.get(Job, job_id)
    assert row.error_what == "internal error" and row.error_why == "RuntimeError: boom in a helper"
    assert "crashed: RuntimeError: boom in a helper" in row.log_tail
    assert "Traceback" not in row.log_tail and 'File "' not in row.log_tail


def test_a_full_data_volume_fails_the_job_with_its_reason_and_no_traceback(
    services, caplog: pytest.LogCaptureFixture
) -> None:
    """A write that meets ENOSPC, even wrapped by a library (torch.save's RuntimeError with the OSError as
    its context), fails the job with "no space left on the data volume": the operator's log has one line
    without a traceback, the tenant's tail names no path, and the scratch folder is removed."""
    job_id = add_job(services)
    scratch = services.settings.scratch_dir / job_id

    def body(ctx):
        (ctx.scratch / "partial.bin").write_bytes(b"x")
        try:
            with open("/dev/full", "wb", buffering=0) as full:  # the kernel's ENOSPC
                full.write(b"checkpoint bytes")
        except OSError:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534") from None

    with caplog.at_level(logging.INFO):
        run_job(services, job_id, body)
    with services.db.session() as s:
        row = s.get(Job, job_id)
    assert row.state == "failed" and row.error_what == "no space left on the data volume"
    assert "FITE_DATA_DIR" in row.error_why and "inline_container" not in row.error_why
    (line,) = [r for r in caplog.records if "no space left" in r.getMessage()]
    assert line.levelno == logging.ERROR and line.exc_info is None and "Traceback" not in caplog.text
    assert "no space left on the data volume" in row.log_tail and "/dev/full" not in row.log_tail
    assert not scratch.exists()


def test_the_log_tail_names_the_data_dir_not_its_path(services, caplog: pytest.LogCaptureFixture) -> None:
    """fite_core logs the paths it is given ("loaded 3 scans from /srv/.../scratch/job_x/outfits/skirt"):
    the tenant's tail shows ``$FITE_DATA_DIR`` instead, the operator's log the path."""
    job_id = add_job(services)
    root = str(services.settings.data_dir.resolve())

    def body(ctx):
        log.info("loaded 3 scans from %s", ctx.scratch / "outfits" / "skirt")
        return {}

    with caplog.at_level(logging.INFO):
        run_job(services, job_id, body)
    with services.db.session() as s:
        row = s.get(Job, job_id)
    assert f"loaded 3 scans from $FITE_DATA_DIR/scratch/{job_id}/outfits/skirt" in row.log_tail
    assert root not in row.log_tail
    assert f"{root}/scratch/{job_id}" in caplog.text

"""Answers while a dependency fails under a request: the data volume full (507, nothing kept) and the
database unreachable (503 with Retry-After); problem+json without paths or driver text, no traceback.
The same faults on the real stack: tests/e2e/test_faults_db_disk.py."""

from __future__ import annotations

import builtins
import errno
import logging
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

import api.http.scan_intake
from api.core.db.session import Database
from api.core.services import Services
from tests.api.routes_support import (  # noqa: F401
    assert_nothing_kept,
    assert_problem,
    base_scan_fixture,
    client_for,
    outfit_fixture,
    snapshot,
    subject_fixture,
    train_paths_fixture,
    zip_bytes,
)

DEV_FULL = "/dev/full"  # the kernel's ENOSPC on every write
needs_dev_full = pytest.mark.skipif(not Path(DEV_FULL).exists(), reason="/dev/full (Linux) is needed")


def _upload(client: TestClient, outfit_id: str, files: dict):
    return client.post(f"/v1/outfits/{outfit_id}/scans", files=files)


def _assert_disk_full(r, services: Services, caplog: pytest.LogCaptureFixture) -> None:
    assert_problem(r, 507, "data volume is full", "nothing was stored")
    assert str(services.settings.data_dir) not in r.text and "Errno" not in r.text
    assert "Traceback" not in caplog.text and any("data volume full" in m for m in caplog.messages)


def test_an_upload_meeting_a_full_volume_answers_507_and_keeps_nothing(
    client: TestClient, services: Services, outfit: dict, train_paths: list[Path], monkeypatch, caplog
) -> None:
    """The store's write fails with ENOSPC (its temporary file cannot be written)."""
    before = snapshot(services)

    def full(key: str, source: Path, *, move: bool = False):
        raise OSError(errno.ENOSPC, "No space left on device", str(source))

    monkeypatch.setattr(services.store, "put_file", full)
    with caplog.at_level(logging.INFO):
        r = _upload(client, outfit["id"], {"file": ("frame.npz", train_paths[0].read_bytes())})
    _assert_disk_full(r, services, caplog)
    assert_nothing_kept(services, before)


@needs_dev_full
def test_a_zip_member_that_cannot_be_extracted_for_want_of_space_is_not_blamed_on_the_zip(
    client: TestClient, services: Services, outfit: dict, train_paths: list[Path], monkeypatch, caplog
) -> None:
    """Unpacking a zip's member onto a full volume answered 422 "cannot be extracted ([Errno 28] ...)": the
    client's file was blamed and a path leaked. It is the volume's fault: 507."""
    real_open = builtins.open

    def open_on_a_full_volume(file, mode="r", *args, **kwargs):
        if "w" in mode and Path(file).name.startswith("member_"):
            return real_open(DEV_FULL, mode, *args, **kwargs)
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr(api.http.scan_intake, "open", open_on_a_full_volume, raising=False)
    before = snapshot(services)
    body = zip_bytes([(p.name, p.read_bytes()) for p in train_paths[:2]])
    with caplog.at_level(logging.INFO):
        r = _upload(client, outfit["id"], {"file": ("frames.zip", body)})
    _assert_disk_full(r, services, caplog)
    assert_nothing_kept(services, before)


def test_requests_with_the_database_down_answer_503_with_retry_after(make_services, caplog) -> None:
    services = make_services()  # open mode: the tenant's row is read from the database, keys mode reads the key
    broken = Services(services.settings, Database("postgresql+psycopg://postgres@127.0.0.1:1/none"), services.store)
    try:
        with client_for(broken, authorized=False) as c, caplog.at_level(logging.INFO):
            answers = [c.get("/v1/jobs"), c.post("/v1/subjects", json={"name": "x"}), c.get("/v1/jobs/job_x")]
    finally:
        broken.close()
    for r in answers:
        body = assert_problem(r, 503, "database is unavailable")
        assert r.headers["Retry-After"] == "5"
        assert "127.0.0.1" not in r.text and "psycopg" not in r.text.lower(), body
    assert "Traceback" not in caplog.text

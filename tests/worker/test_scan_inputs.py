"""The worker reads an outfit's uploaded scans as their upload validated them: a digest check and no
second validation. Scans uploaded before uploads kept their validation (migration 0003) are validated
once and recorded; a stored file that changed fails the job and says why."""

# ruff: noqa: F811 (pytest fixtures imported from routes_support)
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

import fite_core.template.inputs as template_inputs
from api.core.db.models import Job, Outfit, Scan, Subject
from api.core.services import Services
from fite_core.template.inputs import MIN_SCANS, OutfitScans, load_outfit_scans
from tests.api.routes_support import (  # noqa: F401 (fixtures)
    client_for,
    outfit_fixture,
    subject_fixture,
    train_paths_fixture,
)
from tests.service_fixtures import synth_root  # noqa: F401 (fixture)
from worker.inputs import outfit_scans, row, subject_model
from worker.progress import JobReporter
from worker.runner import JobContext, run_job


@pytest.fixture
def services(make_services) -> Services:
    return make_services(auth_mode="keys")


@pytest.fixture
def client(services: Services) -> Iterator[TestClient]:
    with client_for(services) as c:
        yield c


@pytest.fixture
def uploaded(client: TestClient, outfit: dict, train_paths: list[Path]) -> str:
    """The outfit's id, with the three training scans uploaded."""
    for path in train_paths:
        r = client.post(f"/v1/outfits/{outfit['id']}/scans", files={"file": (path.name, path.read_bytes())})
        assert r.status_code == 201, r.text
    return outfit["id"]


def context(services: Services, tmp_path: Path, outfit_id: str) -> JobContext:
    reporter = JobReporter(services.db, "job_test", 1.0, 10, 30.0)
    return JobContext(services, "job_test", "template", outfit_id, {}, reporter, tmp_path / "scratch", "local")


def load(ctx: JobContext) -> OutfitScans:
    """What the template and avatar tasks do with an outfit's scans."""
    outfit = row(ctx, Outfit, ctx.target_id, "outfit")
    body = subject_model(ctx, row(ctx, Subject, outfit.subject_id, "subject"))
    return outfit_scans(ctx, outfit, body, MIN_SCANS)


def scan_rows(services: Services, outfit_id: str) -> list[Scan]:
    with services.db.session() as s:
        rows = s.scalars(select(Scan).where(Scan.outfit_id == outfit_id).order_by(Scan.id)).all()
        for r in rows:
            s.expunge(r)
        return list(rows)


def counting(monkeypatch: pytest.MonkeyPatch, name: str) -> list[object]:
    """Calls of fite_core.template.inputs.``name`` (the real function still runs)."""
    calls: list[object] = []
    real = getattr(template_inputs, name)

    def spy(*args: object, **kwargs: object) -> object:
        calls.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(template_inputs, name, spy)
    return calls


def test_uploaded_scans_are_read_after_a_digest_check_only(
    services: Services, uploaded: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rows = scan_rows(services, uploaded)
    assert all(r.validated_sha256 == r.sha256 and r.validated_body for r in rows)
    validations, checks = counting(monkeypatch, "load_scan"), counting(monkeypatch, "check_scan")
    ctx = context(services, tmp_path, uploaded)
    scans = load(ctx)
    assert validations == [] and checks == [] and len(scans) == 3
    outfit = row(ctx, Outfit, uploaded, "outfit")
    again = load_outfit_scans(ctx.scratch / "outfits" / outfit.name, scans_body(ctx, outfit))
    assert len(validations) == 3  # the same files validated: the same arrays
    for a, b in zip(scans.scans, again.scans, strict=True):
        for name in ("pose", "transl", "vertices", "faces", "points", "normals"):
            assert getattr(a, name).dtype == getattr(b, name).dtype, name
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def scans_body(ctx: JobContext, outfit: Outfit):  # noqa: ANN201 (a fite_core BodyModel)
    return subject_model(ctx, row(ctx, Subject, outfit.subject_id, "subject"))


def test_a_scan_uploaded_before_validations_were_kept_is_validated_once(
    services: Services, uploaded: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with services.db.transaction() as s:
        for r in s.scalars(select(Scan).where(Scan.outfit_id == uploaded)):
            r.validated_sha256 = r.validated_body = None  # as migration 0003 leaves older rows
    checks = counting(monkeypatch, "check_scan")
    ctx = context(services, tmp_path, uploaded)
    assert len(load(ctx)) == 3 and len(checks) == 3
    fingerprint = scans_body(ctx, row(ctx, Outfit, uploaded, "outfit")).fingerprint()
    rows = scan_rows(services, uploaded)
    assert all(r.validated_sha256 == r.sha256 and r.validated_body == fingerprint for r in rows)
    assert len(load(ctx)) == 3 and len(checks) == 3  # not again


def test_a_stored_scan_that_changed_fails_the_job_and_says_which(
    services: Services, uploaded: str, train_paths: list[Path]
) -> None:
    changed = scan_rows(services, uploaded)[1]
    path = services.store.local_path(changed.key)
    with np.load(train_paths[0]) as data:
        arrays = dict(data)
    path.unlink()  # a new file under the store's name (the stored blob is read-only)
    np.savez(path, **{**arrays, "transl": arrays["transl"] + 0.01})
    with services.db.transaction() as s:
        job = Job(tenant_id="local", kind="template", target_id=uploaded, params={})
        s.add(job)
        s.flush()
        job_id = job.id
    run_job(services, job_id, lambda ctx: {"scans": len(load(ctx))})
    with services.db.session() as s:
        done = s.get(Job, job_id)
        assert done.state == "failed" and done.error_what == "the job's inputs were refused", done.error_why
        assert changed.id in done.error_why and "SHA-256" in done.error_why and "changed" in done.error_why

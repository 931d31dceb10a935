"""The registration task (worker/tasks/register.py) on bare scans of a `fite synth` subject: each scan
gets its fit (``registered``, residuals kept) in a FITE scan file that training reads after a digest
check, a point set is reconstructed (its repairs say so), the subject gets its shape, the bare files
go; then the template job's 409 is gone."""

# ruff: noqa: F811 (pytest fixtures imported from routes_support)
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.core.db.models import Job, Scan, Subject
from api.core.services import Services
from fite_core.data import load_validated_scan, points_ply_bytes
from fite_core.data.axes import Z_UP_TO_Y_UP
from tests.api.routes_support import (  # noqa: F401 (fixtures)
    client_for,
    mesh_bytes,
    outfit_fixture,
    read_arrays,
    stored_files,
    subject_fixture,
    train_paths_fixture,
)
from tests.service_fixtures import synth_root  # noqa: F401 (fixture)
from worker.runner import run_job
from worker.tasks.register import run_register, within_shape_space


@pytest.fixture
def services(make_services) -> Services:
    return make_services(auth_mode="keys")


@pytest.fixture
def client(services: Services) -> Iterator[TestClient]:
    with client_for(services) as c:
        yield c


def upload(client: TestClient, outfit_id: str, name: str, body: bytes, **data: str) -> dict:
    r = client.post(f"/v1/outfits/{outfit_id}/scans", files={"mesh": (name, body)}, data=data or None)
    assert r.status_code == 201, r.text
    return r.json()["scans"][0]


@pytest.mark.slow
def test_registration_job_fits_bare_meshes_and_a_point_scan(
    client: TestClient, services: Services, subject: dict, outfit: dict, train_paths: list[Path]
) -> None:
    frames = [read_arrays(p) for p in train_paths]
    z_mm = {**frames[0], "scan_v": frames[0]["scan_v"] @ Z_UP_TO_Y_UP * 1000.0}
    bare = [
        upload(client, outfit["id"], "a.ply", mesh_bytes(z_mm, "ply"), units="mm", up="z"),
        upload(client, outfit["id"], "b.obj", mesh_bytes(frames[1], "obj")),
        upload(client, outfit["id"], "c.ply", points_ply_bytes(frames[2]["scan_pc"], frames[2]["scan_n"])),
    ]
    bare_keys = {f for f in stored_files(services) if f.startswith("scans/")}
    r = client.post(f"/v1/subjects/{subject['id']}/registration-jobs", json={"preset": "fast"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]

    run_job(services, job_id, run_register)

    with services.db.session() as s:
        job = s.get(Job, job_id)
        assert job.state == "succeeded", (job.error_what, job.error_why)
        assert sorted(job.result["registered"]) == sorted(b["id"] for b in bare)
        assert job.result["shape_fitted"] is True
        betas = s.get(Subject, subject["id"]).betas
        assert betas and len(betas) == len(job.result["betas"])
        rows = {b["id"]: s.get(Scan, b["id"]) for b in bare}
        for row in rows.values():
            s.expunge(row)
    for b in bare:
        row = rows[b["id"]]
        assert row.fit == "registered" and row.fit_residuals is not None
        assert row.fit_residuals["scan_to_body_median_mm"] < 60.0, row.fit_residuals
        assert row.key not in bare_keys
        scan = load_validated_scan(services.store.local_path(row.key), row.sha256)  # a FITE scan with its fit
        assert scan.pose.shape == (72,) and np.isfinite(scan.pose).all()
        got = client.get(f"/v1/scans/{row.id}").json()
        assert got["fit"] == "registered" and got["residuals"]["steps"] > 0
    true_transl = frames[1]["transl"]
    fitted_b = load_validated_scan(services.store.local_path(rows[bare[1]["id"]].key), rows[bare[1]["id"]].sha256)
    assert np.linalg.norm(fitted_b.transl - true_transl) < 0.1  # the body found where the scan stands
    point_row = rows[bare[2]["id"]]
    assert any("screened Poisson" in r for r in point_row.summary["repairs"]), point_row.summary
    assert point_row.summary["faces"] > 0 and "interpolated_fraction" in point_row.fit_residuals
    assert not bare_keys & stored_files(services)  # the bare files went with their last reference
    r = client.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={"preset": "tiny"})
    assert r.status_code == 202, r.text  # no scan without a fit any more
    r = client.post(f"/v1/subjects/{subject['id']}/registration-jobs", json={})
    assert r.status_code == 409


def test_fitted_betas_are_kept_in_the_bodys_shape_space() -> None:
    """The fit may leave the body's range (a subject's betas must lie in it): clipped, and said which."""
    assert within_shape_space([0.5, -2.26, 3.0], 2.0) == ([0.5, -2.0, 2.0], [1, 2])
    assert within_shape_space([0.5, -2.26], None) == ([0.5, -2.26], [])

"""Scans uploaded without fits (issue 20 item 4): a mesh alone, or a PLY of points with normals and no
faces, in declared units and up axis, is stored as a bare scan with ``fit: none``; template, avatar
and fit-scan jobs over such scans answer 409 naming them; a registration job over a subject's bare
scans is accepted (the worker's part: tests/worker/test_register_task.py)."""

# ruff: noqa: F811 (pytest fixtures imported from routes_support)
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.core.db.models import Job, Scan
from api.core.services import Services
from fite_core.data import points_ply_bytes
from fite_core.data.axes import Z_UP_TO_Y_UP
from tests.api.routes_support import (  # noqa: F401
    add_avatar,
    assert_nothing_kept,
    assert_problem,
    base_scan_fixture,
    fit_json,
    hole_faces,
    mesh_bytes,
    outfit_fixture,
    read_arrays,
    snapshot,
    subject_fixture,
    train_paths_fixture,
)


def upload(client: TestClient, outfit_id: str, files: dict, **data: str):
    return client.post(f"/v1/outfits/{outfit_id}/scans", files=files, data=data or None)


def z_up_mm(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The scan's mesh as a Z-up scanner in millimetres would give it."""
    return {**arrays, "scan_v": arrays["scan_v"] @ Z_UP_TO_Y_UP * 1000.0}


def stored(services: Services, scan_id: str) -> dict[str, np.ndarray]:
    with services.db.session() as s:
        return read_arrays(services.store.local_path(s.get(Scan, scan_id).key))


def bare_mesh(client: TestClient, outfit_id: str, arrays: dict[str, np.ndarray], name: str = "bare.ply") -> dict:
    r = upload(client, outfit_id, {"mesh": (name, mesh_bytes(arrays, "ply"))})
    assert r.status_code == 201, r.text
    return r.json()["scans"][0]


def test_a_mesh_without_a_fit_is_stored_in_its_declared_units_and_axes(
    client: TestClient, services: Services, outfit: dict, base_scan: dict
) -> None:
    r = upload(
        client, outfit["id"], {"mesh": ("scanner.ply", mesh_bytes(z_up_mm(base_scan), "ply"))}, units="mm", up="z"
    )
    assert r.status_code == 201, r.text
    (scan,) = r.json()["scans"]
    assert (scan["fit"], scan["residuals"]) == ("none", None)
    summary = scan["summary"]
    assert (summary["kind"], summary["units"], summary["up"]) == ("mesh", "mm", "z")
    assert summary["vertices"] == len(base_scan["scan_v"]) and summary["points"] == 20_000
    arrays = stored(services, scan["id"])
    assert sorted(arrays) == ["scan_f", "scan_n", "scan_pc", "scan_v"]  # no fit in the file
    np.testing.assert_allclose(arrays["scan_v"], base_scan["scan_v"], atol=1e-5)  # back in metres, Y up
    assert client.get(f"/v1/scans/{scan['id']}").json()["fit"] == "none"


def test_a_point_set_without_faces_is_accepted_as_a_bare_point_scan(
    client: TestClient, services: Services, outfit: dict, base_scan: dict
) -> None:
    body = points_ply_bytes(base_scan["scan_pc"], base_scan["scan_n"])
    r = upload(client, outfit["id"], {"mesh": ("depth.ply", body)})
    assert r.status_code == 201, r.text
    (scan,) = r.json()["scans"]
    assert scan["fit"] == "none"
    assert scan["summary"]["kind"] == "points" and scan["summary"]["faces"] == 0
    assert scan["summary"]["points"] == len(base_scan["scan_pc"])
    assert sorted(stored(services, scan["id"])) == ["scan_n", "scan_pc"]  # not reconstructed at upload


def test_a_scan_with_its_fit_says_so(client: TestClient, outfit: dict, base_scan: dict) -> None:
    files = {"mesh": ("m.ply", mesh_bytes(base_scan, "ply")), "fit": ("f.json", fit_json(base_scan))}
    r = upload(client, outfit["id"], files)
    assert r.status_code == 201, r.text
    assert r.json()["scans"][0]["fit"] == "uploaded"


REFUSALS = {
    "metres declared as millimetres": (
        lambda s: {"mesh": ("m.ply", mesh_bytes(s, "ply"))},
        {"units": "mm"},
        ("read as mm",),
    ),
    "unknown units": (lambda s: {"mesh": ("m.ply", mesh_bytes(s, "ply"))}, {"units": "inch"}, ("units 'inch'",)),
    "unknown up axis": (lambda s: {"mesh": ("m.ply", mesh_bytes(s, "ply"))}, {"up": "x"}, ("up 'x'",)),
    "units with a fit": (
        lambda s: {"mesh": ("m.ply", mesh_bytes(s, "ply")), "fit": ("f.json", fit_json(s))},
        {"units": "m"},
        ("['units'] sent with a fit",),
    ),
    "an open mesh alone": (
        lambda s: {"mesh": ("open.ply", mesh_bytes({**s, "scan_f": hole_faces(s)}, "ply"))},
        {},
        ("open.ply", "watertight"),
    ),
    "points without normals": (
        lambda s: {
            "mesh": (
                "pts.ply",
                b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                b"property float z\nend_header\n0 0 0\n",
            )
        },  # fmt: skip
        {},
        ("pts.ply",),
    ),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_a_refused_bare_upload_keeps_nothing(
    client: TestClient, services: Services, outfit: dict, base_scan: dict, case: str
) -> None:
    make, data, needles = REFUSALS[case]
    before = snapshot(services)
    assert_problem(upload(client, outfit["id"], make(base_scan), **data), 422, *needles)
    assert_nothing_kept(services, before)


@pytest.fixture
def mixed(client: TestClient, outfit: dict, train_paths: list[Path], base_scan: dict) -> str:
    """The outfit's id, with two scans uploaded with fits and one without; returns the bare one's id."""
    for path in train_paths[:2]:
        assert upload(client, outfit["id"], {"file": (path.name, path.read_bytes())}).status_code == 201
    return bare_mesh(client, outfit["id"], base_scan)["id"]


def test_template_job_over_a_scan_without_a_fit_is_409_naming_it(
    client: TestClient, services: Services, subject: dict, outfit: dict, mixed: str
) -> None:
    before = snapshot(services)
    r = client.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={"preset": "tiny"})
    body = assert_problem(r, 409, mixed, "no fit")
    assert f"/v1/subjects/{subject['id']}/registration-jobs" in body["accepted"]
    assert snapshot(services) == before


def test_avatar_job_over_a_scan_without_a_fit_is_409_naming_it(
    client: TestClient, subject: dict, outfit: dict, mixed: str
) -> None:
    r = client.post("/v1/avatars", json={"subject_id": subject["id"], "outfit_ids": [outfit["id"]], "baseline": "pop"})
    assert_problem(r, 409, mixed, "no fit")


def test_fit_scan_job_on_a_scan_without_a_fit_is_409_naming_it(
    client: TestClient, services: Services, subject: dict, outfit: dict, mixed: str
) -> None:
    avatar_id, _ = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    r = client.post(f"/v1/avatars/{avatar_id}/fit-scan-jobs", json={"scan_id": mixed, "outfit": "skirt", "name": "new"})
    assert_problem(r, 409, mixed, "no fit")


def test_test_split_scans_without_fits_do_not_block_a_template_job(
    client: TestClient, outfit: dict, train_paths: list[Path], base_scan: dict
) -> None:
    for path in train_paths[:2]:
        assert upload(client, outfit["id"], {"file": (path.name, path.read_bytes())}).status_code == 201
    r = upload(client, outfit["id"], {"mesh": ("t.ply", mesh_bytes(base_scan, "ply"))}, split="test")
    assert r.status_code == 201, r.text
    assert client.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={"preset": "tiny"}).status_code == 202


def test_registration_job_takes_the_subjects_scans_without_fits(
    client: TestClient, services: Services, subject: dict, outfit: dict, mixed: str
) -> None:
    url = f"/v1/subjects/{subject['id']}/registration-jobs"
    r = client.post(url, json={"preset": "fast", "calibration": mixed})
    assert r.status_code == 202, r.text
    job = r.json()
    assert (job["kind"], job["target_id"], job["state"]) == ("register", subject["id"], "queued")
    with services.db.session() as s:
        row = s.get(Job, job["id"])
        assert row.params["scan_ids"] == [mixed] and row.params["preset"] == "fast"
    assert_problem(client.post(url, json={}), 409, "not finished")  # one at a time per subject


def test_registration_job_refusals(client: TestClient, subject: dict, outfit: dict, mixed: str) -> None:
    url = f"/v1/subjects/{subject['id']}/registration-jobs"
    assert_problem(client.post(url, json={"calibration": "scn_nope"}), 422, "calibration scan 'scn_nope'")
    assert client.post(url, json={"preset": "paper"}).status_code == 422
    other = client.post("/v1/subjects", json={"name": "bob"}).json()
    assert_problem(client.post(f"/v1/subjects/{other['id']}/registration-jobs", json={}), 409, "no scan without a fit")
    assert_problem(client.post("/v1/subjects/sub_nope/registration-jobs", json={}), 404, accepted=False)


def test_the_python_client_uploads_lists_and_registers_bare_scans(
    client: TestClient, subject: dict, outfit: dict, base_scan: dict, tmp_path: Path
) -> None:
    """api/client.py's methods for scans without fits, over the app in this process (TestClient's transport)."""
    from api.client import FiteClient, FiteError

    path = tmp_path / "scanner.ply"
    path.write_bytes(mesh_bytes(z_up_mm(base_scan), "ply"))
    key = client.headers["Authorization"].removeprefix("Bearer ")
    fc = FiteClient(str(client.base_url), transport=client._transport, api_key=key)  # the app, no socket
    (scan,) = fc.upload_bare_scan(outfit["id"], path, units="mm", up="z")
    assert (scan["fit"], scan["summary"]["units"], scan["summary"]["up"]) == ("none", "mm", "z")
    listed = fc.scans(outfit["id"], split="train")
    assert scan["id"] in [s["id"] for s in listed] and {s["id"]: s["fit"] for s in listed}[scan["id"]] == "none"
    job = fc.start_registration(subject["id"], preset="fast", calibration=scan["id"])
    assert (job["kind"], job["state"], job["target_id"]) == ("register", "queued", subject["id"])
    with pytest.raises(FiteError) as refused:
        fc.start_registration(subject["id"], preset="fast")
    assert refused.value.status == 409 and "not finished" in refused.value.problem["detail"]

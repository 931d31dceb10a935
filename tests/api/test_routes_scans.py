"""Scan uploads (FITE npz, zip of npz frames, PLY/OBJ mesh + fit), validated against the subject's body
before anything is kept; listing, reading and deleting scans (content-addressed blobs)."""

from __future__ import annotations

import hashlib
import io
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.core.db.models import Scan
from api.core.services import Services
from tests.api.routes_support import (  # noqa: F401
    assert_nothing_kept,
    assert_problem,
    base_scan_fixture,
    client_for,
    count,
    fit_json,
    hole_faces,
    mesh_bytes,
    npz_bytes,
    outfit_fixture,
    snapshot,
    stored_files,
    subject_fixture,
    train_paths_fixture,
    zip_bytes,
)

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)


def upload(client: TestClient, outfit_id: str, files: dict, **data: str):
    return client.post(f"/v1/outfits/{outfit_id}/scans", files=files, data=data or None)


def stored_sha(services: Services, scan_id: str) -> tuple[str, str]:
    with services.db.session() as s:
        row = s.get(Scan, scan_id)
        path = services.store.local_path(row.key)
        return row.key, hashlib.sha256(path.read_bytes()).hexdigest()


# ---- valid uploads -----------------------------------------------------------------------------


@BOTH_DATABASES
def test_upload_one_scan_npz(client: TestClient, services: Services, outfit: dict, train_paths: list[Path]) -> None:
    r = upload(client, outfit["id"], {"file": ("frame_0000.npz", train_paths[0].read_bytes())})
    assert r.status_code == 201, r.text
    (scan,) = r.json()["scans"]
    assert scan["id"].startswith("scn_") and scan["outfit_id"] == outfit["id"]
    assert (scan["filename"], scan["split"]) == ("frame_0000.npz", "train")
    assert scan["summary"] == {"vertices": 20160, "faces": 40332, "points": 20000, "repairs": []}
    key, sha = stored_sha(services, scan["id"])
    assert scan["sha256"] == sha and key == f"scans/{sha[:2]}/{sha}.npz"
    assert scan["size"] == services.store.size(key)
    got = client.get(f"/v1/scans/{scan['id']}")
    assert got.status_code == 200 and got.json() == scan
    assert client.get(f"/v1/outfits/{outfit['id']}").json()["train_scans"] == 1
    assert not any(services.settings.upload_dir.iterdir())


def test_upload_a_zip_of_the_training_scans(
    client: TestClient, services: Services, outfit: dict, train_paths: list[Path]
) -> None:
    body = zip_bytes([(f"session/{p.name}", p.read_bytes()) for p in reversed(train_paths)])
    r = upload(client, outfit["id"], {"file": ("skirt.zip", body)})
    assert r.status_code == 201, r.text
    scans = r.json()["scans"]
    assert [s["filename"] for s in scans] == [p.name for p in train_paths]
    assert len({s["sha256"] for s in scans}) == 3
    assert client.get(f"/v1/outfits/{outfit['id']}").json()["train_scans"] == 3
    listed = client.get(f"/v1/outfits/{outfit['id']}/scans").json()
    assert listed["total"] == 3 and {s["id"] for s in listed["items"]} == {s["id"] for s in scans}
    assert len(stored_files(services)) == 3


@pytest.mark.parametrize("mesh_type", ["ply", "obj"])
def test_upload_a_mesh_with_a_json_fit(
    client: TestClient, services: Services, outfit: dict, base_scan: dict, mesh_type: str
) -> None:
    files = {"mesh": (f"scan.{mesh_type}", mesh_bytes(base_scan, mesh_type)), "fit": ("scan.json", fit_json(base_scan))}
    r = upload(client, outfit["id"], files, split="test")
    assert r.status_code == 201, r.text
    (scan,) = r.json()["scans"]
    assert (scan["filename"], scan["split"]) == (f"scan.{mesh_type}", "test")
    assert scan["summary"]["points"] == 20000 and scan["summary"]["faces"] == len(base_scan["scan_f"])
    # stored as a normalised FITE scan npz that carries the fit
    with np.load(services.store.local_path(stored_sha(services, scan["id"])[0])) as d:
        assert set(d.files) >= {"pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n"}
        np.testing.assert_allclose(d["pose"], base_scan["pose"], atol=1e-6)
        np.testing.assert_allclose(d["transl"], base_scan["transl"], atol=1e-6)
    counts = client.get(f"/v1/outfits/{outfit['id']}").json()
    assert (counts["train_scans"], counts["test_scans"]) == (0, 1)
    assert client.get(f"/v1/outfits/{outfit['id']}/scans", params={"split": "test"}).json()["total"] == 1
    assert client.get(f"/v1/outfits/{outfit['id']}/scans", params={"split": "train"}).json()["total"] == 0
    assert_problem(client.get(f"/v1/outfits/{outfit['id']}/scans", params={"split": "val"}), 422, "split")


def test_upload_a_mesh_with_an_npz_fit(client: TestClient, outfit: dict, base_scan: dict) -> None:
    buf = io.BytesIO()
    np.savez(buf, pose=base_scan["pose"], transl=base_scan["transl"])
    files = {"mesh": ("scan.ply", mesh_bytes(base_scan, "ply")), "fit": ("fit.npz", buf.getvalue())}
    r = upload(client, outfit["id"], files)
    assert r.status_code == 201, r.text


def _count_reads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The names of the files fite_core.data reads as npz or JSON (scan and fit readers), in order."""
    import fite_core.data.fit as fit_module
    import fite_core.data.scan as scan_module

    reads: list[str] = []

    def counting(module: object, name: str) -> None:
        real = getattr(module, name)

        def read(path: object, *args: object, **kwargs: object) -> object:
            reads.append(Path(str(path)).name)
            return real(path, *args, **kwargs)

        monkeypatch.setattr(module, name, read)

    counting(scan_module, "read_npz")
    counting(fit_module, "read_npz")
    counting(fit_module, "read_json")
    return reads


def test_each_uploaded_file_is_read_once_and_stored_with_its_validation(
    client: TestClient, services: Services, outfit: dict, subject: dict, base_scan: dict, monkeypatch
) -> None:
    from api.core.bodies import subject_body

    reads = _count_reads(monkeypatch)
    r = upload(client, outfit["id"], {"file": ("one.npz", npz_bytes(base_scan, betas=np.zeros(10)))})
    assert r.status_code == 201, r.text
    assert reads == ["file.npz"]  # the scan and its betas in one read
    reads.clear()
    files = {"mesh": ("scan.ply", mesh_bytes(base_scan, "ply")), "fit": ("scan.json", fit_json(base_scan))}
    assert upload(client, outfit["id"], files).status_code == 201
    assert reads == ["fit.json"]  # the fit (and its betas) once; the mesh by the mesh reader
    body = subject_body(services.settings, subject["body"], subject.get("betas")).fingerprint()
    with services.db.session() as s:
        rows = s.query(Scan).filter(Scan.outfit_id == outfit["id"]).all()
        assert len(rows) == 2 and all(row.validated_sha256 == row.sha256 for row in rows)
        assert {row.validated_body for row in rows} == {body}


def test_a_small_hole_is_repaired_and_said(client: TestClient, outfit: dict, base_scan: dict) -> None:
    r = upload(client, outfit["id"], {"file": ("holey.npz", npz_bytes(base_scan, scan_f=base_scan["scan_f"][:-3]))})
    assert r.status_code == 201, r.text
    assert r.json()["scans"][0]["summary"]["repairs"] == ["filled 1 small hole(s)"]


def test_the_same_content_is_stored_once(
    client: TestClient, services: Services, outfit: dict, subject: dict, train_paths: list[Path]
) -> None:
    data = train_paths[1].read_bytes()
    first = upload(client, outfit["id"], {"file": ("a.npz", data)}).json()["scans"][0]
    other = client.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "dress"}).json()
    second = upload(client, other["id"], {"file": ("b.npz", data)}, split="test").json()["scans"][0]
    assert first["id"] != second["id"] and first["sha256"] == second["sha256"]
    key_a, _ = stored_sha(services, first["id"])
    key_b, _ = stored_sha(services, second["id"])
    assert key_a == key_b and stored_files(services) == {key_a}
    # deleting one scan keeps the other's blob; deleting the last one removes it
    assert client.delete(f"/v1/scans/{first['id']}").status_code == 204
    assert_problem(client.get(f"/v1/scans/{first['id']}"), 404, "no scan")
    assert services.store.exists(key_b) and client.get(f"/v1/scans/{second['id']}").status_code == 200
    assert client.delete(f"/v1/scans/{second['id']}").status_code == 204
    assert stored_files(services) == set()
    assert_problem(client.delete(f"/v1/scans/{second['id']}"), 404, "no scan")


def test_scan_pages(client: TestClient, outfit: dict, train_paths: list[Path]) -> None:
    body = zip_bytes([(p.name, p.read_bytes()) for p in train_paths])
    upload(client, outfit["id"], {"file": ("all.zip", body)})
    page = client.get(f"/v1/outfits/{outfit['id']}/scans", params={"limit": 2}).json()
    assert (page["total"], len(page["items"]), page["next_offset"]) == (3, 2, 2)
    rest = client.get(f"/v1/outfits/{outfit['id']}/scans", params={"limit": 2, "offset": 2}).json()
    assert len(rest["items"]) == 1 and rest["next_offset"] is None
    assert {s["id"] for s in page["items"] + rest["items"]} == {
        s["id"] for s in client.get(f"/v1/outfits/{outfit['id']}/scans").json()["items"]
    }


# ---- refusals: a 4xx problem that says what is wrong, and nothing kept ---------------------------

Files = Callable[[dict, list[Path]], dict]


def _pickled(scan: dict, paths: list[Path]) -> dict:
    buf = io.BytesIO()
    # under a key a scan may hold (an unknown key is refused before its header is read)
    np.savez(buf, **{**scan, "betas": np.array([{"run": "rm -rf /"}], dtype=object)})
    return {"file": ("pickled.npz", buf.getvalue())}


def _nan(scan: dict, paths: list[Path]) -> dict:
    v = scan["scan_v"].copy()
    v[10, 0] = np.nan
    return {"file": ("nan.npz", npz_bytes(scan, scan_v=v))}


def _far(scan: dict, paths: list[Path]) -> dict:
    return {"file": ("far.npz", npz_bytes(scan, transl=scan["transl"] + np.float32([5.0, 0.0, 0.0])))}


def _zip_one_bad(scan: dict, paths: list[Path]) -> dict:
    members = [(p.name, p.read_bytes()) for p in paths[:2]] + [
        ("frame_9999.npz", npz_bytes(scan, pose=scan["pose"][:69]))
    ]
    return {"file": ("frames.zip", zip_bytes(members))}


REFUSALS: dict[str, tuple[Files, int, tuple[str, ...]]] = {
    "garbage bytes as npz": (lambda s, p: {"file": ("scan.npz", b"\x00not a zip\xff" * 64)}, 422, ("scan.npz", "npz")),
    "pickled object array": (_pickled, 422, ("pickled.npz", "object array", "never loaded")),
    "missing scan keys": (
        lambda s, p: {"file": ("m.npz", npz_bytes(s, scan_n=None, scan_pc=None))},
        422,
        ("m.npz", "missing keys", "scan_n"),
    ),
    "pose of 69 values": (lambda s, p: {"file": ("p.npz", npz_bytes(s, pose=s["pose"][:69]))}, 422, ("69 values",)),
    "NaN in scan_v": (_nan, 422, ("nan.npz", "nan")),
    "non-closed mesh": (
        lambda s, p: {"file": ("open.npz", npz_bytes(s, scan_f=hole_faces(s)))},
        422,
        ("open.npz", "not watertight"),
    ),
    "scan far from the body": (_far, 422, ("far.npz", "from the body", "fit does not match")),
    "fit without a mesh": (lambda s, p: {"fit": ("f.json", fit_json(s))}, 422, ("fit",)),
    "malformed fit JSON": (
        lambda s, p: {"mesh": ("m.ply", mesh_bytes(s, "ply")), "fit": ("f.json", b'{"pose": [0.0, 0.1')},
        422,
        ("f.json", "json"),
    ),
    "fit of 69 pose values": (
        lambda s, p: {
            "mesh": ("m.ply", mesh_bytes(s, "ply")),
            "fit": ("f.json", fit_json({**s, "pose": s["pose"][:69]})),
        },
        422,
        ("f.json", "69"),
    ),
    "fit with betas on a subject without": (
        lambda s, p: {"mesh": ("m.obj", mesh_bytes(s, "obj")), "fit": ("f.json", fit_json(s, betas=[1.0, 0.5]))},
        422,
        ("f.json", "betas differ"),
    ),
    "a .txt file": (lambda s, p: {"file": ("notes.txt", b"a scan, honestly")}, 422, ("notes.txt", ".txt")),
    "a mesh of the wrong type": (
        lambda s, p: {"mesh": ("m.stl", b"solid x"), "fit": ("f.json", fit_json(s))},
        422,
        ("m.stl",),
    ),
    "file and mesh at once": (
        lambda s, p: {"file": ("a.npz", p[0].read_bytes()), "mesh": ("m.ply", b"ply"), "fit": ("f.json", b"{}")},
        422,
        ("both",),
    ),
    "nothing sent": (lambda s, p: {"split": (None, "train")}, 422, ("upload holds",)),
    "an unknown form field": (lambda s, p: {"scan": ("a.npz", p[0].read_bytes())}, 422, ("unknown form field 'scan'",)),
    "zip with one bad member": (_zip_one_bad, 422, ("frame_9999.npz", "69 values")),
    "zip holding a non-npz file": (
        lambda s, p: {"file": ("z.zip", zip_bytes([(p[0].name, p[0].read_bytes()), ("readme.txt", b"hi")]))},
        422,
        ("readme.txt", "not .npz"),
    ),
    "zip holding nothing": (lambda s, p: {"file": ("z.zip", zip_bytes([]))}, 422, ("no .npz",)),
    "broken zip": (lambda s, p: {"file": ("z.zip", b"PK\x03\x04 broken")}, 422, ("zip",)),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_refused_upload_keeps_nothing(
    client: TestClient, services: Services, outfit: dict, base_scan: dict, train_paths: list[Path], case: str
) -> None:
    make, status, needles = REFUSALS[case]
    before = snapshot(services)
    r = upload(client, outfit["id"], make(base_scan, train_paths))
    body = assert_problem(r, status, *needles)
    assert "/tmp" not in body["detail"] and str(services.settings.data_dir) not in body["detail"]
    assert_nothing_kept(services, before)


@BOTH_DATABASES
def test_refusal_after_a_good_upload_keeps_the_good_one(
    client: TestClient, services: Services, outfit: dict, base_scan: dict, train_paths: list[Path]
) -> None:
    assert upload(client, outfit["id"], {"file": ("good.npz", train_paths[2].read_bytes())}).status_code == 201
    before = snapshot(services)
    assert before["Scan"] == 1 and len(before["files"]) == 1
    assert_problem(upload(client, outfit["id"], _zip_one_bad(base_scan, train_paths)), 422, "69 values")
    assert_nothing_kept(services, before)


def test_bad_split_keeps_nothing(client: TestClient, services: Services, outfit: dict, train_paths) -> None:
    before = snapshot(services)
    r = upload(client, outfit["id"], {"file": ("a.npz", train_paths[0].read_bytes())}, split="validation")
    assert_problem(r, 422, "split 'validation'")
    assert_nothing_kept(services, before)


def test_zip_entry_with_a_parent_path_writes_nothing_outside(
    client: TestClient, services: Services, outfit: dict, train_paths: list[Path], tmp_path: Path
) -> None:
    body = zip_bytes(
        [("../evil.npz", train_paths[0].read_bytes()), ("../../../evil2.npz", train_paths[1].read_bytes())]
    )
    before = {p for p in tmp_path.parent.rglob("*") if p.is_file()}
    r = upload(client, outfit["id"], {"file": ("evil.zip", body)})
    assert_problem(r, 422, "escape")
    assert {p for p in tmp_path.parent.rglob("*") if p.is_file()} - before == set()
    assert not any(p.name.startswith("evil") for p in tmp_path.parent.rglob("*"))
    assert not any(services.settings.upload_dir.iterdir())


def test_upload_over_the_size_limit_is_413(make_services, train_paths: list[Path]) -> None:
    services = make_services(upload_limit_mb=0.5)
    with client_for(services) as c:
        sub = c.post("/v1/subjects", json={"name": "a"}).json()
        out = c.post(f"/v1/subjects/{sub['id']}/outfits", json={"name": "skirt"}).json()
        before = snapshot(services)
        data = train_paths[0].read_bytes()
        assert len(data) > 0.5 * 1024 * 1024
        body = assert_problem(upload(c, out["id"], {"file": ("big.npz", data)}), 413, "over the limit")
        assert str(int(0.5 * 1024 * 1024)) in body["accepted"]
        assert_nothing_kept(services, before)
        # a body without a declared length is cut off as it arrives
        chunks = iter([b"--x\r\n", b"Content-Disposition: form-data; name=file; filename=a.npz\r\n\r\n", data])
        r = c.post(
            f"/v1/outfits/{out['id']}/scans",
            content=chunks,
            headers={"content-type": "multipart/form-data; boundary=x"},
        )
        assert_problem(r, 413, "over the limit")
        assert_nothing_kept(services, before)


def test_upload_with_a_json_body_is_415(client: TestClient, services: Services, outfit: dict) -> None:
    before = snapshot(services)
    r = client.post(f"/v1/outfits/{outfit['id']}/scans", json={"file": "scan.npz"})
    assert_problem(r, 415, "application/json")
    assert_nothing_kept(services, before)

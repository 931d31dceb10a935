"""Helpers and fixtures shared by the route tests (tests/api/test_routes_*.py); no tests here.

- problem answers: :func:`assert_problem` (status, ``application/problem+json``, ``detail``, ``accepted``);
- upload bodies made from `fite synth` scans (npz, zip, PLY/OBJ mesh + JSON fit) and their broken variants;
- rows and files of trained resources written straight through ``services.db`` / ``services.store``
  (no worker runs in these tests): a template, a trained avatar, an animation with real PLY frames;
- what the queue (the Redis lists ``train`` and ``animate``) and the store hold.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from api.core.blobs import hold_blobs
from api.core.db.models import Animation, Artefact, Avatar, Job, Outfit, Scan, Subject
from api.core.services import Services
from api.http.app import create_app
from tests.service_fixtures import auth_headers

PROBLEM_JSON = "application/problem+json"


# ---- answers -----------------------------------------------------------------------------------


def assert_problem(response: Any, status: int, *needles: str, accepted: bool = True) -> dict[str, Any]:
    """A problem+json answer with ``status`` whose ``detail`` holds every needle (case-insensitive)."""
    assert response.status_code == status, (response.status_code, response.text[:800])
    assert response.headers["content-type"].startswith(PROBLEM_JSON), response.headers["content-type"]
    body = response.json()
    assert body["status"] == status
    assert isinstance(body.get("detail"), str) and body["detail"].strip(), body
    if accepted:
        assert isinstance(body.get("accepted"), str) and body["accepted"].strip(), body
    for needle in needles:
        assert needle.lower() in body["detail"].lower(), (needle, body["detail"])
    return body


def assert_field_named(response: Any, field: str) -> dict[str, Any]:
    """A 422 refusal that names ``field`` in ``detail`` and as a field: in ``errors`` (a schema refusal)
    or as the problem's ``field`` (a check of the service's own, e.g. the webhook URL's egress rules)."""
    body = assert_problem(response, 422, field)
    if "errors" not in body:
        assert body.get("field") == field, body
        return body
    assert any(e["field"].split(".")[-len(field.split(".")) :] == field.split(".") for e in body["errors"]), body
    return body


@contextmanager
def client_for(services: Services, authorized: bool = True) -> Iterator[TestClient]:
    """A client of an app on ``services`` (with a key of the tenant ``local`` in keys mode, unless not
    ``authorized``: for probes of a broken database, where no key can be made)."""
    headers = auth_headers(services) if authorized else {}
    with TestClient(create_app(services=services), raise_server_exceptions=False, headers=headers) as c:
        yield c


# ---- upload bodies -----------------------------------------------------------------------------


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as d:
        return {k: d[k] for k in d.files}


def npz_bytes(arrays: dict[str, np.ndarray], **changes: Any) -> bytes:
    """``arrays`` as npz bytes, with keys replaced (or dropped, for a value of None)."""
    out = dict(arrays)
    for key, value in changes.items():
        if value is None:
            out.pop(key, None)
        else:
            out[key] = value
    buf = io.BytesIO()
    np.savez(buf, **out)
    return buf.getvalue()


def zip_bytes(members: list[tuple[str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members:
            zf.writestr(name, data)
    return buf.getvalue()


def mesh_bytes(arrays: dict[str, np.ndarray], file_type: str) -> bytes:
    """The scan's closed mesh (scan_v, scan_f) as a PLY or OBJ file, written by trimesh."""
    import trimesh

    data = trimesh.Trimesh(arrays["scan_v"], arrays["scan_f"], process=False).export(file_type=file_type)
    return data.encode() if isinstance(data, str) else data


def fit_json(arrays: dict[str, np.ndarray], **extra: Any) -> bytes:
    return json.dumps({"pose": arrays["pose"].tolist(), "transl": arrays["transl"].tolist(), **extra}).encode()


def poses_json(frames: int, fps: float = 30.0) -> bytes:
    """A JSON pose sequence: ``frames`` poses (a gentle arm swing) with translations."""
    poses = np.zeros((frames, 72))
    poses[:, 16 * 3 + 2] = np.linspace(-0.5, 0.5, frames)
    transl = np.zeros((frames, 3))
    return json.dumps({"poses": poses.tolist(), "transl": transl.tolist(), "fps": fps}).encode()


def hole_faces(arrays: dict[str, np.ndarray], radius: float = 0.15) -> np.ndarray:
    """scan_f without the faces near one vertex: a hole too large to be repaired (the mesh's extent is kept)."""
    v, f = arrays["scan_v"], arrays["scan_f"]
    centre = v[f[len(f) // 2, 0]]
    near = np.linalg.norm(v[f].mean(axis=1) - centre, axis=1) < radius
    assert 100 < near.sum() < len(f) // 10
    return f[~near]


# ---- rows and files of trained resources -------------------------------------------------------


def add_scan_rows(services: Services, outfit_id: str, n: int, split: str = "train") -> list[str]:
    """Scan rows (and their blobs' counts) without an upload (for routes that only count scans)."""
    ids = []
    with services.db.transaction() as s:
        for i in range(n):
            data = f"{outfit_id}-{split}-{i}".encode()
            key = f"scans/seeded/{hashlib.sha256(data).hexdigest()}.npz"
            hold_blobs(s, [key])  # as an upload counts its reference (api/core/blobs.py)
            obj = services.store.put_bytes(key, data)
            row = Scan(
                outfit_id=outfit_id, split=split, key=obj.key, sha256=obj.sha256, size=obj.size, filename=f"{i}.npz"
            )
            s.add(row)
            s.flush()
            ids.append(row.id)
    return ids


def add_template(services: Services, outfit_id: str) -> str:
    """A stage-one template artefact for the outfit (what a succeeded template job leaves)."""
    obj = services.store.put_bytes(f"templates/{outfit_id}/template.npz", b"template of " + outfit_id.encode())
    with services.db.transaction() as s:
        art = Artefact(
            tenant_id=s.get(Outfit, outfit_id).subject.tenant_id,
            kind="template",
            owner_kind="outfit",
            owner_id=outfit_id,
            key=obj.key,
            filename="template.npz",
            size=obj.size,
            sha256=obj.sha256,
        )
        s.add(art)
        s.flush()
        s.get(Outfit, outfit_id).template_id = art.id
        return art.id


def add_avatar(
    services: Services, subject_id: str, outfit_ids: list[str], outfit_names: list[str] | None = None
) -> tuple[str, str | None]:
    """An avatar; trained (an avatar .pt artefact, the outfits it holds) when ``outfit_names`` is given.
    Returns (avatar id, artefact id or None)."""
    with services.db.transaction() as s:
        avatar = Avatar(subject_id=subject_id, name="ava", outfit_ids=outfit_ids)
        s.add(avatar)
        s.flush()
        art_id = None
        if outfit_names is not None:
            obj = services.store.put_bytes(f"avatars/{avatar.id}/job_seed.pt", b"weights of " + avatar.id.encode())
            art = Artefact(
                tenant_id=s.get(Subject, subject_id).tenant_id,
                kind="avatar",
                owner_kind="avatar",
                owner_id=avatar.id,
                key=obj.key,
                filename="ava.pt",
                size=obj.size,
                sha256=obj.sha256,
                meta={"outfits": outfit_names},
            )
            s.add(art)
            s.flush()
            avatar.artefact_id, avatar.outfit_names, art_id = art.id, list(outfit_names), art.id
        return avatar.id, art_id


def frame_clouds(frames: int, points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(frames, points, 3)).astype(np.float32) * 0.3
    n = rng.normal(size=(frames, points, 3))
    n = (n / np.linalg.norm(n, axis=2, keepdims=True)).astype(np.float32)
    return p, n


def add_animation(
    services: Services,
    avatar_id: str,
    workdir: Path,
    frames: int = 3,
    points: int = 64,
    outfit: str = "skirt",
    fps: float = 30.0,
    done: bool = True,
) -> tuple[str, np.ndarray, np.ndarray]:
    """An animation row; with ``done``, its frames as real binary PLY files (fite_core) and their zip in the
    store, as the animation worker leaves them. Returns (id, points T x N x 3, normals)."""
    from fite_core.data import save_points_ply

    pts, nrm = frame_clouds(frames, points)
    with services.db.transaction() as s:
        ani = Animation(avatar_id=avatar_id, outfit=outfit, method="fite", motion="dance")
        s.add(ani)
        s.flush()
        if done:
            prefix = f"animations/{ani.id}"
            shas = []
            archive = workdir / f"{ani.id}.zip"
            with zipfile.ZipFile(archive, "w") as zf:
                for k in range(frames):
                    path = save_points_ply(workdir / f"{ani.id}_{k}.ply", pts[k], nrm[k])
                    obj = services.store.put_file(f"{prefix}/frame_{k:04d}.ply", path)
                    shas.append(obj.sha256)
                    zf.write(path, f"frame_{k:04d}.ply")
            services.store.put_file(f"{prefix}/frames.zip", archive)
            ani.prefix, ani.frames, ani.points, ani.fps, ani.frame_sha256 = prefix, frames, points, fps, shas
        return ani.id, pts, nrm


# ---- what is kept ------------------------------------------------------------------------------


def count(services: Services, model: type) -> int:
    with services.db.session() as s:
        return s.scalar(select(func.count()).select_from(model)) or 0


def stored_files(services: Services) -> set[str]:
    """Files under the artefact dir, outside the store's ``.tmp`` folder."""
    root = services.settings.artefact_dir
    if not root.exists():
        return set()
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and ".tmp" not in p.parts}


def snapshot(services: Services) -> dict[str, Any]:
    return {
        "files": stored_files(services),
        **{m.__name__: count(services, m) for m in (Subject, Outfit, Scan, Avatar, Animation, Artefact, Job)},
    }


def assert_nothing_kept(services: Services, before: dict[str, Any]) -> None:
    """No new rows, no new stored files, an empty store ``.tmp`` and an empty upload dir."""
    assert snapshot(services) == before
    tmp = services.settings.artefact_dir / ".tmp"
    assert not tmp.exists() or not any(tmp.iterdir()), list(tmp.iterdir())
    uploads = services.settings.upload_dir
    assert not uploads.exists() or not any(uploads.iterdir()), list(uploads.rglob("*"))


def queued(redis_url: str, queue: str) -> list[dict[str, Any]]:
    """The headers (task, id, ...) of the task messages waiting in a queue's Redis list."""
    client = redis.Redis.from_url(redis_url)
    try:
        return [json.loads(m)["headers"] for m in client.lrange(queue, 0, -1)]
    finally:
        client.close()


# ---- fixtures (import the *_fixture functions; they register under the names without the suffix) --


@pytest.fixture(scope="session", name="train_paths")
def train_paths_fixture(synth_root: Path) -> list[Path]:
    paths = sorted((synth_root / "skirt" / "train").glob("*.npz"))
    assert len(paths) == 3
    return paths


@pytest.fixture(scope="session", name="base_scan")
def base_scan_fixture(train_paths: list[Path]) -> dict[str, np.ndarray]:
    return read_arrays(train_paths[0])


@pytest.fixture(name="subject")
def subject_fixture(client: TestClient) -> dict[str, Any]:
    r = client.post("/v1/subjects", json={"name": "alice"})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(name="outfit")
def outfit_fixture(client: TestClient, subject: dict[str, Any]) -> dict[str, Any]:
    r = client.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "skirt"})
    assert r.status_code == 201, r.text
    return r.json()

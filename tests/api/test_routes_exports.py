# ruff: noqa: F811 (pytest fixtures imported from the fixture modules)
"""Mesh exports and previews through the API, with the worker's task bodies run in-process
(worker.runner.run_job on the job the route queued): a real tiny trained avatar (STAND-IN templates)
in the store, the built-in dance exported as .glb and downloaded, the previews rendered by the
animation job and an avatar job's preview step, and the refusals (404, 409, 422 problem+json)."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pygltflib
import pytest
import trimesh
from fastapi.testclient import TestClient
from PIL import Image

from api.core.db.models import Artefact, Avatar, Job
from api.core.services import Services
from fite_core.export.preview import background_mask
from tests.api.routes_support import (  # noqa: F401
    add_animation,
    add_avatar,
    assert_problem,
    outfit_fixture,
    queued,
    subject_fixture,
)
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data, trained  # noqa: F401 (fixtures)
from worker.runner import run_job
from worker.tasks.animation import run_animation
from worker.tasks.export import avatar_preview, run_export

SQLITE_ONLY = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)


@pytest.fixture(scope="module")
def avatar_file(trained, tmp_path_factory):
    return trained.avatar.save(tmp_path_factory.mktemp("export_api") / "avatar.pt")


@pytest.fixture
def real_avatar(services: Services, subject: dict, outfit: dict, avatar_file) -> str:
    """An avatar row whose artefact is a real trained avatar (outfits tight and skirt)."""
    avatar_id, art_id = add_avatar(services, subject["id"], [outfit["id"]], ["tight", "skirt"])
    with services.db.transaction() as s:
        art = s.get(Artefact, art_id)
        obj = services.store.put_file(art.key, avatar_file)
        art.size, art.sha256 = obj.size, obj.sha256
    return avatar_id


@pytest.fixture
def dance_animation(client: TestClient, services: Services, real_avatar: str) -> str:
    """The built-in dance of outfit skirt, computed by the animation task (in-process)."""
    r = client.post(f"/v1/avatars/{real_avatar}/animations", json={"outfit": "skirt"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    run_job(services, job_id, run_animation)
    job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["state"] == "succeeded", job
    return job["target_id"]


def run_queued(services: Services, redis_url: str, job_id: str, body) -> dict:
    """Run the job the route queued (its message is on the animate queue) with the task's body, in-process."""
    assert {"task": "fite.export", "id": job_id} in [
        {"task": m["task"], "id": m["id"]} for m in queued(redis_url, "animate")
    ]
    run_job(services, job_id, body)
    with services.db.session() as s:
        job = s.get(Job, job_id)
        return {"state": job.state, "result": job.result, "error": job.error_why, "kind": job.kind}


@SQLITE_ONLY
def test_a_glb_of_the_dance_through_the_service(client, services, redis_url, dance_animation, real_avatar):
    r = client.post(f"/v1/animations/{dance_animation}/exports", json={"format": "glb"})
    assert (
        r.status_code == 202 and r.json()["kind"] == "export" and r.headers["Location"] == f"/v1/jobs/{r.json()['id']}"
    )
    assert_problem(client.get(f"/v1/animations/{dance_animation}/exports/glb"), 409, "not ready", r.json()["id"])
    job = run_queued(services, redis_url, r.json()["id"], run_export)
    assert job["state"] == "succeeded", job
    assert job["result"]["frames"] == 127 and job["result"]["format"] == "glb"
    got = client.get(f"/v1/animations/{dance_animation}/exports/glb")
    assert got.status_code == 200 and got.headers["content-type"] == "model/gltf-binary"
    doc = pygltflib.GLTF2().load_from_bytes(got.content)
    prim = doc.meshes[0].primitives[0]
    assert len(prim.targets) == 127
    counts = {doc.accessors[t["POSITION"]].count for t in prim.targets}
    assert counts == {doc.accessors[prim.attributes.POSITION].count} == {job["result"]["vertices"]}
    scene = trimesh.load(io.BytesIO(got.content), file_type="glb")
    (mesh,) = scene.geometry.values()
    assert len(mesh.vertices) == job["result"]["vertices"] and np.isfinite(mesh.vertices).all()
    (listed,) = client.get(f"/v1/animations/{dance_animation}/exports").json()
    assert listed["format"] == "glb" and listed["frames"] == 127 and listed["size"] == len(got.content)
    assert listed["download_url"] == f"/v1/animations/{dance_animation}/exports/glb"
    assert got.headers["etag"].strip('"') == listed["sha256"]
    again = client.get(listed["download_url"], headers={"If-None-Match": got.headers["etag"]})
    assert again.status_code == 304


@SQLITE_ONLY
def test_a_ply_mesh_export_is_a_zip_of_meshes(client, services, redis_url, dance_animation):
    r = client.post(f"/v1/animations/{dance_animation}/exports", json={"format": "ply_mesh"})
    assert r.status_code == 202
    assert run_queued(services, redis_url, r.json()["id"], run_export)["state"] == "succeeded"
    got = client.get(f"/v1/animations/{dance_animation}/exports/ply_mesh")
    assert got.status_code == 200 and got.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(got.content)) as zf:
        names = zf.namelist()
        assert len(names) == 127
        mesh = trimesh.load(io.BytesIO(zf.read(names[10])), file_type="ply", process=False)
        assert len(mesh.faces) > 100 and np.isfinite(mesh.vertices).all()
    assert_problem(client.get(f"/v1/animations/{dance_animation}/exports/glb"), 404, "has no glb export")


def _drawn(png: bytes) -> float:
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    assert image.shape == (512, 512, 3)
    return float((~background_mask(image)).mean())


@SQLITE_ONLY
def test_previews_of_an_animation_and_an_avatar(client, services, dance_animation, real_avatar, avatar_file):
    r = client.get(f"/v1/animations/{dance_animation}/preview.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert _drawn(r.content) > 0.02
    # an old avatar row (trained before previews existed) has none
    assert_problem(client.get(f"/v1/avatars/{real_avatar}/preview.png"), 404, "no preview picture")
    # the avatar job's preview step, run as part of a job of that avatar
    from fite_core.avatar.artefact import load_avatar

    model = load_avatar(avatar_file)
    with services.db.transaction() as s:
        avatar = s.get(Avatar, real_avatar)
        tenant = s.get(Artefact, avatar.artefact_id).tenant_id
        job = Job(tenant_id=tenant, kind="avatar", target_id=real_avatar, params={})
        s.add(job)
        s.flush()
        job_id = job.id
    run_job(services, job_id, lambda ctx: avatar_preview(ctx, real_avatar, model))
    with services.db.session() as s:
        assert "preview_id" in s.get(Job, job_id).result, s.get(Job, job_id).result
    r = client.get(f"/v1/avatars/{real_avatar}/preview.png")
    assert r.status_code == 200 and _drawn(r.content) > 0.02


def test_export_and_preview_refusals(client, services, subject, outfit, tmp_path):
    avatar_id, _ = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    untrained, _ = add_avatar(services, subject["id"], [outfit["id"]])
    pending, _, _ = add_animation(services, avatar_id, tmp_path, done=False)
    done, _, _ = add_animation(services, avatar_id, tmp_path)
    assert_problem(client.post("/v1/animations/ani_nobody/exports", json={"format": "glb"}), 404, "ani_nobody")
    assert_problem(client.post(f"/v1/animations/{pending}/exports", json={"format": "glb"}), 409, "no frames yet")
    r = client.post(f"/v1/animations/{done}/exports", json={"format": "fbx"})
    assert_problem(r, 422, "format")
    assert_problem(client.get(f"/v1/animations/{done}/exports/fbx"), 422, "format")
    missing = assert_problem(client.get(f"/v1/animations/{done}/exports/glb"), 404, "has no glb export")
    assert f"POST /v1/animations/{done}/exports" in missing["accepted"]
    assert client.get(f"/v1/animations/{done}/exports").json() == []
    assert_problem(client.get(f"/v1/animations/{done}/preview.png"), 404, "no preview picture")
    assert_problem(client.get(f"/v1/animations/{pending}/preview.png"), 409, "no frames yet")
    assert_problem(client.get(f"/v1/avatars/{untrained}/preview.png"), 409, "not trained yet")
    assert_problem(client.get("/v1/avatars/ava_nobody/preview.png"), 404, "ava_nobody")
    with services.db.session() as s:
        assert s.query(Job).count() == 0
    with services.db.transaction() as s:  # a failed export job: the 404 says why there is no file
        tenant = s.get(Artefact, s.get(Avatar, avatar_id).artefact_id).tenant_id
        s.add(
            Job(
                tenant_id=tenant,
                kind="export",
                target_id=done,
                params={"format": "glb"},
                state="failed",
                error_why="screened Poisson gave no surface",
            )
        )
    assert_problem(client.get(f"/v1/animations/{done}/exports/glb"), 404, "failed: screened Poisson gave no surface")
    assert_problem(client.get(f"/v1/animations/{done}/exports/ply_mesh"), 404, "has no ply_mesh export")


def test_another_tenants_exports_and_previews_answer_404(client, services, subject, outfit, tmp_path):
    from api.core.auth import create_tenant
    from tests.service_fixtures import api_key

    avatar_id, _ = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    done, _, _ = add_animation(services, avatar_id, tmp_path)
    with services.db.session() as s:
        create_tenant(s, "other")
    other = {"Authorization": f"Bearer {api_key(services, 'other')}"}
    for method, url, body in [
        ("POST", f"/v1/animations/{done}/exports", {"format": "glb"}),
        ("GET", f"/v1/animations/{done}/exports", None),
        ("GET", f"/v1/animations/{done}/exports/glb", None),
        ("GET", f"/v1/animations/{done}/preview.png", None),
        ("GET", f"/v1/avatars/{avatar_id}/preview.png", None),
    ]:
        assert_problem(client.request(method, url, json=body, headers=other), 404, "no ")
    assert client.get(f"/v1/animations/{done}/exports").status_code == 200  # the owner still sees it


@SQLITE_ONLY
def test_an_animation_deleted_during_its_export_leaves_no_export_behind(
    client, services, redis_url, dance_animation, monkeypatch
):
    import fite_core.jobs
    from api.core.db.models import Animation

    real = fite_core.jobs.export_job

    def export_then_delete(*args, **kwargs):
        result = real(*args, **kwargs)
        with services.db.transaction() as s:
            s.delete(s.get(Animation, dance_animation))
        return result

    monkeypatch.setattr(fite_core.jobs, "export_job", export_then_delete)
    r = client.post(f"/v1/animations/{dance_animation}/exports", json={"format": "ply_mesh"})
    job = run_queued(services, redis_url, r.json()["id"], run_export)
    assert job["state"] == "failed" and "deleted while it was exported" in job["error"]
    with services.db.session() as s:
        assert s.query(Artefact).filter(Artefact.kind == "export").count() == 0
    assert not list(services.store.list(f"animations/{dance_animation}/exports"))


@pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
def test_deleting_the_avatar_deletes_its_animations_exports_and_previews(client, services, subject, outfit, tmp_path):
    avatar_id, art_id = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    ani_id, _, _ = add_animation(services, avatar_id, tmp_path)
    keys = [f"animations/{ani_id}/exports/job_x.glb", f"animations/{ani_id}/preview.png"]
    with services.db.transaction() as s:
        tenant = s.get(Artefact, art_id).tenant_id
        for key, kind in zip(keys, ("export", "preview"), strict=True):
            obj = services.store.put_bytes(key, kind.encode())
            s.add(
                Artefact(
                    tenant_id=tenant,
                    kind=kind,
                    owner_kind="animation",
                    owner_id=ani_id,
                    key=key,
                    filename=key.rsplit("/", 1)[-1],
                    size=obj.size,
                    sha256=obj.sha256,
                    meta={"format": "glb"} if kind == "export" else {},
                )
            )
    assert len(client.get(f"/v1/animations/{ani_id}/exports").json()) == 1
    assert client.delete(f"/v1/avatars/{avatar_id}").status_code == 204
    with services.db.session() as s:
        assert s.query(Artefact).filter(Artefact.owner_id == ani_id).count() == 0
    assert not any(services.store.exists(k) for k in keys)

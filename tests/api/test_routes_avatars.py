"""Avatars (reading, deleting, their .pt), posing on demand, animations (the built-in dance or an
uploaded pose sequence) and their frames, points and archive, and artefacts. A trained avatar and a
computed animation are rows and files written straight through the services, as the workers leave
them (frames are real binary PLY files written by fite_core)."""

from __future__ import annotations

import base64
import io
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.core import pointbin
from api.core.db.models import Animation, Artefact, Avatar, Blob
from api.core.pose_slots import INFLIGHT_KEY
from api.core.queue import ANIMATE_QUEUE, POSE_QUEUE, POSE_TASK
from api.core.services import Services
from tests.api.routes_support import (  # noqa: F401
    add_animation,
    add_avatar,
    assert_nothing_kept,
    assert_problem,
    client_for,
    count,
    outfit_fixture,
    poses_json,
    queued,
    snapshot,
    stored_files,
    subject_fixture,
)

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
POSE = [0.0] * 72


@pytest.fixture
def trained(services: Services, subject: dict, outfit: dict) -> tuple[str, str]:
    """(avatar id, its artefact id) of an avatar trained on the outfit 'skirt'."""
    return add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])


@pytest.fixture
def untrained(services: Services, subject: dict, outfit: dict) -> str:
    return add_avatar(services, subject["id"], [outfit["id"]])[0]


# ---- avatars -----------------------------------------------------------------------------------


def test_read_and_list_avatars(client: TestClient, services: Services, subject: dict, outfit: dict, trained) -> None:
    avatar_id, art_id = trained
    avatar = client.get(f"/v1/avatars/{avatar_id}").json()
    assert (avatar["subject_id"], avatar["outfits"], avatar["artefact_id"]) == (subject["id"], ["skirt"], art_id)
    assert avatar["outfit_ids"] == [outfit["id"]] and avatar["created_at"].endswith("Z")
    bob = client.post("/v1/subjects", json={"name": "bob"}).json()
    add_avatar(services, bob["id"], [])
    add_avatar(services, bob["id"], [])
    everyone = client.get("/v1/avatars", params={"limit": 2}).json()
    assert everyone["total"] == 3 and everyone["next_offset"] == 2 and len(everyone["items"]) == 2
    mine = client.get("/v1/avatars", params={"subject_id": subject["id"]}).json()
    assert mine["items"] == [avatar]
    assert client.get("/v1/avatars", params={"subject_id": "sub_nobody"}).json()["total"] == 0


def test_avatar_artefact_redirects_to_its_download(client: TestClient, services: Services, trained, untrained) -> None:
    avatar_id, art_id = trained
    r = client.get(f"/v1/avatars/{avatar_id}/artefact", follow_redirects=False)
    assert r.status_code == 307 and r.headers["Location"] == f"/v1/artefacts/{art_id}/content"
    followed = client.get(f"/v1/avatars/{avatar_id}/artefact")
    assert followed.status_code == 200 and followed.content == b"weights of " + avatar_id.encode()
    assert_problem(client.get(f"/v1/avatars/{untrained}/artefact"), 409, "not trained yet")


@BOTH_DATABASES
def test_delete_avatar_removes_its_files_and_animations(
    client: TestClient, services: Services, trained, tmp_path: Path
) -> None:
    avatar_id, art_id = trained
    ani_id, _, _ = add_animation(services, avatar_id, tmp_path)
    assert len(stored_files(services)) == 1 + 3 + 1
    assert client.delete(f"/v1/avatars/{avatar_id}").status_code == 204
    assert_problem(client.get(f"/v1/avatars/{avatar_id}"), 404, "no avatar")
    assert_problem(client.get(f"/v1/animations/{ani_id}"), 404, "no animation")
    assert_problem(client.get(f"/v1/artefacts/{art_id}"), 404, "no artefact")
    assert stored_files(services) == set()
    assert (count(services, Avatar), count(services, Animation), count(services, Artefact)) == (0, 0, 0)
    assert_problem(client.delete(f"/v1/avatars/{avatar_id}"), 404)


# ---- posing on demand --------------------------------------------------------------------------


def test_pose_refusals(client: TestClient, trained, untrained) -> None:
    avatar_id, _ = trained
    url = f"/v1/avatars/{avatar_id}/pose"
    assert_problem(client.post(f"/v1/avatars/{untrained}/pose", json={"outfit": "skirt", "poses": [POSE]}), 409)
    assert_problem(client.post(url, json={"outfit": "skirt", "poses": [POSE] * 17}), 422, "17 poses")
    assert_problem(client.post(url, json={"outfit": "skirt", "poses": [POSE, POSE[:71]]}), 422, "pose 1 has 71")
    r = client.post(url, json={"outfit": "skirt", "poses": [POSE, POSE], "transl": [[0, 0, 0]]})
    assert_problem(r, 422, "transl")
    r = client.post(url, json={"outfit": "skirt", "poses": [POSE], "transl": [[0, 0]]})
    assert_problem(r, 422, "transl")
    body = assert_problem(client.post(url, json={"outfit": "dress", "poses": [POSE]}), 422, "no outfit 'dress'")
    assert "skirt" in body["accepted"]


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # one in-process Celery worker per test process
def test_pose_answered_by_a_pose_worker(client: TestClient, services: Services, trained) -> None:
    """An in-process worker on the pose queue stands in for the pose worker (tests/worker/test_pose_worker.py
    runs the real one): it gets the avatar's file and sha, the outfit and the poses; its frames come back
    as the compact binary, its refusals as 422; each request's slot is given back."""
    from celery.contrib.testing.worker import start_worker

    avatar_id, art_id = trained
    calls = []

    @services.celery.task(name=POSE_TASK, acks_late=False)
    def pose(key, sha, outfit, poses, transl, encoding):
        calls.append((key, sha, outfit, len(poses), transl, encoding))
        if outfit == "skirt" and poses[0][0] > 3:
            return {"error": "pose 0 bends the hips beyond reach"}
        pts = np.zeros((len(poses), 8, 3), np.float32)
        pts[..., 0] = np.arange(len(poses))[:, None]
        nrm = np.zeros_like(pts)
        nrm[..., 2] = 1
        return {"data": base64.b64encode(pointbin.encode_frames(pts, nrm, encoding=encoding)).decode()}

    url = f"/v1/avatars/{avatar_id}/pose"
    services.pose_slots.beat("stand-in@test")  # as worker.main's PoseBeat does in a pose worker
    # loglevel: start_worker sets the root logger's level (to ERROR by default) and never puts it back
    with start_worker(services.celery, pool="solo", perform_ping_check=False, queues=[POSE_QUEUE], loglevel="WARNING"):
        r = client.post(url, json={"outfit": "skirt", "poses": [POSE] * 3, "transl": [[0, 0, 1]] * 3})
        refused = client.post(url, json={"outfit": "skirt", "poses": [[4.0] + POSE[1:]]})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == pointbin.MEDIA_TYPE
    decoded = pointbin.decode(r.content)
    assert decoded.frames == 3 and decoded.n_points == 8 and decoded.header["encoding"] == "float32"
    np.testing.assert_array_equal(decoded.points[:, 0, 0], [0, 1, 2])
    with services.db.session() as s:
        art = s.get(Artefact, art_id)
        assert calls[0] == (art.key, art.sha256, "skirt", 3, [[0, 0, 1]] * 3, "float32")
    assert_problem(refused, 422, "posing failed", "beyond reach")
    assert services.redis.zcard(INFLIGHT_KEY) == 0


def test_pose_without_a_pose_worker_is_503_at_once(make_services, redis_url: str) -> None:
    """No live pose worker (none ever beat, or its beat is older than the ttl): 503 with Retry-After
    before anything is queued, however long the posing timeout."""
    services = make_services(pose_timeout_s=600, pose_worker_ttl_s=15)
    with client_for(services) as c:
        sub = c.post("/v1/subjects", json={"name": "a"}).json()
        avatar_id, _ = add_avatar(services, sub["id"], [], ["skirt"])
        url = f"/v1/avatars/{avatar_id}/pose"
        never = c.post(url, json={"outfit": "skirt", "poses": [POSE]})
        services.pose_slots.beat("gone@test", now=time.time() - 16)  # a worker that stopped beating
        gone = c.post(url, json={"outfit": "skirt", "poses": [POSE]})
    for r in (never, gone):
        body = assert_problem(r, 503, "no pose worker is running")
        assert "animation job" in body["accepted"]
        assert r.headers["Retry-After"] == "5"
    assert queued(redis_url, POSE_QUEUE) == [] and queued(redis_url, ANIMATE_QUEUE) == []
    assert services.redis.zcard(INFLIGHT_KEY) == 0


def test_pose_with_busy_pose_workers_is_503_at_once(make_services, redis_url: str) -> None:
    """One live pose worker with two slots, both taken (by other requests, of any API process): 503
    with Retry-After at once, nothing queued. With one slot free again the request is sent to the pose
    queue and, when no answer comes within the posing timeout, answers 503 and gives its slot back."""
    services = make_services(pose_timeout_s=0.5, pose_slots_per_worker=2)
    slots = services.pose_slots
    with client_for(services) as c:
        sub = c.post("/v1/subjects", json={"name": "a"}).json()
        avatar_id, _ = add_avatar(services, sub["id"], [], ["skirt"])
        url = f"/v1/avatars/{avatar_id}/pose"
        slots.beat("busy@test")
        held = [slots.acquire(60), slots.acquire(60)]
        assert [a.admitted for a in held] == [True, True]
        busy = c.post(url, json={"outfit": "skirt", "poses": [POSE]})
        assert queued(redis_url, POSE_QUEUE) == []
        slots.release(held[0].ticket)
        late = c.post(url, json={"outfit": "skirt", "poses": [POSE, POSE]})
    body = assert_problem(busy, 503, "the pose workers are busy")
    assert busy.headers["Retry-After"] == "1" and "2 posing requests in flight for 1 worker" in body["detail"]
    assert_problem(late, 503, "no pose worker answered within 0.5 s")
    assert late.headers["Retry-After"] == "1"
    (message,) = queued(redis_url, POSE_QUEUE)
    assert message["task"] == POSE_TASK and message["expires"] is not None  # dropped unrun once stale
    assert queued(redis_url, ANIMATE_QUEUE) == [] and queued(redis_url, "train") == []
    assert services.redis.zrange(INFLIGHT_KEY, 0, -1) == [held[1].ticket.encode()]


# ---- animations --------------------------------------------------------------------------------


def test_animation_job(client: TestClient, services: Services, redis_url: str, trained, untrained) -> None:
    avatar_id, _ = trained
    before = snapshot(services)
    assert_problem(client.post(f"/v1/avatars/{untrained}/animations", json={"outfit": "skirt"}), 409, "not trained")
    assert_problem(client.post(f"/v1/avatars/{avatar_id}/animations", json={"outfit": "dress"}), 422, "no outfit")
    assert_nothing_kept(services, before)
    r = client.post(f"/v1/avatars/{avatar_id}/animations", json={"outfit": "skirt", "method": "lbs"})
    assert r.status_code == 202, r.text
    job = r.json()
    assert (job["kind"], job["state"], r.headers["Location"]) == ("animation", "queued", f"/v1/jobs/{job['id']}")
    assert job["params"] == {"avatar_id": avatar_id, "outfit": "skirt", "method": "lbs", "motion": "dance"}
    ani = client.get(f"/v1/animations/{job['target_id']}").json()
    assert (ani["avatar_id"], ani["outfit"], ani["method"], ani["motion"], ani["job_id"]) == (
        avatar_id,
        "skirt",
        "lbs",
        "dance",
        job["id"],
    )
    assert ani["frames"] is None and ani["points"] is None
    assert [(m["task"], m["id"]) for m in queued(redis_url, "animate")] == [("fite.animation", job["id"])]
    assert queued(redis_url, "train") == []
    # the same request with the same key: the same job
    key = {"Idempotency-Key": "dance-1"}
    first = client.post(f"/v1/avatars/{avatar_id}/animations", json={"outfit": "skirt"}, headers=key).json()
    again = client.post(f"/v1/avatars/{avatar_id}/animations", json={"outfit": "skirt"}, headers=key).json()
    assert first["id"] == again["id"] and len(queued(redis_url, "animate")) == 2
    assert_problem(
        client.post(f"/v1/avatars/{avatar_id}/animations", json={"outfit": "skirt", "method": "lbs"}, headers=key),
        409,
        "Idempotency-Key",
    )
    listed = client.get(f"/v1/avatars/{avatar_id}/animations", params={"limit": 1}).json()
    assert listed["total"] == 2 and listed["next_offset"] == 1 and listed["items"][0]["id"] == first["target_id"]


def upload_poses(client: TestClient, avatar_id: str, files: dict, key: str | None = None, **data: str):
    headers = {"Idempotency-Key": key} if key else {}
    return client.post(f"/v1/avatars/{avatar_id}/animations/upload", files=files, data=data, headers=headers)


def test_animation_from_an_uploaded_pose_sequence(
    client: TestClient, services: Services, redis_url: str, trained
) -> None:
    avatar_id, _ = trained
    before = stored_files(services)
    r = upload_poses(client, avatar_id, {"poses": ("wave.json", poses_json(5, fps=25))}, "wave", outfit="skirt")
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["kind"] == "animation" and job["params"]["motion"] == "wave.json"
    new = stored_files(services) - before
    (key,) = new
    assert key.startswith("poses/") and key.endswith(".npz")
    from fite_core.data import load_pose_sequence

    seq = load_pose_sequence(services.store.local_path(key))
    assert seq.num_frames == 5 and seq.fps == 25
    with services.db.session() as s:
        assert s.get(Animation, job["target_id"]).poses_key == key
    assert [m["id"] for m in queued(redis_url, "animate")] == [job["id"]]
    # the same upload with the same key: the same job, nothing more stored
    again = upload_poses(client, avatar_id, {"poses": ("wave.json", poses_json(5, fps=25))}, "wave", outfit="skirt")
    assert again.json()["id"] == job["id"] and stored_files(services) - before == {key}
    assert not any(services.settings.upload_dir.iterdir())


@pytest.mark.parametrize(
    ("files", "data", "needles"),
    [
        ({"poses": ("p.json", b'{"poses": [[0, 1]], "transl": [[0, 0, 0]]}')}, {"outfit": "skirt"}, ("p.json",)),
        ({"poses": ("p.json", b"[1, 2")}, {"outfit": "skirt"}, ("p.json", "json")),
        ({"poses": ("p.npz", b"not an npz")}, {"outfit": "skirt"}, ("p.npz",)),
        ({"poses": ("p.txt", b"walk")}, {"outfit": "skirt"}, ("p.txt",)),
        ({"poses": ("p.json", poses_json(2))}, {}, ("outfit",)),
        ({"poses": ("p.json", poses_json(2))}, {"outfit": "dress"}, ("no outfit 'dress'",)),
        ({"poses": ("p.json", poses_json(2))}, {"outfit": "skirt", "method": "magic"}, ("method 'magic'",)),
        ({"poses": ("p.json", poses_json(2))}, {"outfit": "skirt", "webhook_url": "ftp://x"}, ("webhook_url",)),
        ({"poses": ("p.json", poses_json(2))}, {"outfit": "skirt", "webhook_url": "http://[::1"}, ("not a valid URL",)),
        (
            {"poses": ("p.json", poses_json(2))},
            {"outfit": "skirt", "webhook_url": "http://127.0.0.1:6379/"},
            ("a loopback address",),
        ),
        ({"motion": ("p.json", poses_json(2))}, {"outfit": "skirt"}, ("unknown form field 'motion'",)),
        ({}, {"outfit": "skirt"}, ("missing file field 'poses'",)),
    ],
)
def test_refused_pose_upload_keeps_nothing(
    client: TestClient, services: Services, redis_url: str, trained, files: dict, data: dict, needles: tuple
) -> None:
    avatar_id, _ = trained
    before = snapshot(services)
    if not files:  # a form with text fields only
        r = client.post(f"/v1/avatars/{avatar_id}/animations/upload", files={"outfit": (None, data["outfit"])})
    else:
        r = upload_poses(client, avatar_id, files, **data)
    assert_problem(r, 422, *needles)
    assert_nothing_kept(services, before)
    assert queued(redis_url, "animate") == []


def test_pose_upload_to_an_untrained_avatar(client: TestClient, services: Services, untrained) -> None:
    before = snapshot(services)
    r = upload_poses(client, untrained, {"poses": ("p.json", poses_json(2))}, outfit="skirt")
    assert_problem(r, 409, "not trained yet")
    assert_nothing_kept(services, before)


def test_deleting_an_avatar_keeps_pose_uploads_other_animations_use(
    client: TestClient, services: Services, subject: dict, outfit: dict, trained
) -> None:
    """Uploaded pose sequences are stored by content: two avatars animated with the same file share it."""
    avatar_id, _ = trained
    other_id, _ = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    files = {"poses": ("dance.json", poses_json(3))}
    mine = upload_poses(client, avatar_id, files, outfit="skirt").json()
    theirs = upload_poses(client, other_id, files, outfit="skirt").json()
    with services.db.session() as s:
        key = s.get(Animation, mine["target_id"]).poses_key
        assert s.get(Animation, theirs["target_id"]).poses_key == key
        assert s.get(Blob, key).refs == 2  # counted with the rows (api/core/blobs.py)
    assert client.delete(f"/v1/avatars/{avatar_id}").status_code == 204
    assert services.store.exists(key), "the other avatar's queued animation still needs its poses"
    with services.db.session() as s:
        assert s.get(Blob, key).refs == 1
    assert client.delete(f"/v1/avatars/{other_id}").status_code == 204
    assert not services.store.exists(key)
    with services.db.session() as s:
        assert s.get(Blob, key) is None


# ---- frames, points, archive -------------------------------------------------------------------


def test_frames_of_an_animation_not_computed_yet(client: TestClient, services: Services, trained, tmp_path) -> None:
    ani_id, _, _ = add_animation(services, trained[0], tmp_path, done=False)
    for url in (
        f"/v1/animations/{ani_id}/frames/0",
        f"/v1/animations/{ani_id}/points",
        f"/v1/animations/{ani_id}/archive",
    ):
        assert_problem(client.get(url), 409, "no frames yet")


def test_frame_as_ply(client: TestClient, services: Services, trained, tmp_path: Path) -> None:
    from fite_core.data import load_points_ply

    ani_id, pts, nrm = add_animation(services, trained[0], tmp_path, frames=3, points=50)
    ani = client.get(f"/v1/animations/{ani_id}").json()
    assert (ani["frames"], ani["points"], ani["fps"]) == (3, 50, 30.0)
    r = client.get(f"/v1/animations/{ani_id}/frames/1")
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    assert f"{ani_id}_frame_0001.ply" in r.headers["content-disposition"]
    (tmp_path / "got.ply").write_bytes(r.content)
    cloud = load_points_ply(tmp_path / "got.ply")
    np.testing.assert_array_equal(cloud.points, pts[1])
    np.testing.assert_array_equal(cloud.normals, nrm[1])
    etag = r.headers["etag"]
    with services.db.session() as s:
        assert etag == f'"{s.get(Animation, ani_id).frame_sha256[1]}"'
    assert client.get(f"/v1/animations/{ani_id}/frames/1", headers={"If-None-Match": etag}).status_code == 304
    part = client.get(f"/v1/animations/{ani_id}/frames/1", headers={"Range": "bytes=0-2"})
    assert (
        part.status_code == 206
        and part.content == b"ply"
        and part.headers["content-range"].endswith(f"/{len(r.content)}")
    )
    assert_problem(client.get(f"/v1/animations/{ani_id}/frames/1", headers={"Range": "bytes=99999-"}), 416)
    for k in (3, -1):
        assert_problem(client.get(f"/v1/animations/{ani_id}/frames/{k}"), 404, f"frame {k}")


@pytest.mark.parametrize("encoding", ["float32", "int16"])
def test_frame_as_compact_binary(client: TestClient, services: Services, trained, tmp_path, encoding: str) -> None:
    ani_id, pts, nrm = add_animation(services, trained[0], tmp_path, frames=2, points=40)
    r = client.get(f"/v1/animations/{ani_id}/frames/1", params={"format": "bin", "encoding": encoding})
    assert r.status_code == 200 and r.headers["content-type"] == pointbin.MEDIA_TYPE
    decoded = pointbin.decode(r.content)
    assert decoded.header["first_frame"] == 1 and decoded.header["fps"] == 30.0 and decoded.frames == 1
    atol = 0 if encoding == "float32" else 1e-4  # int16: 1/65534 of the extent, 1/32767 for normals
    np.testing.assert_allclose(decoded.points[0], pts[1], atol=atol)
    np.testing.assert_allclose(decoded.normals[0], nrm[1], atol=atol)
    assert r.headers["etag"].endswith(f'-{encoding}"')


def test_points_of_several_frames(client: TestClient, services: Services, trained, tmp_path) -> None:
    ani_id, pts, nrm = add_animation(services, trained[0], tmp_path, frames=4, points=30)
    r = client.get(f"/v1/animations/{ani_id}/points", params={"start": 1, "count": 2, "encoding": "float32"})
    assert r.status_code == 200 and r.headers["content-type"] == pointbin.MEDIA_TYPE
    decoded = pointbin.decode(r.content)
    assert decoded.frames == 2 and decoded.header["first_frame"] == 1
    np.testing.assert_array_equal(decoded.points, pts[1:3])
    np.testing.assert_array_equal(decoded.normals, nrm[1:3])
    everything = pointbin.decode(client.get(f"/v1/animations/{ani_id}/points").content)
    assert everything.frames == 4 and everything.header["encoding"] == "int16"
    np.testing.assert_allclose(everything.points, pts, atol=1e-4)
    tag = r.headers["etag"]
    again = client.get(
        f"/v1/animations/{ani_id}/points",
        params={"start": 1, "count": 2, "encoding": "float32"},
        headers={"If-None-Match": tag},
    )
    assert again.status_code == 304
    assert_problem(client.get(f"/v1/animations/{ani_id}/points", params={"start": 4}), 404, "frame 4")


def test_archive_of_all_frames(client: TestClient, services: Services, trained, tmp_path) -> None:
    ani_id, pts, _ = add_animation(services, trained[0], tmp_path, frames=3, points=20)
    r = client.get(f"/v1/animations/{ani_id}/archive")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert f"{ani_id}_frames.zip" in r.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        assert zf.namelist() == [f"frame_{k:04d}.ply" for k in range(3)]
        for k in range(3):
            assert zf.read(f"frame_{k:04d}.ply") == client.get(f"/v1/animations/{ani_id}/frames/{k}").content
    assert (
        client.get(f"/v1/animations/{ani_id}/archive", headers={"If-None-Match": r.headers["etag"]}).status_code == 304
    )


def test_frames_missing_from_the_store(client: TestClient, services: Services, trained, tmp_path) -> None:
    ani_id, _, _ = add_animation(services, trained[0], tmp_path, frames=2)
    services.store.delete(f"animations/{ani_id}/frame_0001.ply")
    services.store.delete(f"animations/{ani_id}/frames.zip")
    assert client.get(f"/v1/animations/{ani_id}/frames/0").status_code == 200
    assert_problem(client.get(f"/v1/animations/{ani_id}/frames/1"), 404, "missing from the store")
    assert_problem(client.get(f"/v1/animations/{ani_id}/points"), 404, "missing from the store")
    assert_problem(client.get(f"/v1/animations/{ani_id}/archive"), 404, "missing from the store")


# ---- artefacts ---------------------------------------------------------------------------------


@BOTH_DATABASES
def test_artefacts(client: TestClient, services: Services, trained, subject: dict) -> None:
    avatar_id, art_id = trained
    other_id, other_art = add_avatar(services, subject["id"], [], ["skirt"])
    page = client.get("/v1/artefacts", params={"limit": 1}).json()
    assert page["total"] == 2 and page["next_offset"] == 1
    (mine,) = client.get("/v1/artefacts", params={"owner_id": avatar_id}).json()["items"]
    assert (mine["id"], mine["kind"], mine["owner_kind"], mine["owner_id"]) == (art_id, "avatar", "avatar", avatar_id)
    assert mine["download_url"] == f"/v1/artefacts/{art_id}/content" and mine["meta"] == {"outfits": ["skirt"]}
    assert client.get(f"/v1/artefacts/{art_id}").json() == mine
    assert client.get("/v1/artefacts", params={"kind": "avatar"}).json()["total"] == 2
    assert client.get("/v1/artefacts", params={"kind": "template"}).json()["total"] == 0
    assert_problem(client.get("/v1/artefacts", params={"kind": "photo"}), 422, "kind 'photo'")
    r = client.get(mine["download_url"])
    content = b"weights of " + avatar_id.encode()
    assert r.status_code == 200 and r.content == content and r.headers["etag"] == f'"{mine["sha256"]}"'
    assert len(content) == mine["size"] and "ava.pt" in r.headers["content-disposition"]
    assert client.get(mine["download_url"], headers={"If-None-Match": r.headers["etag"]}).status_code == 304
    part = client.get(mine["download_url"], headers={"Range": "bytes=-3"})
    assert part.status_code == 206 and part.content == content[-3:]
    with services.db.session() as s:
        services.store.delete(s.get(Artefact, other_art).key)
    assert_problem(client.get(f"/v1/artefacts/{other_art}/content"), 404, "missing from the store")


def test_downloads_answer_head_with_the_get_headers_and_no_body(
    client: TestClient, services: Services, trained, tmp_path
) -> None:
    """A client (or a cache) asks HEAD for a download's size and tag: the GET's status and headers,
    Content-Length included, and no body; a range and a matching tag too."""
    ani_id, _, _ = add_animation(services, trained[0], tmp_path, frames=3, points=20)
    for url in (
        f"/v1/artefacts/{trained[1]}/content",
        f"/v1/animations/{ani_id}/frames/1",
        f"/v1/animations/{ani_id}/points",
        f"/v1/animations/{ani_id}/archive",
    ):
        got, head = client.get(url), client.head(url)
        assert (head.status_code, head.content) == (200, b""), url
        for name in ("content-type", "content-length", "etag", "accept-ranges", "cache-control"):
            assert head.headers.get(name) == got.headers.get(name), (url, name)
        assert int(head.headers["content-length"]) == len(got.content)
        part = client.head(url, headers={"Range": "bytes=2-5"})
        assert part.status_code == 206 and part.headers["content-length"] == "4" and part.content == b""
        assert client.head(url, headers={"If-None-Match": got.headers["etag"]}).status_code == 304
    for missing in (f"/v1/animations/{ani_id}/frames/7", "/v1/artefacts/art_nope/content"):
        r = client.head(missing)  # the GET's problem answer, its body left out
        assert r.status_code == 404 and r.headers["content-type"].startswith("application/problem+json")

"""Posing on demand through the real pose worker: ``celery -A worker.main worker -Q pose`` as a
subprocess on the test Redis (loopback), the API in process, a real (tiny, one-step) avatar file in
the store. The worker beats while it runs, so the API admits the request; its answer is the avatar
posed by fite_core; once it stops, posing answers 503 at once."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from api.core import pointbin
from api.core.db.models import Artefact, Avatar, Subject
from api.core.services import Services
from fite_core.avatar.animate import animate_entry
from fite_core.avatar.artefact import load_avatar
from fite_core.avatar.train import train_avatar
from fite_core.body.loaders import load_body
from fite_core.template.inputs import load_outfit_scans
from testkit.stage2 import TINY_TRAIN, standin_template, with_steps
from tests.api.routes_support import assert_problem, client_for
from tests.e2e.stack import ServiceStack
from tests.service_fixtures import synth_root  # noqa: F401

WAIT_S = 120.0  # a generous bound on the worker's start on a busy machine (awaited, not asserted)


def tiny_avatar(outfit_dir: Path, out: Path) -> Path:
    body = load_body(outfit_dir / "body.npz")
    torch.set_num_threads(1)
    result = train_avatar(
        [load_outfit_scans(outfit_dir, body)], [standin_template(outfit_dir, body)], with_steps(TINY_TRAIN, 1), body
    )
    return result.avatar.save(out)


def store_avatar(services: Services, subject_id: str, path: Path) -> str:
    """The rows of a trained avatar of the subject whose file is ``path`` (put in the store as a worker would)."""
    with services.db.transaction() as s:
        avatar = Avatar(subject_id=subject_id, name="ava", outfit_ids=[])
        s.add(avatar)
        s.flush()
        obj = services.store.put_file(f"avatars/{avatar.id}/avatar.pt", path)
        art = Artefact(
            tenant_id=s.get(Subject, subject_id).tenant_id,
            kind="avatar",
            owner_kind="avatar",
            owner_id=avatar.id,
            key=obj.key,
            filename="avatar.pt",
            size=obj.size,
            sha256=obj.sha256,
            meta={"outfits": ["skirt"]},
        )
        s.add(art)
        s.flush()
        avatar.artefact_id, avatar.outfit_names = art.id, ["skirt"]
        return avatar.id


def await_live(services: Services, want: int, stack: ServiceStack, name: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while services.pose_slots.live_workers() != want:
        if time.monotonic() > deadline:
            pytest.fail(f"the pose worker did not {'start' if want else 'stop'}: {stack.tail(name)}")
        time.sleep(0.2)


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_posing_through_the_real_pose_worker(
    make_services,
    db_url: str,
    redis_url: str,
    synth_root: Path,  # noqa: F811 (the fixture imported above)
    tmp_path: Path,
) -> None:
    services = make_services(pose_timeout_s=60)
    path = tiny_avatar(synth_root / "skirt", tmp_path / "tiny.pt")
    poses = np.zeros((2, 72), np.float32)
    poses[1, 3 * 18 + 2] = -1.2  # left elbow
    stack = ServiceStack(services.settings.data_dir, db_url, redis_url)
    with client_for(services) as c:
        avatar_id = store_avatar(services, c.post("/v1/subjects", json={"name": "posed"}).json()["id"], path)
        url = f"/v1/avatars/{avatar_id}/pose"
        body = {"outfit": "skirt", "poses": poses.tolist(), "encoding": "float32"}
        worker = stack.start_worker("pose", "pose-test")
        try:
            await_live(services, 1, stack, "pose-test")
            r = c.post(url, json=body)
            again = c.post(url, json=body)  # the worker's avatar cache is warm now
        finally:
            stack.stop()
        assert worker.returncode is not None
        await_live(services, 0, stack, "pose-test")  # it left the set when it stopped
        after = c.post(url, json=body)
    assert r.status_code == 200, (r.text, stack.tail("pose-test"))
    assert again.status_code == 200 and again.content == r.content
    decoded = pointbin.decode(r.content)
    avatar = load_avatar(path)
    with torch.no_grad():
        want = animate_entry(
            avatar.build_model(), avatar.outfit("skirt"), avatar.skeleton, avatar.render_config, poses, None
        )
    assert decoded.points.shape == want.points.shape
    np.testing.assert_allclose(decoded.points, want.points, atol=1e-5)
    np.testing.assert_allclose(decoded.normals, want.normals, atol=1e-5)
    assert not np.allclose(decoded.points[0], decoded.points[1], atol=1e-3)  # the elbow bent
    assert_problem(after, 503, "no pose worker is running")
    assert services.redis.zcard("fite:pose:inflight") == 0

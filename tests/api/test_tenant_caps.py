"""Per-tenant caps (api/http/caps.py): jobs queued, animate-queue jobs queued or running, stored bytes.

Each cap is refused with the numbers (what the tenant has, the cap, the setting) and nothing stored
(no row, no file, no task message); under the cap the same request is accepted; another tenant is
not affected. Two concurrent creations at a job cap: exactly one is accepted.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update

from api.core.auth import create_key, create_tenant
from api.core.db.models import Artefact, Job, JobState, Scan
from api.core.services import Services
from api.core.settings import MB
from api.http.app import create_app
from tests.api.routes_support import (  # noqa: F401
    add_animation,
    add_avatar,
    add_scan_rows,
    assert_problem,
    poses_json,
    train_paths_fixture,
)
from tests.api.test_tenancy import world

QUEUED_CAP = 2
ANIMATE_CAP = 1


class Tenant:
    """A tenant's client and its resources: subject, outfit (with training scan rows), trained avatar."""

    def __init__(self, client: TestClient, services: Services, name: str) -> None:
        self.client, self.name = client, name
        self.subject = client.post("/v1/subjects", json={"name": "alice"}).json()["id"]
        self.outfit = client.post(f"/v1/subjects/{self.subject}/outfits", json={"name": "skirt"}).json()["id"]
        add_scan_rows(services, self.outfit, 2)
        self.avatar, _ = add_avatar(services, self.subject, [self.outfit], ["skirt"])

    def template_job(self) -> Any:
        return self.client.post(f"/v1/outfits/{self.outfit}/template-jobs", json={"preset": "tiny"})

    def animation_job(self) -> Any:
        return self.client.post(f"/v1/avatars/{self.avatar}/animations", json={"outfit": "skirt", "motion": "dance"})


def _client(app: Any, services: Services, tenant: str) -> TestClient:
    with services.db.session() as s:
        key = create_key(s, tenant, "caps test").key
    return TestClient(app, raise_server_exceptions=False, headers={"Authorization": f"Bearer {key}"})


@pytest.fixture
def two(make_services, redis_url: str) -> Iterator[tuple[Services, Tenant, Tenant]]:
    services = make_services(auth_mode="keys", tenant_max_queued_jobs=QUEUED_CAP, tenant_max_animate_jobs=ANIMATE_CAP)
    with services.db.session() as s:
        create_tenant(s, "acme")
        create_tenant(s, "globex")
    app = create_app(services=services)
    with _client(app, services, "acme") as a, _client(app, services, "globex") as b:
        yield services, Tenant(a, services, "acme"), Tenant(b, services, "globex")


def _set_state(services: Services, job_id: str, state: JobState) -> None:
    with services.db.transaction() as s:
        s.execute(update(Job).where(Job.id == job_id).values(state=state.value))


def _retry_after(response: Any) -> int:
    return int(response.headers["Retry-After"])


def test_queued_jobs_over_the_cap_answer_429_with_the_numbers_and_nothing_is_kept(two, redis_url: str) -> None:
    services, a, b = two
    made = [a.template_job() for _ in range(QUEUED_CAP)]
    assert [r.status_code for r in made] == [202] * QUEUED_CAP, [r.text for r in made]
    before = world(services, redis_url)
    refused = a.template_job()
    body = assert_problem(
        refused, 429, f"has {QUEUED_CAP} jobs queued", f"cap is {QUEUED_CAP}", "FITE_TENANT_MAX_QUEUED_JOBS"
    )
    assert (body["queued"], body["cap"], body["setting"]) == (QUEUED_CAP, QUEUED_CAP, "FITE_TENANT_MAX_QUEUED_JOBS")
    assert _retry_after(refused) > 0
    # an animation is a queued job too: the queued cap refuses it before the animate cap is reached
    assert_problem(a.animation_job(), 429, "FITE_TENANT_MAX_QUEUED_JOBS")
    assert world(services, redis_url) == before  # no job or animation row, no task sent
    # another tenant is not affected
    assert b.template_job().status_code == 202
    # a running job is no longer waiting: under the cap again
    _set_state(services, made[0].json()["id"], JobState.RUNNING)
    assert a.template_job().status_code == 202
    assert_problem(a.template_job(), 429, "FITE_TENANT_MAX_QUEUED_JOBS")
    # cancelling a queued job frees its place
    assert a.client.post(f"/v1/jobs/{made[1].json()['id']}/cancel").json()["state"] == "cancelled"
    assert a.template_job().status_code == 202


def test_animate_jobs_over_the_cap_answer_429_for_animations_uploads_and_exports(
    two, redis_url: str, tmp_path: Path
) -> None:
    services, a, b = two
    done, _, _ = add_animation(services, a.avatar, tmp_path)  # a computed animation, for an export
    first = a.animation_job()
    assert first.status_code == 202, first.text
    _set_state(services, first.json()["id"], JobState.RUNNING)  # running counts as well as queued
    before = world(services, redis_url)
    refusals = [
        a.animation_job(),
        a.client.post(
            f"/v1/avatars/{a.avatar}/animations/upload",
            files={"poses": ("p.json", poses_json(4))},
            data={"outfit": "skirt"},
        ),
        a.client.post(f"/v1/animations/{done}/exports", json={"format": "glb"}),
    ]
    for refused in refusals:
        body = assert_problem(
            refused, 429, "has 1 animate-queue jobs", f"cap is {ANIMATE_CAP}", "FITE_TENANT_MAX_ANIMATE_JOBS"
        )
        assert (body["animate_jobs"], body["cap"]) == (1, ANIMATE_CAP)
        assert _retry_after(refused) > 0
    assert world(services, redis_url) == before  # no animation row, no pose file, no job, nothing sent
    # the animate cap leaves training jobs alone, and another tenant's animations
    assert a.template_job().status_code == 202
    assert b.animation_job().status_code == 202
    # once the running animation has ended, the tenant is under the cap again
    _set_state(services, first.json()["id"], JobState.SUCCEEDED)
    assert a.client.post(f"/v1/animations/{done}/exports", json={"format": "glb"}).status_code == 202


def _tenant_bytes(services: Services, tenant_id: str, outfit_id: str) -> int:
    with services.db.session() as s:
        scans = s.scalar(select(func.coalesce(func.sum(Scan.size), 0)).where(Scan.outfit_id == outfit_id))
        arts = s.scalar(select(func.coalesce(func.sum(Artefact.size), 0)).where(Artefact.tenant_id == tenant_id))
    return int(scans) + int(arts)


def _tenant_id(services: Services, name: str) -> str:
    from api.core.auth import find_tenant

    with services.db.session() as s:
        return find_tenant(s, name).id


def test_uploads_over_the_storage_cap_answer_413_with_the_numbers_and_nothing_is_kept(
    two, redis_url: str, train_paths: list[Path]
) -> None:
    services, a, b = two
    upload = a.client.post(f"/v1/outfits/{a.outfit}/scans", files={"file": ("s.npz", train_paths[0].read_bytes())})
    assert upload.status_code == 201, upload.text
    size = upload.json()["scans"][0]["size"]  # the normalised scan's stored bytes
    used = _tenant_bytes(services, _tenant_id(services, "acme"), a.outfit)
    assert used > size  # the seeded scan row and the avatar's artefact count too
    services.settings.tenant_max_storage_mb = (used + size // 2) / MB  # room for half a scan more
    cap = int(services.settings.tenant_max_storage_mb * MB)
    before = world(services, redis_url)
    for path in train_paths[:2]:  # the same content again (a shared blob counts again) and another scan
        refused = a.client.post(f"/v1/outfits/{a.outfit}/scans", files={"file": ("s.npz", path.read_bytes())})
        body = assert_problem(refused, 413, f"stores {used} bytes", f"cap of {cap} bytes", "FITE_TENANT_MAX_STORAGE_MB")
        assert (body["used_bytes"], body["cap_bytes"]) == (used, cap)
        assert body["upload_bytes"] > size // 2
    # a pose sequence too (its normalised npz is what would be stored)
    frames = size // (72 * 4) + 10  # random angles: the stored npz cannot be compressed below the room left
    rng = np.random.default_rng(0)
    poses = json.dumps(
        {"poses": rng.uniform(-0.3, 0.3, (frames, 72)).tolist(), "transl": np.zeros((frames, 3)).tolist()}
    ).encode()
    refused = a.client.post(
        f"/v1/avatars/{a.avatar}/animations/upload", files={"poses": ("p.json", poses)}, data={"outfit": "skirt"}
    )
    body = assert_problem(refused, 413, f"stores {used} bytes", "FITE_TENANT_MAX_STORAGE_MB")
    assert body["upload_bytes"] > size // 2
    assert world(services, redis_url) == before  # no row, no file, no job
    # another tenant, storing little, uploads the same content (the shared blob counts for it as well)
    assert (
        b.client.post(
            f"/v1/outfits/{b.outfit}/scans", files={"file": ("s.npz", train_paths[0].read_bytes())}
        ).status_code
        == 201
    )
    # a small pose sequence fits in the room left, and after a deletion a scan fits again
    small = a.client.post(
        f"/v1/avatars/{a.avatar}/animations/upload",
        files={"poses": ("p.json", poses_json(2))},
        data={"outfit": "skirt"},
    )
    assert small.status_code == 202, small.text
    assert a.client.delete(f"/v1/scans/{upload.json()['scans'][0]['id']}").status_code == 204
    again = a.client.post(f"/v1/outfits/{a.outfit}/scans", files={"file": ("s.npz", train_paths[1].read_bytes())})
    assert again.status_code == 201, again.text


def test_storage_is_not_capped_by_default(make_services) -> None:
    assert make_services().settings.tenant_max_storage_mb == 0


@pytest.mark.postgresql
@pytest.mark.parametrize("cap", ["queued", "animate"])
def test_two_concurrent_creations_at_a_job_cap_accept_exactly_one(make_services, redis_url: str, cap: str) -> None:
    services = make_services(
        auth_mode="keys",
        tenant_max_queued_jobs=1 if cap == "queued" else 20,
        tenant_max_animate_jobs=1 if cap == "animate" else 20,
    )
    with services.db.session() as s:
        create_tenant(s, "acme")
    app = create_app(services=services)
    # both requests pass the broker check before either counts: they reach the cap check together
    barrier = threading.Barrier(2, timeout=20)
    require_broker = services.require_broker

    def together() -> None:
        require_broker()
        barrier.wait()

    # two clients (each its own event loop thread), as two API processes would be
    with _client(app, services, "acme") as one, _client(app, services, "acme") as two:
        tenant = Tenant(one, services, "acme")
        services.require_broker = together  # type: ignore[method-assign]
        name = "template_job" if cap == "queued" else "animation_job"
        answers: list[Any] = []

        def create(client: TestClient) -> None:
            answers.append(getattr(Tenant, name)(SimpleNamespace(**{**vars(tenant), "client": client})))

        threads = [threading.Thread(target=create, args=(c,)) for c in (one, two)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert not any(t.is_alive() for t in threads)
    assert sorted(r.status_code for r in answers) == [202, 429], [r.text for r in answers]
    with services.db.session() as s:
        assert s.scalar(select(func.count()).select_from(Job)) == 1

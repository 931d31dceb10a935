"""Liveness, readiness (broker, database, storage), the service with its broker down, and CORS."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from api.core.db.session import Database
from api.core.services import Services
from api.core.storage import open_store
from tests.api.routes_support import (
    add_avatar,
    add_scan_rows,
    add_template,
    assert_nothing_kept,
    assert_problem,
    client_for,
    poses_json,
    snapshot,
)

DOWN = "redis://127.0.0.1:1/0"  # nothing listens there: connections are refused at once
VIEWER = "http://viewer.example"


def test_healthz(client: TestClient) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200
    assert r.json() == {"status": "ok"}


def test_readyz_names_each_dependency(client: TestClient) -> None:
    r = client.get("/readyz")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ready"
    assert set(body["checks"]) == {"broker", "database", "storage"}
    assert all(c["ok"] and c["ms"] >= 0 for c in body["checks"].values())


def test_readyz_with_the_broker_down(make_services) -> None:
    with client_for(make_services(redis_url=DOWN)) as c:
        t0 = time.monotonic()
        r = c.get("/readyz")
        assert time.monotonic() - t0 < 2.0
    assert r.status_code == 503
    body = r.json()
    assert "broker" in body["status"]
    assert not body["checks"]["broker"]["ok"]
    # named in fixed words: no exception text (addresses, driver messages) to a caller without a key
    assert body["checks"]["broker"]["detail"] == "the job queue (Redis broker) does not answer"
    assert body["checks"]["database"]["ok"] and body["checks"]["storage"]["ok"]


def test_readyz_with_the_database_down(services: Services, tmp_path) -> None:
    broken = Services(services.settings, Database("postgresql+psycopg://postgres@127.0.0.1:1/none"), services.store)
    try:
        with client_for(broken, authorized=False) as c:
            r = c.get("/readyz")
    finally:
        broken.close()
    assert r.status_code == 503
    body = r.json()
    assert body["status"] == "unavailable: database"
    assert body["checks"]["broker"]["ok"] and not body["checks"]["database"]["ok"]
    assert body["checks"]["database"]["detail"] == "the database does not answer"
    assert "127.0.0.1" not in r.text and "psycopg" not in r.text.lower()


def test_readyz_with_storage_unusable(services: Services, tmp_path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the store's root should be")
    broken = Services(services.settings, services.db, open_store(blocker))
    with client_for(broken) as c:
        r = c.get("/readyz")
    assert r.status_code == 503
    assert r.json()["status"] == "unavailable: storage"


def _assert_store_full(r, services: Services) -> None:
    assert r.status_code == 503
    body = r.json()
    assert body["status"] == "unavailable: storage"
    assert body["checks"]["storage"]["detail"] == "the artefact store's volume is full"
    assert body["checks"]["database"]["ok"]
    assert str(services.settings.data_dir) not in r.text and "errno" not in r.text.lower()


def test_readyz_names_a_full_data_volume(services: Services, monkeypatch: pytest.MonkeyPatch) -> None:
    import api.core.storage as storage

    real = storage.os.statvfs

    class Full:
        def __init__(self, path: object) -> None:
            self.f_frsize, self.f_bavail = real(path).f_frsize, 3  # 3 blocks free: under MIN_FREE_BYTES

    with client_for(services) as c:
        assert c.get("/readyz").json()["checks"]["storage"]["ok"]
        monkeypatch.setattr(storage.os, "statvfs", Full)
        _assert_store_full(c.get("/readyz"), services)


def test_readyz_names_a_volume_that_refuses_a_write(services: Services, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno
    from pathlib import Path

    def refuse(self: Path, data: bytes) -> int:
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    with client_for(services) as c:
        monkeypatch.setattr(Path, "write_bytes", refuse)  # the free-space figure can lag (reserved blocks, quotas)
        _assert_store_full(c.get("/readyz"), services)
    assert not list((services.store.root / ".tmp").glob("*")), "the probe's file is left behind"


def job_posts(services: Services, client: TestClient) -> dict[str, tuple[str, dict]]:
    """One job-creating request of each kind, each acceptable but for the broker."""
    sub = client.post("/v1/subjects", json={"name": "bob"}).json()
    out = client.post(f"/v1/subjects/{sub['id']}/outfits", json={"name": "skirt"}).json()
    add_scan_rows(services, out["id"], 2)
    add_template(services, out["id"])
    scan_id = add_scan_rows(services, out["id"], 1, split="test")[0]
    avatar_id, _ = add_avatar(services, sub["id"], [out["id"]], ["skirt"])
    return {
        "template": (f"/v1/outfits/{out['id']}/template-jobs", {"json": {"preset": "tiny"}}),
        "avatar": ("/v1/avatars", {"json": {"subject_id": sub["id"], "outfit_ids": [out["id"]]}}),
        "fit_scan": (
            f"/v1/avatars/{avatar_id}/fit-scan-jobs",
            {"json": {"scan_id": scan_id, "outfit": "skirt", "name": "skirt2"}},
        ),
        "animation": (f"/v1/avatars/{avatar_id}/animations", {"json": {"outfit": "skirt"}}),
        "animation_upload": (
            f"/v1/avatars/{avatar_id}/animations/upload",
            {"files": {"poses": ("dance.json", poses_json(4))}, "data": {"outfit": "skirt"}},
        ),
        "pose": (f"/v1/avatars/{avatar_id}/pose", {"json": {"outfit": "skirt", "poses": [[0.0] * 72]}}),
    }


def test_job_creation_with_the_broker_down_is_503_fast_and_stores_nothing(make_services) -> None:
    services = make_services(redis_url=DOWN)
    with client_for(services) as c:
        posts = job_posts(services, c)
        before = snapshot(services)
        for kind, (url, kwargs) in posts.items():
            t0 = time.monotonic()
            r = c.post(url, headers={"Idempotency-Key": f"key-{kind}"}, **kwargs)
            elapsed = time.monotonic() - t0
            body = assert_problem(r, 503, "broker")
            assert r.headers["Retry-After"] == "5", kind
            assert "nothing was stored" in body["detail"], kind
            # no retry loop, no wait for a timeout: a refused connection answers at once. The bound is
            # far above the handling time (ms idle, ~2.6 s seen on a machine at load 12) and far below
            # what a publish retry policy or a connect timeout loop would cost (tens of seconds).
            assert elapsed < 10.0, (kind, elapsed)
            assert_nothing_kept(services, before)


@pytest.fixture
def cors_client(make_services):
    with client_for(make_services(cors_origins=[VIEWER])) as c:
        yield c


def test_cors_preflight_from_the_allowed_origin(cors_client: TestClient) -> None:
    r = cors_client.options(
        "/v1/outfits/out_x/scans",
        headers={
            "Origin": VIEWER,
            "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "Idempotency-Key, Range, Content-Type",
        },
    )
    assert r.status_code == 200
    assert r.headers["access-control-allow-origin"] == VIEWER
    assert "POST" in r.headers["access-control-allow-methods"]
    allowed = r.headers["access-control-allow-headers"].lower()
    assert "idempotency-key" in allowed and "range" in allowed


def test_cors_answers_expose_etag_to_the_allowed_origin(cors_client: TestClient) -> None:
    """The browser reads ETag (and the range headers) of a cross-origin download only when exposed."""
    services = cors_client.app.state.services
    obj = services.store.put_bytes("avatars/ava_c/x.pt", b"weights")
    from api.core.db.models import Artefact

    with services.db.transaction() as s:
        art = Artefact(
            tenant_id="local",
            kind="avatar",
            owner_kind="avatar",
            owner_id="ava_c",
            key=obj.key,
            filename="x.pt",
            size=obj.size,
            sha256=obj.sha256,
        )
        s.add(art)
        s.flush()
        art_id = art.id
    r = cors_client.get(f"/v1/artefacts/{art_id}/content", headers={"Origin": VIEWER})
    assert r.status_code == 200 and r.content == b"weights"
    assert r.headers["access-control-allow-origin"] == VIEWER
    exposed = {h.strip().lower() for h in r.headers["access-control-expose-headers"].split(",")}
    assert {"etag", "content-range", "accept-ranges", "location"} <= exposed
    assert r.headers["etag"] == f'"{obj.sha256}"'
    # problem answers carry the CORS headers too, so the browser can read what was wrong
    r = cors_client.get("/v1/subjects/sub_nope", headers={"Origin": VIEWER})
    assert r.status_code == 404 and r.headers["access-control-allow-origin"] == VIEWER


def test_cors_refuses_other_origins(cors_client: TestClient) -> None:
    r = cors_client.options(
        "/v1/subjects", headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "GET"}
    )
    assert "access-control-allow-origin" not in r.headers
    assert r.status_code == 400
    r = cors_client.get("/v1/subjects", headers={"Origin": "http://evil.example"})
    assert r.status_code == 200
    assert "access-control-allow-origin" not in r.headers


def test_no_cors_headers_without_configured_origins(client: TestClient) -> None:
    r = client.get("/healthz", headers={"Origin": VIEWER})
    assert "access-control-allow-origin" not in r.headers
    r = client.options("/v1/subjects", headers={"Origin": VIEWER, "Access-Control-Request-Method": "GET"})
    assert r.status_code == 405 and "access-control-allow-origin" not in r.headers

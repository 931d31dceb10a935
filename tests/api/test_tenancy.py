"""Isolation of tenants: two tenants on one service, tenant A owning one of every resource (subject,
outfit, scan, template and avatar artefacts, avatar, animation with frames, job).

- Every route that takes an id (built from the app's routes, so that a new route is covered or the
  test says what it lacks) answers tenant B 404 for A's id, exactly as for an id that does not exist,
  and nothing changes (every row of every table, the store, the queues); A's own requests find it.
- Every list shows only the caller's rows (filters by another tenant's ids give nothing).
- Idempotency keys, derived caches (cache_key) and webhook secrets are per tenant; a scan blob shared
  by content survives the deletion by one tenant.
- Migration 0002 moves the rows of a database made before tenants into the tenant ``local``.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, inspect, select, text
from sqlalchemy.exc import IntegrityError

from api.core.auth import create_key, create_tenant
from api.core.db.migrate import downgrade, upgrade
from api.core.db.models import Artefact, Job, Scan, Tenant
from api.core.services import Services
from api.core.webhooks import SIGNATURE_HEADER, verify
from api.http.app import create_app
from tests.api.routes_support import (  # noqa: F401
    add_animation,
    add_avatar,
    add_scan_rows,
    add_template,
    assert_problem,
    stored_files,
    train_paths_fixture,
)
from tests.api.test_auth import app_routes

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
# list routes (GET without an id in the path) and the query parameters that name another resource
LISTS = {
    "/v1/subjects": {},
    "/v1/jobs": {"target_id": "outfit_id"},
    "/v1/avatars": {"subject_id": "subject_id"},
    "/v1/artefacts": {"owner_id": "outfit_id"},
}
NOT_TENANT_DATA = {"/v1/bodies"}  # the server's body models: the same for every tenant
PATH_VALUES = {"k": "0", "format": "glb"}  # path parameters that are not resource ids
POSE = [0.0] * 72


class Tenants:
    """Two tenants with a key and a client each, A's resources (``ids``) and B's own subject and job."""

    def __init__(self, services: Services, app: Any, a: TestClient, b: TestClient) -> None:
        self.services, self.app, self.a, self.b = services, app, a, b
        self.ids: dict[str, str] = {}
        self.b_ids: dict[str, str] = {}


def _client(app: Any, services: Services, tenant: str) -> TestClient:
    with services.db.session() as s:
        key = create_key(s, tenant, "tenancy test").key
    return TestClient(app, raise_server_exceptions=False, headers={"Authorization": f"Bearer {key}"})


@pytest.fixture
def tenants(services: Services, redis_url: str, train_paths: list[Path], tmp_path: Path) -> Iterator[Tenants]:
    with services.db.session() as s:
        create_tenant(s, "acme")
        create_tenant(s, "globex")
    app = create_app(services=services)
    with _client(app, services, "acme") as a, _client(app, services, "globex") as b:
        t = Tenants(services, app, a, b)
        t.ids["subject_id"] = a.post("/v1/subjects", json={"name": "alice"}).json()["id"]
        t.ids["outfit_id"] = a.post(f"/v1/subjects/{t.ids['subject_id']}/outfits", json={"name": "skirt"}).json()["id"]
        with train_paths[0].open("rb") as f:
            r = a.post(f"/v1/outfits/{t.ids['outfit_id']}/scans", files={"file": (train_paths[0].name, f)})
        assert r.status_code == 201, r.text
        t.ids["scan_id"] = r.json()["scans"][0]["id"]
        add_scan_rows(services, t.ids["outfit_id"], 1)
        t.ids["job_id"] = a.post(f"/v1/outfits/{t.ids['outfit_id']}/template-jobs", json={"preset": "tiny"}).json()[
            "id"
        ]
        t.ids["artefact_id"] = add_template(services, t.ids["outfit_id"])
        t.ids["avatar_id"], _ = add_avatar(services, t.ids["subject_id"], [t.ids["outfit_id"]], ["skirt"])
        t.ids["animation_id"], _, _ = add_animation(services, t.ids["avatar_id"], tmp_path)
        # B's own rows, so that B's lists are not empty by accident
        t.b_ids["subject_id"] = b.post("/v1/subjects", json={"name": "bob"}).json()["id"]
        t.b_ids["outfit_id"] = b.post(f"/v1/subjects/{t.b_ids['subject_id']}/outfits", json={"name": "skirt"}).json()[
            "id"
        ]
        add_scan_rows(services, t.b_ids["outfit_id"], 2)
        t.b_ids["job_id"] = b.post(f"/v1/outfits/{t.b_ids['outfit_id']}/template-jobs", json={}).json()["id"]
        yield t


def request_body(method: str, path: str, ids: dict[str, str], train_paths: list[Path]) -> dict[str, Any]:
    """A request the route would accept from A (so that B's 404 comes from the tenant, not the schema)."""
    if method != "POST":
        return {}
    if path.endswith("/scans"):
        return {"files": {"file": ("s.npz", train_paths[1].read_bytes())}}
    if path.endswith("/animations/upload"):
        poses = json.dumps({"poses": [POSE, POSE]}).encode()
        return {"files": {"poses": ("p.json", poses)}, "data": {"outfit": "skirt"}}
    bodies = {
        "/outfits": {"name": "jacket"},
        "/template-jobs": {"preset": "tiny"},
        "/fit-scan-jobs": {"scan_id": ids["scan_id"], "outfit": "skirt", "name": "new"},
        "/pose": {"outfit": "skirt", "poses": [POSE]},
        "/animations": {"outfit": "skirt", "motion": "dance"},
        "/exports": {"format": "glb"},
    }
    for suffix, body in bodies.items():
        if path.endswith(suffix):
            return {"json": body}
    return {"json": {}}


def world(services: Services, redis_url: str) -> dict[str, Any]:
    """Every row of every table, the stored files and the queued task messages."""
    with services.db.session() as s:
        tables = {
            name: sorted(map(repr, s.execute(text(f"SELECT * FROM {name}")).all()))
            for name in inspect(s.get_bind()).get_table_names()
        }
    r = redis.Redis.from_url(redis_url)
    try:
        queues = {q: r.llen(q) for q in ("train", "animate")}
    finally:
        r.close()
    return {"tables": tables, "files": stored_files(services), "queues": queues}


def missing_id(ident: str) -> str:
    prefix, _, rest = ident.partition("_")
    return f"{prefix}_{'0' * len(rest)}"


def test_another_tenants_ids_answer_404_as_missing_ones_on_every_route(
    tenants: Tenants, redis_url: str, train_paths: list[Path]
) -> None:
    t = tenants
    before = world(t.services, redis_url)
    checked: list[str] = []
    for method, path, params in app_routes(t.app):
        if not path.startswith("/v1/") or not params:
            continue
        unknown = [p for p in params if p not in t.ids and p not in PATH_VALUES]
        assert not unknown, f"{method} {path}: add an id of A's for {unknown} to the tenants fixture (or PATH_VALUES)"
        values = {p: t.ids.get(p, PATH_VALUES.get(p)) for p in params}
        url = path.format(**values)
        body = request_body(method, path, t.ids, train_paths)
        other = t.b.request(method, url, **body)
        missing_url = path.format(**{p: missing_id(v) if p in t.ids else v for p, v in values.items()})
        missing = t.b.request(method, missing_url, **body)
        what = f"{method} {path}"
        assert missing.status_code == 404, (what, missing.status_code, missing.text[:300])
        got = assert_problem(other, 404)
        expected = missing.json()
        for p, v in values.items():
            if p in t.ids:
                got = json.loads(json.dumps(got).replace(v, missing_id(v)))
        assert got == expected | {"instance": got.get("instance")}, what
        assert got["instance"] == missing_url, what
        checked.append(what)
    assert len(checked) >= 30, checked
    assert world(t.services, redis_url) == before, "a request of another tenant changed something"

    # A's own requests find each resource (so that B's 404s are not a test artefact)
    for method, path, params in app_routes(t.app):
        if method != "GET" or not path.startswith("/v1/") or not params or path.endswith("/events"):
            continue
        r = t.a.get(path.format(**{p: t.ids.get(p, PATH_VALUES.get(p)) for p in params}))
        for p in params:
            if p in t.ids:
                assert repr(t.ids[p]) not in r.text, (path, r.status_code, r.text[:300])
        assert r.status_code < 500, (path, r.text[:300])


def test_ids_named_in_a_body_are_scoped_too(tenants: Tenants, train_paths: list[Path], redis_url: str) -> None:
    t = tenants
    before = world(t.services, redis_url)
    body = {"subject_id": t.ids["subject_id"], "outfit_ids": [t.ids["outfit_id"]], "baseline": "pop"}
    assert_problem(t.b.post("/v1/avatars", json=body), 404, f"no subject {t.ids['subject_id']!r}")
    # B's own subject with A's outfit, B's own avatar with A's scan: refused as unknown ids
    body = {"subject_id": t.b_ids["subject_id"], "outfit_ids": [t.ids["outfit_id"]], "baseline": "pop"}
    assert_problem(t.b.post("/v1/avatars", json=body), 422, f"no outfit {t.ids['outfit_id']!r}")
    b_avatar, _ = add_avatar(t.services, t.b_ids["subject_id"], [t.b_ids["outfit_id"]], ["skirt"])
    before = world(t.services, redis_url)
    r = t.b.post(f"/v1/avatars/{b_avatar}/fit-scan-jobs", json={"scan_id": t.ids["scan_id"], "outfit": "skirt"})
    assert_problem(r, 422, f"no scan {t.ids['scan_id']!r}")
    assert world(t.services, redis_url) == before


def test_lists_show_only_the_callers_rows(tenants: Tenants) -> None:
    t = tenants
    lists = [p for m, p, params in app_routes(t.app) if m == "GET" and p.startswith("/v1/") and not params]
    assert set(lists) == set(LISTS) | NOT_TENANT_DATA, "a new list route: add it to LISTS (what it filters by)"
    for path, filters in LISTS.items():
        a_items = t.a.get(path).json()["items"]
        b_items = t.b.get(path).json()["items"]
        assert a_items, path
        a_ids, b_ids = {i["id"] for i in a_items}, {i["id"] for i in b_items}
        assert not a_ids & b_ids, path
        assert not set(t.ids.values()) & b_ids, path
        assert not set(t.b_ids.values()) & a_ids, path
        for param, which in filters.items():
            page = t.b.get(path, params={param: t.ids[which]}).json()
            assert page["items"] == [] and page["total"] == 0, (path, param)
            assert t.a.get(path, params={param: t.ids[which]}).json()["total"] >= 1, (path, param)
    assert {i["id"] for i in t.b.get("/v1/subjects").json()["items"]} == {t.b_ids["subject_id"]}
    assert {i["id"] for i in t.b.get("/v1/jobs").json()["items"]} == {t.b_ids["job_id"]}
    assert t.b.get("/v1/artefacts").json()["total"] == 0 and t.b.get("/v1/avatars").json()["total"] == 0


@BOTH_DATABASES
def test_idempotency_keys_are_per_tenant(tenants: Tenants) -> None:
    t = tenants
    headers = {"Idempotency-Key": "nightly-1"}
    body = {"preset": "tiny", "steps": 5}
    ja = t.a.post(f"/v1/outfits/{t.ids['outfit_id']}/template-jobs", json=body, headers=headers)
    jb = t.b.post(f"/v1/outfits/{t.b_ids['outfit_id']}/template-jobs", json=body, headers=headers)
    assert ja.status_code == jb.status_code == 202, (ja.text, jb.text)
    assert ja.json()["id"] != jb.json()["id"]
    again = t.a.post(f"/v1/outfits/{t.ids['outfit_id']}/template-jobs", json=body, headers=headers)
    assert again.json()["id"] == ja.json()["id"]
    with t.services.db.session() as s:
        assert {s.get(Job, j.json()["id"]).tenant_id for j in (ja, jb)} == {
            s.scalars(select(Tenant.id).where(Tenant.name == n)).one() for n in ("acme", "globex")
        }


@pytest.mark.postgresql  # the unique constraint per tenant, on both databases
def test_derived_caches_are_per_tenant(tenants: Tenants) -> None:
    """A twin with the same cache key is the tenant's own row; only a row of the same tenant is shared."""
    from worker.inputs import store_artefact

    t = tenants
    with t.services.db.session() as s:
        tid = {n: s.scalars(select(Tenant.id).where(Tenant.name == n)).one() for n in ("acme", "globex")}

    def store(tenant: str, job: str, tmp: Path) -> Artefact:
        ctx = SimpleNamespace(services=t.services, job_id=job, tenant_id=tid[tenant])
        path = tmp / f"{job}.npz"
        path.write_bytes(b"field of the same body")
        return store_artefact(
            ctx, path, f"skinning/fp_32/{job}.npz", kind="skinning", owner_kind="subject", owner_id="sub_x",
            filename="skinning_32.npz", cache_key="skinning:fp:32",
        )  # fmt: skip

    tmp = t.services.settings.data_dir
    first = store("acme", "job_a1", tmp)
    other = store("globex", "job_b1", tmp)
    twin = store("acme", "job_a2", tmp)
    assert other.id != first.id and other.tenant_id == tid["globex"]
    assert twin.id == first.id  # the same tenant's row is reused
    with t.services.db.session() as s:
        rows = s.scalars(select(Artefact).where(Artefact.cache_key == "skinning:fp:32")).all()
        assert sorted(r.tenant_id for r in rows) == sorted(tid.values())
        s.add(Artefact(**{**_artefact_fields(rows[0]), "id": "art_dup"}))
        with pytest.raises(IntegrityError):
            s.commit()


def _artefact_fields(a: Artefact) -> dict[str, Any]:
    return {c.key: getattr(a, c.key) for c in inspect(Artefact).mapper.column_attrs}


def test_a_blob_shared_by_content_survives_the_other_tenants_delete(tenants: Tenants, train_paths: list[Path]) -> None:
    t = tenants
    with train_paths[0].open("rb") as f:
        r = t.b.post(f"/v1/outfits/{t.b_ids['outfit_id']}/scans", files={"file": ("same.npz", f)})
    b_scan = r.json()["scans"][0]
    with t.services.db.session() as s:
        key = s.get(Scan, t.ids["scan_id"]).key
    assert b_scan["sha256"] == t.a.get(f"/v1/scans/{t.ids['scan_id']}").json()["sha256"]
    assert t.b.delete(f"/v1/subjects/{t.b_ids['subject_id']}").status_code == 204
    assert t.services.store.exists(key)
    assert t.a.get(f"/v1/scans/{t.ids['scan_id']}").status_code == 200
    assert t.a.delete(f"/v1/scans/{t.ids['scan_id']}").status_code == 204
    assert not t.services.store.exists(key)


class _Hook(BaseHTTPRequestHandler):
    received: list[tuple[dict, bytes]] = []

    def do_POST(self) -> None:  # noqa: N802 (http.server's name)
        _Hook.received.append((dict(self.headers), self.rfile.read(int(self.headers["Content-Length"]))))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args) -> None:
        pass


def test_webhooks_are_signed_with_the_tenants_own_secret(tenants: Tenants, monkeypatch) -> None:
    t = tenants
    monkeypatch.setattr(t.services.settings, "webhook_allow_private", True)  # the receiver is on loopback
    server = HTTPServer(("127.0.0.1", 0), _Hook)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    _Hook.received = []
    try:
        url = f"http://127.0.0.1:{server.server_port}/hook"
        job = t.b.post(f"/v1/outfits/{t.b_ids['outfit_id']}/template-jobs", json={"webhook_url": url}).json()
        t.b.post(f"/v1/jobs/{job['id']}/cancel")
        assert t.services.webhooks.join(10)
    finally:
        server.shutdown()
        thread.join()
    ((headers, body),) = _Hook.received
    with t.services.db.session() as s:
        secret = s.scalars(select(Tenant.webhook_secret).where(Tenant.name == "globex")).one()
    assert secret and secret != t.services.settings.webhook_secret
    assert verify(secret, body, headers[SIGNATURE_HEADER])
    assert not verify(t.services.settings.webhook_secret, body, headers[SIGNATURE_HEADER])


# ---- migration 0002 -----------------------------------------------------------------------------


def _insert(conn: Any, table: str, **values: Any) -> None:
    cols = ", ".join(values)
    conn.execute(text(f"INSERT INTO {table} ({cols}) VALUES ({', '.join(':' + c for c in values)})"), values)


@BOTH_DATABASES
@pytest.mark.fresh_db  # it downgrades and upgrades its database
def test_migration_0002_moves_existing_rows_into_the_local_tenant(db_url: str) -> None:
    downgrade(db_url, "base")
    upgrade(db_url, "0001")
    now = "2026-12-01 10:00:00"
    engine = create_engine(db_url)
    with engine.begin() as c:
        _insert(c, "subjects", id="sub_1", name="a", body="default", body_fingerprint="fp", created_at=now)
        _insert(c, "outfits", id="out_1", subject_id="sub_1", name="skirt", created_at=now)
        _insert(
            c, "scans", id="scn_1", outfit_id="out_1", split="train", key="scans/x.npz", sha256="0" * 64, size=1,
            filename="x.npz", summary="{}", created_at=now,
        )  # fmt: skip
        _insert(
            c, "artefacts", id="art_1", kind="skinning", owner_kind="subject", owner_id="sub_1", key="k", filename="f",
            media_type="x", size=1, sha256="0" * 64, cache_key="skinning:fp:32", meta="{}", created_at=now,
        )  # fmt: skip
        _insert(
            c, "avatars", id="ava_1", subject_id="sub_1", name="v", outfit_ids="[]", outfit_names="[]", created_at=now
        )
        _insert(c, "animations", id="ani_1", avatar_id="ava_1", outfit="skirt", method="fite", motion="dance",
                frame_sha256="[]", created_at=now)  # fmt: skip
        _insert(
            c, "jobs", id="job_1", kind="template", state="succeeded", target_id="out_1", params="{}", created_at=now,
            log_tail="", cancel_requested=False, idempotency_key="k1", attempts=1, result="{}",
        )  # fmt: skip
    engine.dispose()
    upgrade(db_url)
    engine = create_engine(db_url)
    try:
        with engine.begin() as c:
            for table in ("subjects", "jobs", "artefacts"):
                assert c.execute(text(f"SELECT tenant_id FROM {table}")).scalars().all() == ["local"], table
            for table in ("outfits", "scans", "avatars", "animations"):  # children kept (no cascade on the copy)
                assert c.execute(text(f"SELECT COUNT(*) FROM {table}")).scalar() == 1, table
            assert c.execute(text("SELECT name, webhook_secret FROM tenants")).all() == [("local", None)]
            c.execute(text("INSERT INTO tenants (id, name, created_at) VALUES ('ten_b', 'b', :t)"), {"t": now})
            # idempotency and cache keys: unique per tenant
            _insert(
                c, "jobs", id="job_2", tenant_id="ten_b", kind="template", state="queued", target_id="out_x",
                params="{}", created_at=now, log_tail="", cancel_requested=False, idempotency_key="k1", attempts=0,
                result="{}",
            )  # fmt: skip
        with pytest.raises(IntegrityError), engine.begin() as c:
            _insert(
                c, "jobs", id="job_3", tenant_id="local", kind="template", state="queued", target_id="out_x",
                params="{}", created_at=now, log_tail="", cancel_requested=False, idempotency_key="k1", attempts=0,
                result="{}",
            )  # fmt: skip
        with pytest.raises(RuntimeError, match="belong to tenants other than 'local'"):
            downgrade(db_url, "0001")
        with engine.begin() as c:
            c.execute(text("DELETE FROM jobs WHERE tenant_id = 'ten_b'"))
    finally:
        engine.dispose()
    downgrade(db_url, "0001")
    engine = create_engine(db_url)
    try:
        with engine.begin() as c:
            assert "tenant_id" not in {col["name"] for col in inspect(c).get_columns("jobs")}
            for table in ("subjects", "outfits", "scans", "artefacts", "avatars", "animations", "jobs"):
                assert c.execute(text(f"SELECT COUNT(*) FROM {table}")).scalar() == 1, table
    finally:
        engine.dispose()
    upgrade(db_url)

"""Scan blobs shared by content across tenants are counted in the rows' transaction (api/core/blobs.py):
a delete of one tenant's scan between another tenant's write of the same blob and its row commit
leaves the file (the race of issue 18), the file goes once no row refers to it, and migration 0004
counts the rows already there (uploaded pose sequences are counted the same way: their sharing is
tested in tests/api/test_routes_avatars.py). On SQLite and PostgreSQL (whose locks differ)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event, select, text

from api.core.auth import create_key, create_tenant
from api.core.blobs import drop_blob, hold_blobs, release_unreferenced
from api.core.db.migrate import downgrade, upgrade
from api.core.db.models import Blob, Scan
from api.core.services import Services
from api.http.app import create_app
from tests.api.routes_support import (  # noqa: F401
    add_scan_rows,
    outfit_fixture,
    subject_fixture,
    train_paths_fixture,
)

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
WAIT_S = 60.0  # bound on each wait for the other thread (a hang fails the test instead of blocking it)


def refs(services: Services, key: str) -> int | None:
    with services.db.session() as s:
        return s.scalar(select(Blob.refs).where(Blob.key == key))


def scan_key(services: Services, scan_id: str) -> str:
    with services.db.session() as s:
        return s.get(Scan, scan_id).key


@pytest.fixture
def two_tenants(make_services) -> Iterator[tuple[Services, TestClient, TestClient, str, str]]:
    """The services in keys mode, clients of tenants acme and globex and an outfit of each."""
    services = make_services(auth_mode="keys")
    clients = []
    with services.db.session() as s:
        for name in ("acme", "globex"):
            create_tenant(s, name)
            clients.append({"Authorization": f"Bearer {create_key(s, name, 'blob test').key}"})
    app = create_app(services=services)
    with TestClient(app, headers=clients[0]) as a, TestClient(app, headers=clients[1]) as b:
        outfits = []
        for c in (a, b):
            sub = c.post("/v1/subjects", json={"name": "p"}).json()
            outfits.append(c.post(f"/v1/subjects/{sub['id']}/outfits", json={"name": "skirt"}).json()["id"])
        yield services, a, b, outfits[0], outfits[1]


def upload(c: TestClient, outfit_id: str, path: Path) -> Any:
    with path.open("rb") as f:
        return c.post(f"/v1/outfits/{outfit_id}/scans", files={"file": (path.name, f)})


def blocked_on_a_lock(services: Services) -> bool:
    """PostgreSQL: a backend of this database waits for a lock on the blob counts."""
    with services.db.engine.connect() as conn:
        return bool(
            conn.execute(
                text(
                    "SELECT count(*) FROM pg_stat_activity WHERE wait_event_type = 'Lock' "
                    "AND datname = current_database() AND query LIKE '%blobs%'"
                )
            ).scalar()
        )


@BOTH_DATABASES
def test_a_delete_between_another_tenants_blob_write_and_row_commit_keeps_the_blob(
    two_tenants, train_paths: list[Path], monkeypatch
) -> None:
    services, a, b, outfit_a, outfit_b = two_tenants
    r = upload(b, outfit_b, train_paths[0])
    assert r.status_code == 201, r.text
    b_scan = r.json()["scans"][0]["id"]
    key = scan_key(services, b_scan)
    assert refs(services, key) == 1

    # A's upload of the same content stops after its blob write, before its row commit
    written, go = threading.Event(), threading.Event()
    put_file = services.store.put_file

    def put_then_wait(k: str, source: Path, *, move: bool = False):
        obj = put_file(k, source, move=move)
        written.set()
        assert go.wait(WAIT_S)
        return obj

    monkeypatch.setattr(services.store, "put_file", put_then_wait)
    answers: dict[str, Any] = {}
    uploader = threading.Thread(target=lambda: answers.update(a=upload(a, outfit_a, train_paths[0])))
    uploader.start()
    assert written.wait(WAIT_S), "A's upload never wrote its blob"

    # B deletes its scan now: its count statement runs while A's transaction holds the key
    counting = threading.Event()

    def spot(_conn, _cursor, statement: str, *_args: object) -> None:
        if statement.lstrip().upper().startswith("UPDATE BLOBS"):
            counting.set()

    event.listen(services.db.engine, "before_cursor_execute", spot)
    deleter = threading.Thread(target=lambda: answers.update(b=b.delete(f"/v1/scans/{b_scan}")))
    deleter.start()
    try:
        assert counting.wait(WAIT_S), "B's delete never counted"
        if services.db.engine.dialect.name == "postgresql":  # B waits for A's row lock (awaited, bounded)
            for _ in range(int(WAIT_S / 0.05)):
                if blocked_on_a_lock(services):
                    break
                threading.Event().wait(0.05)
            else:
                pytest.fail("B's delete did not wait for A's lock on the blob count")
    finally:
        go.set()
        uploader.join(WAIT_S)
        deleter.join(WAIT_S)
        event.remove(services.db.engine, "before_cursor_execute", spot)
    assert answers["a"].status_code == 201, answers["a"].text
    assert answers["b"].status_code == 204, answers["b"].text
    a_scan = answers["a"].json()["scans"][0]["id"]
    assert scan_key(services, a_scan) == key  # one blob, shared by content
    assert services.store.exists(key), "the blob A's committed row refers to was deleted"
    assert refs(services, key) == 1
    # the last reference gone: the file goes (after the commit), its count with it
    assert a.delete(f"/v1/scans/{a_scan}").status_code == 204
    assert not services.store.exists(key) and refs(services, key) is None


@BOTH_DATABASES
def test_an_upload_between_a_delete_and_its_release_keeps_the_blob(services: Services, outfit: dict) -> None:
    (scan_id,) = add_scan_rows(services, outfit["id"], 1)
    key = scan_key(services, scan_id)
    with services.db.session() as s:  # the delete committed its count to 0 ...
        drop_blob(s, key)
        s.delete(s.get(Scan, scan_id))
        s.commit()
    assert refs(services, key) == 0 and services.store.exists(key)
    with services.db.session() as s:  # ... an upload of the same content takes it up again ...
        hold_blobs(s, [key])
        services.store.put_bytes(key, b"the same content")
        s.add(Scan(outfit_id=outfit["id"], key=key, sha256="0" * 64, size=16, filename="again.npz"))
        s.commit()
    assert release_unreferenced(services, [key]) == []  # ... so the delete's release keeps the file
    assert services.store.exists(key) and refs(services, key) == 1


@BOTH_DATABASES
def test_counts_follow_uploads_and_deletes_of_outfits_and_subjects(
    services: Services, client: TestClient, subject: dict, outfit: dict, train_paths: list[Path]
) -> None:
    other = client.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "dress"}).json()["id"]
    for target in (outfit["id"], outfit["id"], other):  # the same content thrice: one blob, three rows
        assert upload(client, target, train_paths[1]).status_code == 201
    with services.db.session() as s:
        (key,) = set(s.scalars(select(Scan.key)).all())
    assert refs(services, key) == 3
    assert client.delete(f"/v1/outfits/{outfit['id']}").status_code == 204
    assert refs(services, key) == 1 and services.store.exists(key)
    assert client.delete(f"/v1/subjects/{subject['id']}").status_code == 204
    assert refs(services, key) is None and not services.store.exists(key)


def test_a_store_error_at_release_keeps_the_count(services: Services, outfit: dict, monkeypatch, caplog) -> None:
    (scan_id,) = add_scan_rows(services, outfit["id"], 1)
    key = scan_key(services, scan_id)
    with services.db.session() as s:
        drop_blob(s, key)
        s.delete(s.get(Scan, scan_id))
        s.commit()

    def broken(_key: str) -> None:
        raise OSError("disk gone")

    monkeypatch.setattr(services.store, "delete", broken)
    assert release_unreferenced(services, [key]) == []
    assert refs(services, key) == 0 and "could not delete the unreferenced file" in caplog.text
    monkeypatch.undo()
    assert release_unreferenced(services, [key]) == [key] and not services.store.exists(key)


@BOTH_DATABASES
@pytest.mark.fresh_db  # it downgrades and upgrades its database
def test_migration_0004_counts_the_scans_and_pose_uploads_there_are(db_url: str) -> None:
    downgrade(db_url, "0002")
    now = "2026-12-01 10:00:00"
    engine = create_engine(db_url)
    try:
        with engine.begin() as c:
            c.execute(
                text(
                    "INSERT INTO subjects (id, tenant_id, name, body, body_fingerprint, created_at) "
                    "VALUES ('s', 'local', 'a', 'default', 'fp', :t)"
                ),
                {"t": now},
            )
            c.execute(
                text("INSERT INTO outfits (id, subject_id, name, created_at) VALUES ('o', 's', 'k', :t)"), {"t": now}
            )
            for i, key in enumerate(("scans/a.npz", "scans/a.npz", "scans/b.npz")):
                c.execute(
                    text(
                        "INSERT INTO scans (id, outfit_id, split, key, sha256, size, filename, summary, created_at) "
                        "VALUES (:id, 'o', 'train', :key, :sha, 1, 'f.npz', '{}', :t)"
                    ),
                    {"id": f"scn_{i}", "key": key, "sha": "0" * 64, "t": now},
                )
            c.execute(
                text(
                    "INSERT INTO avatars (id, subject_id, name, outfit_ids, outfit_names, created_at) "
                    "VALUES ('ava', 's', 'v', '[]', '[]', :t)"
                ),
                {"t": now},
            )
            for i, key in enumerate(("poses/p.npz", "poses/p.npz", None)):
                c.execute(
                    text(
                        "INSERT INTO animations (id, avatar_id, outfit, method, motion, poses_key, frame_sha256, "
                        "created_at) VALUES (:id, 'ava', 'k', 'fite', 'upload', :key, '[]', :t)"
                    ),
                    {"id": f"ani_{i}", "key": key, "t": now},
                )
        upgrade(db_url)
        with engine.begin() as c:
            assert sorted(c.execute(text("SELECT key, refs FROM blobs")).all()) == [
                ("poses/p.npz", 2),
                ("scans/a.npz", 2),
                ("scans/b.npz", 1),
            ]
        downgrade(db_url, "0002")
        with engine.begin() as c:
            assert c.execute(text("SELECT COUNT(*) FROM scans")).scalar() == 3
    finally:
        engine.dispose()
        upgrade(db_url)

"""The per-process key cache (api/core/authcache.py) and the status poll that uses it (one threadpool hop).

Two app instances on one database stand for two API processes (each has its own Services, so its own
cache): a key revoked or deleted through either, through a separate session or by plain SQL answers 401
on the next request of both; a deleted tenant is never served. The auth generation moves on exactly the
changes that can make a cached answer wrong (migration 0006's triggers). The poll's Core read answers
what the ORM reference and the job list answer."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import anyio.to_thread
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, text

from api.core.auth import create_key, create_tenant, revoke_key, rotate_webhook_secret, set_training_limit, touch_tenant
from api.core.authcache import AuthStateMissing, TenantCache, read_generation
from api.core.db.models import ApiKey, Job, Tenant
from api.core.db.session import Database
from api.core.services import Services
from api.http.app import create_app
from api.http.deps import Credentials
from api.http.routes.jobs import read_job_fast, read_job_reference
from tests.api.routes_support import assert_problem
from tests.api.test_auth import assert_401, bearer

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)


@dataclass
class Instance:
    """One app instance (one API process's worth: its own services and key cache) and a keyless client."""

    services: Services
    client: TestClient

    def poll(self, job_id: str, key: str) -> Any:
        return self.client.get(f"/v1/jobs/{job_id}", headers=bearer(key))

    def subjects(self, key: str) -> Any:
        return self.client.get("/v1/subjects", headers=bearer(key))


@pytest.fixture
def two(make_services) -> Iterator[tuple[Instance, Instance]]:  # noqa: ANN001 (a fixture factory)
    """Two keys-mode app instances sharing one database."""
    made = []
    for _ in range(2):
        services = make_services(auth_mode="keys")
        client = TestClient(create_app(services=services), raise_server_exceptions=False)
        made.append(Instance(services, client.__enter__()))
    yield made[0], made[1]
    for inst in made:
        inst.client.__exit__(None, None, None)


def new_key(db: Database, tenant: str = "local", name: str = "") -> tuple[str, str]:
    """(key id, key) of a new key of ``tenant``."""
    with db.session() as s:
        made = create_key(s, tenant, name)
        return made.id, made.key


def add_job(db: Database, tenant_id: str = "local", **kw: Any) -> str:
    with db.transaction() as s:
        job = Job(tenant_id=tenant_id, kind=kw.pop("kind", "template"), target_id=kw.pop("target_id", "out_x"), **kw)
        s.add(job)
        s.flush()
        return job.id


def generation(db: Database) -> int:
    with db.engine.connect() as conn:
        return read_generation(conn)


def outsider(services: Services) -> Database:
    """A database handle of its own, as ``fite keys revoke`` or another process would have."""
    return Database(services.db.url)


def warm(a: Instance, b: Instance, job_id: str, key: str) -> None:
    for inst in (a, b):
        for _ in range(2):  # the second answer comes from the cache
            assert inst.poll(job_id, key).status_code == 200
            assert inst.subjects(key).status_code == 200
        assert inst.services.tenants.stats().hits >= 2


# ---- revocation and deletion across instances -------------------------------------------------


@BOTH_DATABASES
def test_a_key_revoked_elsewhere_answers_401_at_once_in_both_instances(two: tuple[Instance, Instance]) -> None:
    a, b = two
    db = outsider(a.services)
    try:
        key_id, key = new_key(db, name="ci")
        _, kept = new_key(db, name="kept")
        job_id = add_job(db)
        warm(a, b, job_id, key)
        with db.session() as s:
            revoke_key(s, key_id)
        for inst in (a, b):
            assert_401(inst.poll(job_id, key), f"{key_id} was revoked", error="invalid_token")
            assert_401(inst.subjects(key), f"{key_id} was revoked", error="invalid_token")
            assert inst.poll(job_id, kept).status_code == 200
            assert inst.subjects(kept).status_code == 200
    finally:
        db.dispose()


@BOTH_DATABASES
def test_a_key_revoked_through_one_instance_answers_401_in_the_other(two: tuple[Instance, Instance]) -> None:
    a, b = two
    key_id, key = new_key(a.services.db)
    job_id = add_job(a.services.db)
    warm(a, b, job_id, key)
    with a.services.db.session() as s:  # the revoking process's own database handle
        revoke_key(s, key_id)
    assert_401(b.poll(job_id, key), "was revoked")
    assert_401(a.poll(job_id, key), "was revoked")


@BOTH_DATABASES
def test_a_key_deleted_by_plain_sql_is_never_served(two: tuple[Instance, Instance]) -> None:
    a, b = two
    key_id, key = new_key(a.services.db)
    job_id = add_job(a.services.db)
    warm(a, b, job_id, key)
    with a.services.db.engine.begin() as conn:
        conn.execute(text("DELETE FROM api_keys WHERE id = :id"), {"id": key_id})
    for inst in (a, b):
        assert_401(inst.poll(job_id, key), "not valid")
        assert_401(inst.subjects(key), "not valid")


@BOTH_DATABASES
def test_a_deleted_tenant_is_never_served(two: tuple[Instance, Instance]) -> None:
    a, b = two
    with a.services.db.session() as s:
        acme = create_tenant(s, "acme").tenant.id
    _, key = new_key(a.services.db, acme)
    _, local_key = new_key(a.services.db)
    job_id = add_job(a.services.db, tenant_id=acme)
    warm(a, b, job_id, key)
    with a.services.db.engine.begin() as conn:  # its keys and jobs go with it (ON DELETE CASCADE)
        conn.execute(text("DELETE FROM tenants WHERE id = :id"), {"id": acme})
    for inst in (a, b):
        assert_401(inst.poll(job_id, key), "not valid")
        assert_401(inst.subjects(key), "not valid")
        assert inst.subjects(local_key).status_code == 200


def test_a_revoked_key_answers_401_before_a_missing_job_answers_404(two: tuple[Instance, Instance]) -> None:
    a, _ = two
    key_id, key = new_key(a.services.db)
    with a.services.db.session() as s:
        other = create_tenant(s, "acme").tenant.id
    theirs = add_job(a.services.db, tenant_id=other)
    assert_problem(a.poll("job_missing", key), 404, "job")  # an unknown key: checked, then the job looked for
    assert a.subjects(key).status_code == 200  # now cached
    hits = a.services.tenants.stats().hits
    for job_id in ("job_missing", theirs):  # a cached key: the one-statement read finds nothing, then 404
        assert_problem(a.poll(job_id, key), 404, "job")
    assert a.services.tenants.stats().hits == hits + 2
    with a.services.db.session() as s:
        revoke_key(s, key_id)
    for job_id in ("job_missing", theirs):
        assert_401(a.poll(job_id, key), "was revoked")


def test_a_cached_poll_is_one_statement(two: tuple[Instance, Instance]) -> None:
    """The poll of a key the cache knows reads the job and the generation in one statement; a moved
    generation sends it through the key check again."""
    from sqlalchemy import event

    a, _ = two
    _, key = new_key(a.services.db)
    job_id = add_job(a.services.db)
    assert a.poll(job_id, key).status_code == 200
    statements: list[str] = []

    def record(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        statements.append(statement)

    event.listen(a.services.db.engine, "before_cursor_execute", record)
    try:
        assert a.poll(job_id, key).status_code == 200
        assert len(statements) == 1 and "auth_state" in statements[0], statements
        statements.clear()
        with a.services.db.session() as s:  # moves the generation
            set_training_limit(s, "local", 3)
        statements.clear()
        assert a.poll(job_id, key).status_code == 200
        assert len(statements) > 2, statements  # the stale read, the generation, the key look-up, the job
    finally:
        event.remove(a.services.db.engine, "before_cursor_execute", record)


# ---- the generation ---------------------------------------------------------------------------


@BOTH_DATABASES
def test_the_generation_moves_on_every_change_that_matters_and_only_then(services: Services) -> None:
    db = services.db
    moves = []

    def step(change: Any) -> None:
        before = generation(db)
        with db.session() as s:
            change(s)
            s.commit()
        moves.append(generation(db) - before)

    step(lambda s: create_tenant(s, "acme"))
    step(lambda s: create_key(s, "acme", "k"))
    step(lambda s: touch_tenant(s, s.scalars(select(Tenant.id).where(Tenant.name == "acme")).one()))  # claim lock
    step(lambda s: set_training_limit(s, "acme", 2))
    step(lambda s: set_training_limit(s, "acme", 2))  # the same value: the row does not change
    step(lambda s: rotate_webhook_secret(s, "acme"))
    step(lambda s: revoke_key(s, s.scalars(select(ApiKey.id).where(ApiKey.name == "k")).one()))
    step(lambda s: create_key(s, "acme", "k2"))
    step(lambda s: s.execute(text("DELETE FROM api_keys WHERE name = 'k2'")))
    step(lambda s: s.execute(text("DELETE FROM tenants WHERE name = 'acme'")))
    assert moves[:3] == [0, 0, 0], moves
    assert moves[3] > 0 and moves[4] == 0 and moves[5] > 0 and moves[6] > 0, moves
    assert moves[7] == 0 and moves[8] > 0 and moves[9] > 0, moves


def test_a_database_without_the_auth_state_row_is_an_error_not_a_pass(services: Services) -> None:
    with services.db.engine.begin() as conn:
        conn.execute(text("DELETE FROM auth_state"))
    cache = TenantCache()
    with pytest.raises(AuthStateMissing, match="auth_state"):
        cache.tenant(services.db, None)


# ---- the cache itself -------------------------------------------------------------------------


def test_the_cache_serves_a_checked_key_until_the_generation_moves(services: Services) -> None:
    db = services.db
    cache = TenantCache()
    _, key = new_key(db)
    first = cache.tenant(db, key)
    assert cache.tenant(db, key) is first
    assert (cache.stats().hits, cache.stats().misses) == (1, 1)
    with db.session() as s:  # another key's revocation moves the generation: every entry is checked again
        revoke_key(s, new_key(db)[0])
    again = cache.tenant(db, key)
    assert again.id == first.id and again is not first
    assert (cache.stats().hits, cache.stats().misses, cache.stats().entries) == (1, 2, 1)


def test_the_cache_holds_at_most_its_bound_and_keeps_no_key(services: Services) -> None:
    db = services.db
    cache = TenantCache(max_entries=2)
    keys = [new_key(db)[1] for _ in range(3)]
    for key in keys:
        cache.tenant(db, key)
    assert cache.stats().entries == 2
    assert not any(key in repr(cache.__dict__) for key in keys)
    cache.tenant(db, keys[0])  # the oldest was dropped: looked up again
    assert cache.stats().misses == 4
    with pytest.raises(ValueError, match="at least 1"):
        TenantCache(max_entries=0)


def test_a_failed_check_is_not_cached(services: Services) -> None:
    db = services.db
    cache = TenantCache()
    key_id, key = new_key(db)
    forged = key[:-4] + ("AAAA" if not key.endswith("AAAA") else "BBBB")
    for _ in range(2):
        with pytest.raises(Exception, match="not valid"):
            cache.tenant(db, forged)
    assert cache.stats().entries == 0 and cache.stats().misses == 2
    assert cache.tenant(db, key).id == "local"


def test_an_entry_checked_before_a_change_is_never_served_after_it(services: Services) -> None:
    """A lookup that read the generation before a revocation and stores its answer after it: the entry
    carries the old generation, so the next request (which reads the new one) checks the key again."""
    db = services.db
    cache = TenantCache()
    key_id, key = new_key(db)
    with db.engine.connect() as conn:
        before = read_generation(conn)
    with db.session() as s:
        revoke_key(s, key_id)
    cache._put("late", cache.tenant(db, new_key(db)[1]), before)  # a slow thread's late store
    with pytest.raises(Exception, match="was revoked"):
        cache.tenant(db, key)


# ---- the poll route ---------------------------------------------------------------------------


JOB_VARIANTS: list[dict[str, Any]] = [
    {},
    {"state": "running", "stage": "template.train", "step": 3, "total": 10, "fraction": 0.3, "loss": 0.25,
     "eta_s": 12.5, "message": "training", "log_tail": "one\ntwo\n\nthree", "attempts": 2, "resumed_from_step": 2},
    {"state": "failed", "error_what": "training failed", "error_why": "NaN loss", "webhook_url": "https://example.com/h",
     "webhook_status": "failed", "params": {"preset": "tiny", "steps": 5}, "subject_id": "sub_x"},
    {"state": "succeeded", "result": {"artefact_id": "art_1", "train_seconds": 1.5, "nested": {"a": [1, 2]}},
     "cancel_requested": True},
]  # fmt: skip


@BOTH_DATABASES
def test_the_polls_core_read_matches_the_orm_reference_and_the_list(client: TestClient, services: Services) -> None:
    ids = [add_job(services.db, **variant) for variant in JOB_VARIANTS]
    listed = {j["id"]: j for j in client.get("/v1/jobs", params={"limit": 100}).json()["items"]}
    with services.db.session() as s:
        tenant = s.get(Tenant, "local")
        s.expunge(tenant)
    key = client.headers["authorization"].split(" ", 1)[1]
    for job_id in ids:
        fast = read_job_fast(services, Credentials(key=key), job_id)
        assert fast == read_job_reference(services, tenant, job_id)
        r = client.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        assert r.json() == listed[job_id] == fast.model_dump(mode="json")


def test_the_poll_takes_one_threadpool_hop(client: TestClient, services: Services, monkeypatch) -> None:  # noqa: ANN001
    job_id = add_job(services.db)
    assert client.get(f"/v1/jobs/{job_id}").status_code == 200  # the key is checked once (a cache miss)
    hops = []
    original = anyio.to_thread.run_sync

    async def counting(*args: Any, **kwargs: Any) -> Any:
        hops.append(getattr(args[0], "__name__", repr(args[0])))
        return await original(*args, **kwargs)

    monkeypatch.setattr(anyio.to_thread, "run_sync", counting)
    assert client.get(f"/v1/jobs/{job_id}").status_code == 200
    assert len(hops) == 1, hops
    assert client.get("/v1/subjects").status_code == 200
    assert len(hops) > 1  # a route on the generic dependency: the key's hop, then the route's


def test_the_poll_in_open_mode_acts_as_local(make_services) -> None:  # noqa: ANN001
    services = make_services(auth_mode="open")
    job_id = add_job(services.db)
    other = add_job(services.db, tenant_id=_tenant(services, "acme"))
    with TestClient(create_app(services=services), raise_server_exceptions=False) as c:
        assert c.get(f"/v1/jobs/{job_id}").json()["id"] == job_id
        assert c.get(f"/v1/jobs/{job_id}", headers=bearer("anything")).status_code == 200  # keys are ignored
        assert_problem(c.get(f"/v1/jobs/{other}"), 404, "job")


def _tenant(services: Services, name: str) -> str:
    with services.db.session() as s:
        return create_tenant(s, name).tenant.id

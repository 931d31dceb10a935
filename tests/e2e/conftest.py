"""End-to-end fixtures: a migrated database, a Redis, a data dir, and a running service stack.

``shared_stack``: one stack for the whole test run (PostgreSQL, an embedded Redis as `fite serve` runs it,
keys mode, a worker per queue), shared by the e2e tests that do not change it (the pipeline, the exports,
the viewer, the cancellation); each of them acts as a tenant of its own (``SharedStack.tenant``), so that
they stay independent. Those tests carry ``SHARED_GROUP`` (one pytest-xdist worker builds the stack, once).
The tests that kill, restart or fill something make stacks of their own (``stack_factory``)."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from api.client import FiteClient
from tests.e2e.stack import ServiceStack, make_skinning_field
from tests.service_fixtures import TEST_E2E_REDIS_URL, _fresh_db, flushed_redis, shared_dir, synth_root  # noqa: F401

SHARED_GROUP = pytest.mark.xdist_group("e2e_shared_stack")
SHARED_QUEUES = ("train", "animate", "pose")


@dataclass(frozen=True)
class Tenant:
    """A tenant of the shared stack: its API key and the secret its webhooks are signed with."""

    name: str
    key: str
    webhook_secret: str


@dataclass
class SharedStack:
    stack: ServiceStack

    def tenant(self, prefix: str) -> Tenant:
        """A new tenant (``prefix`` and a random suffix) and a key of it, made as `fite tenants create` and
        `fite keys create` make them."""
        from api.core.auth import create_key, create_tenant
        from api.core.db.session import Database

        name = f"{prefix}-{secrets.token_hex(3)}"
        db = Database(self.stack.db_url)
        try:
            with db.session() as s:
                made = create_tenant(s, name)
                key = create_key(s, name, "e2e").key
        finally:
            db.dispose()
        return Tenant(name, key, made.webhook_secret)

    def client(self, tenant: Tenant, timeout: float = 30) -> FiteClient:
        return FiteClient(self.stack.url, timeout=timeout, api_key=tenant.key)

    @contextmanager
    def without_worker(self, queue: str) -> Iterator[None]:
        """No worker on ``queue`` inside the block (its idle worker stopped); one again afterwards, however the
        block ends. Only while no job of that queue runs (the tests of the group run one after another)."""
        name = next(n for n, p in self.stack.workers.items() if n.split("-")[0] == queue)
        self.stack.kill_worker(name)
        try:
            yield
        finally:
            if not any(n.split("-")[0] == queue for n in self.stack.workers):
                self.stack.start_worker(queue, name=f"{queue}-{secrets.token_hex(2)}")

    def start_worker(self, queue: str) -> None:
        self.stack.start_worker(queue, name=f"{queue}-{secrets.token_hex(2)}")


@pytest.fixture(scope="session")
def skinning_field(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default body's skinning field at the stacks' resolution (``tests.e2e.stack.seed_skinning_field``),
    made once per test run and shared by the xdist workers."""
    return shared_dir(tmp_path_factory, "skinning_field", make_skinning_field) / "skinning.npz"


@pytest.fixture(scope="session")
def shared_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SharedStack]:
    from api.serve import embedded_redis

    tmp = tmp_path_factory.mktemp("shared_stack")
    dbs = _fresh_db("postgresql", tmp)
    db = next(dbs)
    server, redis = embedded_redis(tmp / "redis")
    stack = ServiceStack(tmp / "data", db, redis, env_extra={"FITE_AUTH_MODE": "keys"})
    try:
        stack.start_api()
        for queue in SHARED_QUEUES:
            stack.start_worker(queue, name=queue)
        yield SharedStack(stack)
    finally:
        stack.stop()
        server.shutdown()
        next(dbs, None)


@pytest.fixture
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A database of its own, SQLite unless the test names PostgreSQL (indirect params; tests/conftest.py)."""
    yield from _fresh_db(getattr(request, "param", "sqlite"), tmp_path)


@pytest.fixture
def redis_url() -> Iterator[str]:
    yield from flushed_redis(TEST_E2E_REDIS_URL)


@pytest.fixture
def stack_factory(tmp_path: Path, db_url: str, redis_url: str) -> Iterator:  # noqa: F811
    made: list[ServiceStack] = []

    def make(
        redis: str | None = None, db: str | None = None, prefix: list[str] | None = None, **env: str
    ) -> ServiceStack:
        stack = ServiceStack(
            tmp_path / f"data{len(made)}", db or db_url, redis or redis_url, env_extra=env, prefix=list(prefix or [])
        )
        made.append(stack)
        return stack

    yield make
    for s in made:
        s.stop()


@pytest.fixture
def dump_logs(request: pytest.FixtureRequest) -> Iterator[list[ServiceStack]]:
    """Stacks registered here print their logs when the test fails."""
    stacks: list[ServiceStack] = []
    yield stacks
    rep = getattr(request.node, "rep_call", None)
    if rep is not None and rep.failed:
        for s in stacks:
            print(s.all_logs())


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator:
    outcome = yield
    rep = outcome.get_result()
    setattr(item, f"rep_{rep.when}", rep)


def upload_outfit(client: FiteClient, synth: Path, outfit: str = "skirt") -> tuple[dict, dict]:
    subject = client.create_subject("e2e")
    out = client.create_outfit(subject["id"], outfit)
    for path in sorted((synth / outfit / "train").glob("*.npz")):
        client.upload_scan(out["id"], path)
    return subject, out

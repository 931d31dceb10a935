"""End-to-end fixtures: a migrated database, a Redis, a data dir, and a running service stack."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from api.client import FiteClient
from tests.e2e.stack import ServiceStack
from tests.service_fixtures import TEST_E2E_REDIS_URL, _fresh_db, flushed_redis, synth_root  # noqa: F401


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

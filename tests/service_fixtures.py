"""Fixtures shared by the service's tests (tests/api, tests/worker, tests/e2e).

- ``synth_root``: `fite synth` data (outfit ``skirt``, 6 frames: 3 train + 3 test scans), made once.
- ``db_url``: a fresh database per test, on SQLite (a file) and on PostgreSQL (the machine's
  server, database ``test``, one schema per test): the same tests run on both.
- ``redis_url``: the machine's Redis (FITE_TEST_REDIS_URL, default db 9), flushed per test; the
  e2e tests use db 10, so that their workers never answer another suite's messages.
- ``make_services``: Services for a data dir + database + broker (open mode unless ``auth_mode="keys"``
  is passed: tests about something else than authentication act as the tenant ``local``).
- ``api_key``: a new API key (for the tenant ``local`` unless another is named) for a keys-mode client.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
from sqlalchemy import create_engine, text

from api.db.migrate import upgrade
from api.services import Services
from api.settings import Settings

TEST_REDIS_URL = os.environ.get("FITE_TEST_REDIS_URL", "redis://127.0.0.1:6379/9")
TEST_E2E_REDIS_URL = os.environ.get("FITE_TEST_E2E_REDIS_URL", "redis://127.0.0.1:6379/10")  # its own workers
TEST_PG_URL = os.environ.get("FITE_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def make_synth(out: Path, outfits: tuple[str, ...] = ("skirt",), frames: int = 6) -> Path:
    from fite_core.synthetic import generate

    generate(out, list(outfits), frames=frames, seed=0)
    return out


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synth(tmp_path_factory.mktemp("synth"))


def pg_available() -> bool:
    try:
        with create_engine(TEST_PG_URL).connect() as conn:
            conn.execute(text("SELECT 1"))
        return True
    except Exception:
        return False


def pg_schema_url(schema: str) -> str:
    return f"{TEST_PG_URL}?options=-csearch_path%3D{schema}"


def _fresh_db(kind: str, tmp_path: Path) -> Iterator[str]:
    if kind == "sqlite":
        url = f"sqlite:///{tmp_path / 'fite.db'}"
        upgrade(url)
        yield url
        return
    if not pg_available():
        pytest.fail(f"PostgreSQL is not reachable at {TEST_PG_URL} (the service tests need it)")
    schema = f"fite_test_{secrets.token_hex(4)}"
    admin = create_engine(TEST_PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    url = pg_schema_url(schema)
    try:
        upgrade(url)
        yield url
    finally:
        with admin.connect() as conn:
            conn.execute(text(f"DROP SCHEMA {schema} CASCADE"))
        admin.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A migrated empty database: every test that uses it runs on SQLite and on PostgreSQL."""
    yield from _fresh_db(request.param, tmp_path)


def flushed_redis(url: str) -> Iterator[str]:
    client = redis.Redis.from_url(url)
    client.flushdb()
    yield url
    client.flushdb()
    client.close()


@pytest.fixture
def redis_url() -> Iterator[str]:
    yield from flushed_redis(TEST_REDIS_URL)


def test_settings(data_dir: Path, db_url: str, redis_url: str | None, **overrides: object) -> Settings:
    overrides.setdefault("auth_mode", "open")
    overrides.setdefault("trusted_hosts", ["testserver", "localhost", "127.0.0.1"])  # TestClient's host, loopback
    return Settings(data_dir=data_dir, database_url=db_url, redis_url=redis_url, **overrides)


def api_key(services: Services, tenant: str = "local", name: str = "test") -> str:
    """A new key of ``tenant`` (id or name; ``local`` exists in every migrated database)."""
    from api.auth import create_key

    with services.db.session() as s:
        return create_key(s, tenant, name).key


def auth_headers(services: Services, tenant: str = "local") -> dict[str, str]:
    """The Authorization header of a new key of ``tenant`` (nothing in open mode)."""
    if services.settings.auth_mode == "open":
        return {}
    return {"Authorization": f"Bearer {api_key(services, tenant)}"}


@pytest.fixture
def make_services(tmp_path: Path, db_url: str, redis_url: str) -> Iterator:
    made: list[Services] = []

    def make(**overrides: object) -> Services:
        settings = test_settings(tmp_path / "data", db_url, overrides.pop("redis_url", redis_url), **overrides)
        services = Services.from_settings(settings)
        made.append(services)
        return services

    yield make
    for s in made:
        s.close()

"""Fixtures shared by the service's tests (tests/api, tests/worker, tests/e2e).

- ``synth_root``: `fite synth` data (outfit ``skirt``, 6 frames: 3 train + 3 test scans), made once
  per test run and shared by the xdist workers (read it, never write into it).
- ``small_subject_root``: `fite synth --config test` data (outfits ``tight`` and ``skirt``, 6 frames,
  seed 0), made once per test run and shared by the xdist workers: the stage-one and stage-two
  tests' subject (read it, never write into it).
- ``db_url``: a migrated empty database per test, SQLite unless the test asks for PostgreSQL
  (tests/conftest.py: marker ``postgresql``, or ``parametrize("db_url", [...], indirect=True)``).
  SQLite: a copy of a file migrated once per process; PostgreSQL (the machine's server, database
  ``test``): a schema migrated once per process and emptied before each test (marker ``fresh_db``:
  a new schema, for tests that migrate it themselves).
- ``redis_url``: the machine's Redis (FITE_TEST_REDIS_URL, default db 9), flushed per test; the
  e2e tests use db 10 (FITE_TEST_E2E_REDIS_URL), so that their workers never answer another
  suite's messages. Under pytest-xdist each worker moves both numbers up by 2 per worker index
  (gw0: 9 and 10, gw1: 11 and 12; FITE_TEST_REDIS_STRIDE changes the 2).
- ``make_services``: Services for a data dir + database + broker (open mode unless ``auth_mode="keys"``
  is passed: tests about something else than authentication act as the tenant ``local``).
- ``api_key``: a new API key (for the tenant ``local`` unless another is named) for a keys-mode client.
"""

from __future__ import annotations

import fcntl
import os
import secrets
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import pytest
import redis
from sqlalchemy import Engine, create_engine, text

from api.core.db.migrate import upgrade
from api.core.services import Services
from api.core.settings import Settings

TEST_PG_URL = os.environ.get("FITE_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REDIS_DATABASES = 16  # Redis's default: databases 0-15


def xdist_worker() -> tuple[int, int]:
    """(index, count) of this pytest-xdist worker (``gw0`` -> 0); (0, 1) without xdist."""
    name = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    return (int(name.removeprefix("gw")), count) if name.startswith("gw") else (0, 1)


def worker_redis_url(url: str, index: int, count: int, stride: int) -> str:
    """``url`` with its database number moved up by ``stride`` per xdist worker (gw0: the number itself;
    gw1: it plus ``stride``, ...), so that parallel workers never flush each other's Redis."""
    parts = urlsplit(url)
    base = int(parts.path.lstrip("/") or 0)
    last = base + stride * (count - 1)
    if last >= REDIS_DATABASES:
        raise ValueError(
            f"{url}: {count} xdist workers at a stride of {stride} need Redis databases {base}..{last}; "
            f"Redis has 0..{REDIS_DATABASES - 1} (choose a lower FITE_TEST_REDIS_URL / FITE_TEST_E2E_REDIS_URL "
            "database, fewer workers or FITE_TEST_REDIS_STRIDE)"
        )
    return urlunsplit(parts._replace(path=f"/{base + stride * index}"))


_WORKER, _WORKERS = xdist_worker()
# the stride is 2 so that the two urls' default databases (9 and 10) stay apart: gw0 9/10, gw1 11/12, ...
_STRIDE = int(os.environ.get("FITE_TEST_REDIS_STRIDE", "2"))
TEST_REDIS_URL = worker_redis_url(
    os.environ.get("FITE_TEST_REDIS_URL", "redis://127.0.0.1:6379/9"), _WORKER, _WORKERS, _STRIDE
)
TEST_E2E_REDIS_URL = worker_redis_url(  # the e2e stacks' workers: never another suite's messages
    os.environ.get("FITE_TEST_E2E_REDIS_URL", "redis://127.0.0.1:6379/10"), _WORKER, _WORKERS, _STRIDE
)


def make_synth(out: Path, outfits: tuple[str, ...] = ("skirt",), frames: int = 6) -> Path:
    from fite_core.synthetic import generate

    generate(out, list(outfits), frames=frames, seed=0)
    return out


SMALL_SUBJECT_OUTFITS = ("tight", "skirt")


def make_small_subject(out: Path) -> Path:
    """The stage-one and stage-two tests' subject: outfits tight and skirt, 6 frames, test preset, seed 0."""
    from fite_core.synthetic import generate

    generate(out, SMALL_SUBJECT_OUTFITS, frames=6, seed=0, config="test")
    return out


def run_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The test run's temporary folder, the same for every xdist worker (each worker's own basetemp
    is a folder in it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def shared_dir(tmp_path_factory: pytest.TempPathFactory, name: str, make: Callable[[Path], object]) -> Path:
    """``run_root/name``, made by ``make`` once per test run: the first xdist worker to ask makes it
    under a file lock, the others wait and read it (for inputs the tests only read)."""
    target = run_root(tmp_path_factory) / name
    done = target / ".complete"
    with open(f"{target}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not done.exists():
                shutil.rmtree(target, ignore_errors=True)  # a half-made one (a worker died making it)
                target.mkdir(parents=True)
                make(target)
                done.touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return target


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return shared_dir(tmp_path_factory, "synth", make_synth)


def small_subject(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run's one copy of :func:`make_small_subject` (``run_root/synth-small``)."""
    return shared_dir(tmp_path_factory, "synth-small", make_small_subject)


@pytest.fixture(scope="session")
def small_subject_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_subject(tmp_path_factory)


def pg_available() -> bool:
    try:
        with create_engine(TEST_PG_URL).connect() as conn:
            conn.execute(text("SELECT 1"))
        return True
    except Exception:
        return False


def pg_schema_url(schema: str) -> str:
    return f"{TEST_PG_URL}?options=-csearch_path%3D{schema}"


def _require_pg() -> None:
    if not pg_available():
        pytest.fail(f"PostgreSQL is not reachable at {TEST_PG_URL} (the service tests need it)")


def _admin() -> Engine:
    return create_engine(TEST_PG_URL, isolation_level="AUTOCOMMIT")


def _new_pg_schema() -> tuple[str, str]:
    """A new migrated schema: (name, url)."""
    schema = f"fite_test_{secrets.token_hex(4)}"
    admin = _admin()
    try:
        with admin.connect() as conn:
            conn.execute(text(f"CREATE SCHEMA {schema}"))
    finally:
        admin.dispose()
    url = pg_schema_url(schema)
    upgrade(url)
    return schema, url


def _drop_pg_schema(schema: str) -> None:
    admin = _admin()
    try:
        with admin.connect() as conn:
            conn.execute(text(f"DROP SCHEMA IF EXISTS {schema} CASCADE"))
    finally:
        admin.dispose()


_SQLITE_TEMPLATE: dict[str, Path] = {}


def migrated_sqlite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One SQLite file migrated once per test process (each test gets a copy of it)."""
    if "path" not in _SQLITE_TEMPLATE:
        path = tmp_path_factory.mktemp("migrated") / "fite.db"
        upgrade(f"sqlite:///{path}")
        _SQLITE_TEMPLATE["path"] = path
    return _SQLITE_TEMPLATE["path"]


def _copy_sqlite(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> str:
    target = tmp_path / "fite.db"
    shutil.copyfile(migrated_sqlite(tmp_path_factory), target)
    return f"sqlite:///{target}"


@dataclass
class SharedSchema:
    """A PostgreSQL schema migrated once per test process and emptied before each test that uses it:
    every row deleted (children first), then the rows the migrations seed (the tenant ``local``) put
    back, in milliseconds where a new schema and its migrations take a third of a second."""

    schema: str
    url: str
    seed: dict[str, list[dict]]

    @classmethod
    def create(cls) -> SharedSchema:
        schema, url = _new_pg_schema()
        engine = create_engine(url)
        try:
            with engine.connect() as conn:
                seed = {t.name: [dict(r) for r in conn.execute(t.select()).mappings()] for t in _tables()}
        finally:
            engine.dispose()
        return cls(schema, url, {name: rows for name, rows in seed.items() if rows})

    def reset(self) -> bool:
        """Back to the freshly migrated state; False when that failed (a lock held past the timeout: a
        connection an earlier test leaked), so that the caller starts a new schema instead."""
        engine = create_engine(self.url)
        try:
            with engine.begin() as conn:
                conn.execute(text("SET LOCAL lock_timeout = '10s'"))
                for table in reversed(_tables()):
                    conn.execute(table.delete())
                for table in _tables():
                    if table.name in self.seed:
                        conn.execute(table.insert(), self.seed[table.name])
            return True
        except Exception:
            return False
        finally:
            engine.dispose()


def _tables() -> list:
    from api.core.db.models import Base

    return list(Base.metadata.sorted_tables)


_SHARED_PG: dict[str, SharedSchema] = {}


def shared_pg_url(config: pytest.Config) -> str:
    """The url of this process's shared schema, emptied (dropped when the test run ends)."""
    shared = _SHARED_PG.get("schema")
    if shared is not None and shared.reset():
        return shared.url
    _require_pg()
    if shared is not None:
        _drop_pg_schema(shared.schema)
    else:
        config.add_cleanup(lambda: _drop_pg_schema(_SHARED_PG.pop("schema").schema))
    _SHARED_PG["schema"] = shared = SharedSchema.create()
    return shared.url


def _fresh_db(kind: str, tmp_path: Path) -> Iterator[str]:
    """A database of its own (a new SQLite file or a new PostgreSQL schema, both migrated), for the
    live stacks and the tests that change the schema (marker ``fresh_db``)."""
    if kind == "sqlite":
        url = f"sqlite:///{tmp_path / 'fite.db'}"
        upgrade(url)
        yield url
        return
    _require_pg()
    schema, url = _new_pg_schema()
    try:
        yield url
    finally:
        _drop_pg_schema(schema)


@pytest.fixture
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A migrated empty database, SQLite unless the test asks for PostgreSQL (tests/conftest.py: the
    marker ``postgresql`` runs a test on both, ``parametrize("db_url", [...], indirect=True)`` names
    them). SQLite: a copy of a file migrated once per run; PostgreSQL: a schema migrated once per run
    and emptied before each test, or a new schema for the tests marked ``fresh_db`` (migrations)."""
    kind = getattr(request, "param", "sqlite")
    if request.node.get_closest_marker("fresh_db") is not None or kind not in ("sqlite", "postgresql"):
        yield from _fresh_db(kind, tmp_path)
    elif kind == "sqlite":
        yield _copy_sqlite(request.getfixturevalue("tmp_path_factory"), tmp_path)
    else:
        yield shared_pg_url(request.config)


def flushed_redis(url: str) -> Iterator[str]:
    client = redis.Redis.from_url(url)
    client.flushdb()
    yield url
    client.flushdb()
    client.close()


@pytest.fixture
def redis_url() -> Iterator[str]:
    yield from flushed_redis(TEST_REDIS_URL)


def service_settings(data_dir: Path, db_url: str, redis_url: str | None, **overrides: object) -> Settings:
    overrides.setdefault("auth_mode", "open")
    overrides.setdefault("trusted_hosts", ["testserver", "localhost", "127.0.0.1"])  # TestClient's host, loopback
    return Settings(data_dir=data_dir, database_url=db_url, redis_url=redis_url, **overrides)


def api_key(services: Services, tenant: str = "local", name: str = "test") -> str:
    """A new key of ``tenant`` (id or name; ``local`` exists in every migrated database)."""
    from api.core.auth import create_key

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
        settings = service_settings(tmp_path / "data", db_url, overrides.pop("redis_url", redis_url), **overrides)
        services = Services.from_settings(settings)
        made.append(services)
        return services

    yield make
    for s in made:
        s.close()

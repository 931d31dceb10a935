"""The test suite's own database and Redis fixtures (tests/service_fixtures.py): each xdist worker its
own Redis databases, each test an empty migrated database whichever it runs on."""

from __future__ import annotations

import pytest
from sqlalchemy import create_engine, text

from tests.service_fixtures import SharedSchema, _drop_pg_schema, db_url, worker_redis_url  # noqa: F401


def test_each_xdist_worker_moves_the_redis_database_up_by_the_stride():
    url = "redis://127.0.0.1:6379/9"
    assert worker_redis_url(url, 0, 1, 2) == url
    assert [worker_redis_url(url, i, 2, 2) for i in range(2)] == [url, "redis://127.0.0.1:6379/11"]
    assert worker_redis_url("redis://:pw@h:1/3?x=1", 2, 3, 1) == "redis://:pw@h:1/5?x=1"
    with pytest.raises(ValueError, match=r"databases 10\.\.16"):
        worker_redis_url("redis://127.0.0.1:6379/10", 0, 4, 2)


def _rows(url: str) -> tuple[int, int]:
    engine = create_engine(url)
    try:
        with engine.connect() as c:
            return (c.execute(text("SELECT count(*) FROM tenants")).scalar_one(),
                    c.execute(text("SELECT count(*) FROM subjects")).scalar_one())  # fmt: skip
    finally:
        engine.dispose()


def _add_rows(url: str) -> None:
    engine = create_engine(url)
    try:
        with engine.begin() as c:
            c.execute(text("INSERT INTO tenants (id, name, created_at) VALUES ('ten_x', 'x', CURRENT_TIMESTAMP)"))
            c.execute(
                text(
                    "INSERT INTO subjects (id, tenant_id, name, body, body_fingerprint, created_at) "
                    "VALUES ('sub_x', 'ten_x', 's', 'default', 'fp', CURRENT_TIMESTAMP)"
                )
            )
    finally:
        engine.dispose()


@pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
def test_a_test_database_starts_migrated_and_empty_but_for_the_local_tenant(db_url: str):  # noqa: F811
    assert _rows(db_url) == (1, 0)
    _add_rows(db_url)  # the next test on this database (a copy of the file, the emptied schema) sees none
    assert _rows(db_url) == (2, 1)


def test_the_shared_schema_is_emptied_back_to_its_migrated_rows():
    shared = SharedSchema.create()
    try:
        # the migrated rows: the local tenant and the auth generation's one row
        assert set(shared.seed) == {"tenants", "auth_state"} and _rows(shared.url) == (1, 0)
        _add_rows(shared.url)
        assert shared.reset() and _rows(shared.url) == (1, 0)
    finally:
        _drop_pg_schema(shared.schema)

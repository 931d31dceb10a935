"""A tenant's own caps (``fite tenants set-caps``, the tenant row's max_queued_jobs, max_animate_jobs,
max_storage_mb) override the settings' FITE_TENANT_MAX_* for that tenant only; the refusal names
the tenant's cap; --reset puts the defaults back; bad values exit 2; migration 0005 round-trips."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, inspect
from typer.testing import CliRunner

from api.core.db.migrate import downgrade, upgrade
from api.core.db.models import Tenant as TenantRow
from api.core.settings import MB
from api.http.caps import OWN_CAP, storage_used
from tests.api.routes_support import assert_problem, poses_json, train_paths_fixture  # noqa: F401
from tests.api.test_tenant_caps import QUEUED_CAP, two  # noqa: F401


@pytest.fixture
def fite(two) -> Any:  # noqa: F811
    """``fite ARGS...`` in-process on the services' database: (exit code, output)."""
    from api.cli import app

    services = two[0]
    env = {"DATABASE_URL": services.settings.sqlalchemy_url, "FITE_DATA_DIR": str(services.settings.data_dir)}

    def run(*args: str) -> tuple[int, str]:
        r = CliRunner().invoke(app, list(args), env=env)
        return r.exit_code, r.stdout + r.stderr

    return run


def _row(services, name: str) -> TenantRow:
    from sqlalchemy import select

    with services.db.session() as s:
        return s.scalars(select(TenantRow).where(TenantRow.name == name)).one()


def test_a_tenants_own_job_caps_override_the_settings(two, fite) -> None:  # noqa: F811
    services, acme, globex = two
    code, out = fite("tenants", "set-caps", "acme", "--max-queued-jobs", "1", "--max-animate-jobs", "3")
    assert code == 0 and "max queued jobs 1, max animate jobs 3, max storage MiB default" in out, out
    assert acme.template_job().status_code == 202
    refused = acme.template_job()
    body = assert_problem(refused, 429, "the cap is 1", "fite tenants set-caps --max-queued-jobs")
    assert (body["queued"], body["cap"], body["setting"]) == (1, 1, OWN_CAP)
    for _ in range(QUEUED_CAP):  # globex keeps the settings' cap
        assert globex.template_job().status_code == 202
    assert_problem(globex.template_job(), 429, "FITE_TENANT_MAX_QUEUED_JOBS")
    code, out = fite("tenants", "set-caps", "acme", "--reset")
    assert code == 0 and "max queued jobs default, max animate jobs default" in out
    row = _row(services, "acme")
    assert (row.max_queued_jobs, row.max_animate_jobs, row.max_storage_mb) == (None, None, None)
    assert acme.template_job().status_code == 202  # the settings' cap of 2 again


def test_a_tenants_own_storage_cap(two, fite, train_paths: list[Path]) -> None:  # noqa: F811
    services, acme, globex = two
    with services.db.session() as s:
        used = storage_used(s, _row(services, "acme").id)
    mib = (used + 1) / MB  # no room for another scan
    assert fite("tenants", "set-caps", "acme", "--max-storage-mb", f"{mib:.9f}")[0] == 0
    with train_paths[0].open("rb") as f:
        r = acme.client.post(f"/v1/outfits/{acme.outfit}/scans", files={"file": (train_paths[0].name, f)})
    body = assert_problem(r, 413, "its own", "fite tenants set-caps --max-storage-mb")
    assert body["setting"] == OWN_CAP and body["used_bytes"] == used
    with train_paths[0].open("rb") as f:  # globex: the settings' default, no cap
        assert globex.client.post(f"/v1/outfits/{globex.outfit}/scans", files={"file": ("s.npz", f)}).status_code == 201
    assert fite("tenants", "set-caps", "acme", "--max-storage-mb", "0")[0] == 0  # 0: no cap for acme
    with train_paths[0].open("rb") as f:
        assert acme.client.post(f"/v1/outfits/{acme.outfit}/scans", files={"file": ("s.npz", f)}).status_code == 201


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--max-queued-jobs", "0"], "--max-queued-jobs 0; accepted: a whole number of at least 1"),
        (["--max-animate-jobs", "-2"], "--max-animate-jobs -2"),
        (["--max-storage-mb", "-1"], "--max-storage-mb -1.0; accepted: MiB of at least 0"),
    ],
)
def test_bad_caps_exit_2_and_change_nothing(two, fite, args: list[str], needle: str) -> None:  # noqa: F811
    code, out = fite("tenants", "set-caps", "acme", *args)
    assert code == 2 and needle in out, out
    row = _row(two[0], "acme")
    assert (row.max_queued_jobs, row.max_animate_jobs, row.max_storage_mb) == (None, None, None)
    assert fite("tenants", "set-caps", "nobody", "--reset")[0] == 2


@pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
@pytest.mark.fresh_db  # it downgrades and upgrades its database
def test_migration_0005_adds_and_drops_the_columns(db_url: str) -> None:
    names = ("max_queued_jobs", "max_animate_jobs", "max_storage_mb")
    engine = create_engine(db_url)
    try:
        with engine.connect() as c:
            assert set(names) <= {col["name"] for col in inspect(c).get_columns("tenants")}
        downgrade(db_url, "0004")
        with engine.connect() as c:
            assert not set(names) & {col["name"] for col in inspect(c).get_columns("tenants")}
    finally:
        engine.dispose()
        upgrade(db_url)


def test_a_tenants_own_animate_cap(two, fite) -> None:  # noqa: F811
    services, acme, globex = two
    assert fite("tenants", "set-caps", "acme", "--max-animate-jobs", "2", "--max-queued-jobs", "10")[0] == 0
    assert [acme.animation_job().status_code for _ in range(2)] == [202, 202]  # the settings' cap is 1
    body = assert_problem(acme.animation_job(), 429, "the cap is 2", "--max-animate-jobs")
    assert (body["animate_jobs"], body["cap"], body["setting"]) == (2, 2, OWN_CAP)
    assert globex.animation_job().status_code == 202
    assert_problem(globex.animation_job(), 429, "FITE_TENANT_MAX_ANIMATE_JOBS")

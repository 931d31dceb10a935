"""Migration 0003: scans keep what their upload validated; older rows get NULLs (validated once later)."""

from __future__ import annotations

import pytest
from sqlalchemy import create_engine, inspect, text

from api.core.db.migrate import downgrade, upgrade

NOW = "2026-12-01 10:00:00"


@pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
@pytest.mark.fresh_db  # it downgrades and upgrades its database
def test_migration_0003_adds_the_validation_of_scans_and_leaves_older_rows_unvalidated(db_url: str) -> None:
    downgrade(db_url, "0002")  # migration 0002 made the tenant 'local'
    engine = create_engine(db_url)
    try:
        with engine.begin() as c:
            c.execute(
                text(
                    "INSERT INTO subjects (id, tenant_id, name, body, body_fingerprint, created_at) "
                    "VALUES ('sub_1', 'local', 'a', 'default', 'fp', :t)"
                ),
                {"t": NOW},
            )
            c.execute(text("INSERT INTO outfits (id, subject_id, name, created_at) VALUES ('out_1', 'sub_1', 's', :t)"),
                      {"t": NOW})  # fmt: skip
            c.execute(
                text(
                    "INSERT INTO scans (id, outfit_id, split, key, sha256, size, filename, summary, created_at) "
                    "VALUES ('scn_1', 'out_1', 'train', 'scans/x.npz', :sha, 1, 'x.npz', '{}', :t)"
                ),
                {"sha": "0" * 64, "t": NOW},
            )
        engine.dispose()
        upgrade(db_url)
        with engine.begin() as c:
            row = c.execute(text("SELECT sha256, validated_sha256, validated_body FROM scans")).one()
            assert row == ("0" * 64, None, None)
        engine.dispose()
        downgrade(db_url, "0002")
        with engine.begin() as c:
            columns = {col["name"] for col in inspect(c).get_columns("scans")}
            assert "validated_sha256" not in columns and "validated_body" not in columns
            assert c.execute(text("SELECT COUNT(*) FROM scans")).scalar() == 1
    finally:
        engine.dispose()
    upgrade(db_url)

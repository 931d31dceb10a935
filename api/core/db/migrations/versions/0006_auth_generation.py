"""the auth generation: a number the database moves whenever a cached key check could turn wrong

One table, ``auth_state``, with one row (``id`` 1) holding ``generation``, and triggers that add one
to it in the same transaction as: any UPDATE or DELETE of ``api_keys`` (revocation, deletion), any
DELETE of ``tenants`` (which takes their keys with it), and an UPDATE of ``tenants`` that changes the
row (the no-op update that write-locks a tenant for a job claim changes nothing and moves nothing).
api/core/authcache.py serves a cached tenant only while the generation is the one read before it was
checked. New keys and tenants move nothing: they are not in any cache yet.

SQLite rebuilds a table for most ``batch_alter_table`` operations and the rebuild drops the table's
triggers: a later migration that batch-alters ``api_keys`` or ``tenants`` must create them again
(:func:`create_triggers`); tests/api/test_key_cache.py fails when they are missing.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-20 00:40:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

BUMP = "UPDATE auth_state SET generation = generation + 1 WHERE id = 1"
PG_FUNCTION = "fite_bump_auth_generation"
# The tenant's columns a cached tenant carries (all but created_at, which never changes): an update of any
# of them moves the generation on SQLite (PostgreSQL compares whole rows). A later migration that adds a
# tenant column must list it in its own trigger (tests/api/test_key_cache.py updates every column).
TENANT_COLUMNS = (
    "id",
    "name",
    "max_training_jobs",
    "max_queued_jobs",
    "max_animate_jobs",
    "max_storage_mb",
    "webhook_secret",
)
# SQLite: (trigger, table, event, condition), row level; PostgreSQL: (trigger, table, events, level, condition)
SQLITE_TRIGGERS = (
    ("auth_generation_api_keys_update", "api_keys", "UPDATE", None),
    ("auth_generation_api_keys_delete", "api_keys", "DELETE", None),
    ("auth_generation_tenants_delete", "tenants", "DELETE", None),
    (
        "auth_generation_tenants_update",
        "tenants",
        "UPDATE",
        " OR ".join(f"OLD.{c} IS NOT NEW.{c}" for c in TENANT_COLUMNS),
    ),
)
PG_TRIGGERS = (
    ("auth_generation_api_keys", "api_keys", "AFTER UPDATE OR DELETE OR TRUNCATE", "FOR EACH STATEMENT", None),
    ("auth_generation_tenants_delete", "tenants", "AFTER DELETE OR TRUNCATE", "FOR EACH STATEMENT", None),
    ("auth_generation_tenants_update", "tenants", "AFTER UPDATE", "FOR EACH ROW", "OLD.* IS DISTINCT FROM NEW.*"),
)


def create_triggers() -> None:
    """The triggers that move the generation (on the current connection's dialect)."""
    if op.get_bind().dialect.name == "postgresql":
        op.execute(
            f"CREATE OR REPLACE FUNCTION {PG_FUNCTION}() RETURNS trigger LANGUAGE plpgsql AS "
            f"$$ BEGIN {BUMP}; RETURN NULL; END $$"
        )
        for name, table, events, level, when in PG_TRIGGERS:
            condition = f" WHEN ({when})" if when else ""
            op.execute(f"CREATE TRIGGER {name} {events} ON {table} {level}{condition} EXECUTE FUNCTION {PG_FUNCTION}()")
        return
    for name, table, event, when in SQLITE_TRIGGERS:
        condition = f" WHEN {when}" if when else ""
        op.execute(f"CREATE TRIGGER {name} AFTER {event} ON {table} FOR EACH ROW{condition} BEGIN {BUMP}; END")


def drop_triggers() -> None:
    if op.get_bind().dialect.name == "postgresql":
        for name, table, *_ in PG_TRIGGERS:
            op.execute(f"DROP TRIGGER IF EXISTS {name} ON {table}")
        op.execute(f"DROP FUNCTION IF EXISTS {PG_FUNCTION}()")
        return
    for name, *_ in SQLITE_TRIGGERS:
        op.execute(f"DROP TRIGGER IF EXISTS {name}")


def upgrade() -> None:
    op.create_table(
        "auth_state",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("generation", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.bulk_insert(sa.table("auth_state", sa.column("id"), sa.column("generation")), [{"id": 1, "generation": 0}])
    create_triggers()


def downgrade() -> None:
    drop_triggers()
    op.execute("DROP TABLE IF EXISTS auth_state")  # idempotent: SQLite does not roll DDL back when a later step fails

"""tenants and API keys; every subject, job and artefact belongs to a tenant

Existing rows move into the tenant ``local`` (the tenant of open mode), which this migration
creates. Idempotency keys and artefact cache keys become unique per tenant.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14 22:40:00
"""

from __future__ import annotations

from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

LOCAL = "local"
TENANT_TABLES = ("subjects", "jobs", "artefacts")
# the unnamed unique constraints of 0001, as SQLite's reflection names them under this convention
# (PostgreSQL named them <table>_<column>_key)
NAMING = {"uq": "uq_%(table_name)s_%(column_0_name)s"}


def _unnamed_unique_name(table: str, column: str) -> str:
    """The name 0001's unnamed unique constraint on ``column`` has (PostgreSQL's default; on SQLite NAMING's)."""
    return f"{table}_{column}_key" if op.get_bind().dialect.name == "postgresql" else f"uq_{table}_{column}"


def _drop_unnamed_unique(table: str, column: str) -> None:
    with op.batch_alter_table(table, naming_convention=NAMING) as batch_op:
        batch_op.drop_constraint(_unnamed_unique_name(table, column), type_="unique")


def upgrade() -> None:
    op.create_table(
        "tenants",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("max_training_jobs", sa.Integer(), nullable=True),
        sa.Column("webhook_secret", sa.String(length=200), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("name", name="uq_tenants_name"),
    )
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("tenant_id", sa.String(length=32), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("key_sha256", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(["tenant_id"], ["tenants.id"], name="fk_api_keys_tenant_id", ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("api_keys") as batch_op:
        batch_op.create_index("ix_api_keys_tenant_id", ["tenant_id"], unique=False)

    tenants = sa.table(
        "tenants", sa.column("id", sa.String), sa.column("name", sa.String), sa.column("created_at", sa.DateTime)
    )
    op.bulk_insert(tenants, [{"id": LOCAL, "name": LOCAL, "created_at": datetime.now(UTC)}])

    for table in TENANT_TABLES:
        with op.batch_alter_table(table) as batch_op:
            batch_op.add_column(sa.Column("tenant_id", sa.String(length=32), nullable=True))
        op.execute(sa.text(f"UPDATE {table} SET tenant_id = :t").bindparams(t=LOCAL))
        with op.batch_alter_table(table) as batch_op:
            batch_op.alter_column("tenant_id", existing_type=sa.String(length=32), nullable=False)
            batch_op.create_foreign_key(f"fk_{table}_tenant_id", "tenants", ["tenant_id"], ["id"], ondelete="CASCADE")
            batch_op.create_index(f"ix_{table}_tenant_id", ["tenant_id"], unique=False)

    _drop_unnamed_unique("jobs", "idempotency_key")
    _drop_unnamed_unique("artefacts", "cache_key")
    with op.batch_alter_table("jobs") as batch_op:
        batch_op.create_unique_constraint("uq_jobs_tenant_idempotency_key", ["tenant_id", "idempotency_key"])
    with op.batch_alter_table("artefacts") as batch_op:
        batch_op.create_unique_constraint("uq_artefacts_tenant_cache_key", ["tenant_id", "cache_key"])


def downgrade() -> None:
    """Back to one tenant: refused when rows of another tenant than ``local`` exist (they would mix)."""
    bind = op.get_bind()
    for table in TENANT_TABLES:
        others = bind.execute(sa.text(f"SELECT COUNT(*) FROM {table} WHERE tenant_id != :t"), {"t": LOCAL}).scalar()
        if others:
            raise RuntimeError(f"{others} row(s) of {table} belong to tenants other than {LOCAL!r}; delete them first")
    for table, column, name in (
        ("artefacts", "cache_key", "uq_artefacts_tenant_cache_key"),
        ("jobs", "idempotency_key", "uq_jobs_tenant_idempotency_key"),
    ):
        with op.batch_alter_table(table) as batch_op:
            batch_op.drop_constraint(name, type_="unique")
            batch_op.create_unique_constraint(_unnamed_unique_name(table, column), [column])
    for table in TENANT_TABLES:
        with op.batch_alter_table(table) as batch_op:
            batch_op.drop_index(f"ix_{table}_tenant_id")
            batch_op.drop_constraint(f"fk_{table}_tenant_id", type_="foreignkey")
            batch_op.drop_column("tenant_id")
    with op.batch_alter_table("api_keys") as batch_op:
        batch_op.drop_index("ix_api_keys_tenant_id")
    op.drop_table("api_keys")
    op.drop_table("tenants")

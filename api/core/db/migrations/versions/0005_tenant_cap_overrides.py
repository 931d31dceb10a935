"""per-tenant overrides of the job and storage caps (None: the settings' FITE_TENANT_MAX_*)

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20 01:35:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

COLUMNS = (
    ("max_queued_jobs", sa.Integer()),
    ("max_animate_jobs", sa.Integer()),
    ("max_storage_mb", sa.Float()),
)


def upgrade() -> None:
    with op.batch_alter_table("tenants") as batch_op:
        for name, type_ in COLUMNS:
            batch_op.add_column(sa.Column(name, type_, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("tenants") as batch_op:
        for name, _ in reversed(COLUMNS):
            batch_op.drop_column(name)

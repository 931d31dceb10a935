"""scans keep what their upload validated: the stored file's digest and the body its fit was checked on

A job reads a scan with both after checking only the file's digest (no second validation). Rows made
before this migration have neither (NULL): the worker validates their file once and records both.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20 00:40:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("scans") as batch_op:
        batch_op.add_column(sa.Column("validated_sha256", sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column("validated_body", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("scans") as batch_op:
        batch_op.drop_column("validated_body")
        batch_op.drop_column("validated_sha256")

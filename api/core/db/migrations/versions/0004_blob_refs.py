"""reference counts of the content-addressed files (scans, uploaded pose sequences), shared by tenants

The count of each key starts as the number of scan rows, or of animation rows, that refer to it.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-20 00:40:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "blobs",
        sa.Column("key", sa.String(length=300), nullable=False),
        sa.Column("refs", sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint("key"),
    )
    op.execute("INSERT INTO blobs (key, refs) SELECT key, COUNT(*) FROM scans GROUP BY key")
    op.execute(
        "INSERT INTO blobs (key, refs) SELECT poses_key, COUNT(*) FROM animations "
        "WHERE poses_key IS NOT NULL GROUP BY poses_key"
    )


def downgrade() -> None:
    op.drop_table("blobs")

"""scans without fits: each scan's fit status (uploaded with its fit, registered by a job, or none yet)
and, once registered, the registration's residual figures

Rows from before keep the fits they were uploaded with: ``fit`` = 'uploaded'.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-20 04:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("scans") as batch_op:
        batch_op.add_column(sa.Column("fit", sa.String(length=16), nullable=False, server_default="uploaded"))
        batch_op.add_column(sa.Column("fit_residuals", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("scans") as batch_op:
        batch_op.drop_column("fit_residuals")
        batch_op.drop_column("fit")

"""Segmentation review: a garment layer's scan records the garment version a reviewer approved
(scan states ``in_review`` and ``approved`` are new values of the existing string column).

Revision ID: 0002
Revises: 0001
"""

from alembic import op
import sqlalchemy as sa


revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("scans", schema=None) as batch_op:
        batch_op.add_column(sa.Column("approved_artifact_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("approved_by", sa.String(length=120), nullable=True))
        batch_op.add_column(sa.Column("approved_at", sa.DateTime(), nullable=True))


def downgrade() -> None:
    # Approved and in-review scans fall back to the states the older code knows.
    op.execute("UPDATE scans SET state = 'ready' WHERE state IN ('in_review', 'approved')")
    with op.batch_alter_table("scans", schema=None) as batch_op:
        batch_op.drop_column("approved_at")
        batch_op.drop_column("approved_by")
        batch_op.drop_column("approved_artifact_id")

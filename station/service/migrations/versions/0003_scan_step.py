"""Scan steps: how far a scan's processing has come while its state is ``processing``
(captured, fused, fitted or extracted), next to the state.

Revision ID: 0003
Revises: 0002
"""

from alembic import op
import sqlalchemy as sa


revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("scans", schema=None) as batch_op:
        batch_op.add_column(sa.Column("step", sa.String(length=16), nullable=True))
    # Scans from before know their step from their artifacts.
    for kind, step in (("rotation", "captured"), ("scan", "fused"), ("body", "fitted"), ("garment", "extracted")):
        op.execute(
            f"UPDATE scans SET step = '{step}' WHERE id IN (SELECT scan_id FROM artifacts WHERE kind = '{kind}' AND scan_id IS NOT NULL)"
        )


def downgrade() -> None:
    with op.batch_alter_table("scans", schema=None) as batch_op:
        batch_op.drop_column("step")

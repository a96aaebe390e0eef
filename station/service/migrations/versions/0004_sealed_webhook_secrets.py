"""Webhook secrets sealed with the station's key (station.service.webhooks.SecretBox): the column
is wide enough for the sealed form.  The secrets stored before are sealed by the daemon at its
start (it has the key; a migration has not).

Revision ID: 0004
Revises: 0003
"""

from alembic import op
import sqlalchemy as sa


revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # SQLite does not enforce a VARCHAR's length, and altering it there rewrites the table,
    # which with foreign keys on deletes every delivery (ON DELETE CASCADE): left as it is.
    if op.get_bind().dialect.name != "sqlite":
        op.alter_column(
            "webhooks",
            "secret",
            existing_type=sa.String(length=128),
            type_=sa.String(length=1000),
            existing_nullable=False,
        )


def downgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        op.alter_column(
            "webhooks",
            "secret",
            existing_type=sa.String(length=1000),
            type_=sa.String(length=128),
            existing_nullable=False,
        )

"""The claim key of a test's lease (column `claim_key` of `tests`, index on agent and key):
an agent repeats a claim whose answer it never got with the same key, and the server answers
with the claim that key made instead of holding the test until its lease runs out
(`server.queue.reclaim`). Rows stored before have none. Down drops the column and its index;
a claim in flight then cannot be repeated, only re-queued when its lease expires.

Revision ID: 0009_claim_key
Revises: 0008_identification_specimen
Create Date: 2026-12-24
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009_claim_key"
down_revision: str | None = "0008_identification_specimen"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table("tests", schema=None) as batch_op:
        batch_op.add_column(sa.Column("claim_key", sa.String(length=64), nullable=True))
        batch_op.create_index("ix_tests_claim_key", ["agent_id", "claim_key"], unique=False)


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table("tests", schema=None) as batch_op:
        batch_op.drop_index("ix_tests_claim_key")
        batch_op.drop_column("claim_key")

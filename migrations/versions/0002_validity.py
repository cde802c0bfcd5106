"""Validity verdicts: results carry `valid` and `failed`; uploads the verdict refused are kept
in `invalid_results` (never scored); studies may be `needs_attention` (a string status).

Revision ID: 0002_validity
Revises: 0001_initial
Create Date: 2026-12-18
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002_validity"
down_revision: str | None = "0001_initial"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table("results", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("valid", sa.Boolean(), nullable=False, server_default=sa.true())
        )
        batch_op.add_column(sa.Column("failed", sa.JSON(), nullable=True))
    op.create_table(
        "invalid_results",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("test_id", sa.Integer(), nullable=False),
        sa.Column("candidate_id", sa.Integer(), nullable=False),
        sa.Column("lease_token", sa.String(length=64), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("failed", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("tracking", sa.JSON(), nullable=False),
        sa.Column("safety_events", sa.JSON(), nullable=False),
        sa.Column("blob_sha256", sa.String(length=64), nullable=False),
        sa.Column("bytes", sa.BigInteger(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["candidate_id"],
            ["candidates.id"],
            name=op.f("fk_invalid_results_candidate_id_candidates"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["test_id"],
            ["tests.id"],
            name=op.f("fk_invalid_results_test_id_tests"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_invalid_results")),
    )
    with op.batch_alter_table("invalid_results", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_invalid_results_candidate_id"), ["candidate_id"], unique=False
        )
        batch_op.create_index(batch_op.f("ix_invalid_results_test_id"), ["test_id"], unique=False)


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table("invalid_results", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_invalid_results_test_id"))
        batch_op.drop_index(batch_op.f("ix_invalid_results_candidate_id"))
    op.drop_table("invalid_results")
    with op.batch_alter_table("results", schema=None) as batch_op:
        batch_op.drop_column("failed")
        batch_op.drop_column("valid")

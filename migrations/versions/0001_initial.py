"""initial schema of the policy library

Revision ID: 0001
Revises:
Create Date: 2026-12-13 03:41:07.749573
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:

    op.create_table(
        "fault_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("plant_id", sa.String(length=200), nullable=False),
        sa.Column("event_id", sa.String(length=200), nullable=False),
        sa.Column("diagnosis", sa.JSON(), nullable=True),
        sa.Column("received_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_fault_events")),
        sa.UniqueConstraint("plant_id", "event_id", name=op.f("uq_fault_events_plant_id_event_id")),
    )
    op.create_table(
        "faults",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("key", sa.String(length=512), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("category", sa.String(length=64), nullable=True),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_faults")),
        sa.UniqueConstraint("key", name=op.f("uq_faults_key")),
    )
    with op.batch_alter_table("faults", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_faults_category"), ["category"], unique=False)

    op.create_table(
        "policy_names",
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("last_version", sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_policy_names")),
    )
    op.create_table(
        "policies",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("fault_id", sa.Integer(), nullable=True),
        sa.Column("parent_id", sa.Integer(), nullable=True),
        sa.Column("algorithm", sa.String(length=32), nullable=False),
        sa.Column("hyperparameters", sa.JSON(), nullable=False),
        sa.Column("training", sa.JSON(), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=True),
        sa.Column("sb3_version", sa.String(length=32), nullable=False),
        sa.Column("torch_version", sa.String(length=32), nullable=False),
        sa.Column("gymnasium_version", sa.String(length=32), nullable=False),
        sa.Column("observation_space", sa.String(length=256), nullable=False),
        sa.Column("action_space", sa.String(length=256), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["fault_id"], ["faults.id"], name=op.f("fk_policies_fault_id_faults")),
        sa.ForeignKeyConstraint(["parent_id"], ["policies.id"], name=op.f("fk_policies_parent_id_policies")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_policies")),
        sa.UniqueConstraint("name", "version", name=op.f("uq_policies_name_version")),
    )
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_policies_fault_id"), ["fault_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_policies_parent_id"), ["parent_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_policies_status"), ["status"], unique=False)

    op.create_table(
        "adaptations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("plant_id", sa.String(length=200), nullable=False),
        sa.Column("fault_event_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("scorer", sa.String(length=64), nullable=True),
        sa.Column("buffer_summary", sa.JSON(), nullable=True),
        sa.Column("scores", sa.JSON(), nullable=True),
        sa.Column("chosen_policy_id", sa.Integer(), nullable=True),
        sa.Column("resulting_policy_id", sa.Integer(), nullable=True),
        sa.Column("checkpoint_policy_id", sa.Integer(), nullable=True),
        sa.Column("progress", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["checkpoint_policy_id"],
            ["policies.id"],
            name=op.f("fk_adaptations_checkpoint_policy_id_policies"),
        ),
        sa.ForeignKeyConstraint(
            ["chosen_policy_id"], ["policies.id"], name=op.f("fk_adaptations_chosen_policy_id_policies")
        ),
        sa.ForeignKeyConstraint(
            ["fault_event_id"], ["fault_events.id"], name=op.f("fk_adaptations_fault_event_id_fault_events")
        ),
        sa.ForeignKeyConstraint(
            ["resulting_policy_id"], ["policies.id"], name=op.f("fk_adaptations_resulting_policy_id_policies")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_adaptations")),
    )
    with op.batch_alter_table("adaptations", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_adaptations_fault_event_id"), ["fault_event_id"], unique=False)
        batch_op.create_index("ix_adaptations_plant_id_status", ["plant_id", "status"], unique=False)

    op.create_table(
        "plants",
        sa.Column("plant_id", sa.String(length=200), nullable=False),
        sa.Column("active_policy_id", sa.Integer(), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["active_policy_id"], ["policies.id"], name=op.f("fk_plants_active_policy_id_policies")
        ),
        sa.PrimaryKeyConstraint("plant_id", name=op.f("pk_plants")),
    )
    op.create_table(
        "policy_artifacts",
        sa.Column("policy_id", sa.Integer(), nullable=False),
        sa.Column("content", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["policy_id"], ["policies.id"], name=op.f("fk_policy_artifacts_policy_id_policies")
        ),
        sa.PrimaryKeyConstraint("policy_id", name=op.f("pk_policy_artifacts")),
    )


def downgrade() -> None:

    op.drop_table("policy_artifacts")
    op.drop_table("plants")
    with op.batch_alter_table("adaptations", schema=None) as batch_op:
        batch_op.drop_index("ix_adaptations_plant_id_status")
        batch_op.drop_index(batch_op.f("ix_adaptations_fault_event_id"))

    op.drop_table("adaptations")
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_policies_status"))
        batch_op.drop_index(batch_op.f("ix_policies_parent_id"))
        batch_op.drop_index(batch_op.f("ix_policies_fault_id"))

    op.drop_table("policies")
    op.drop_table("policy_names")
    with op.batch_alter_table("faults", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_faults_category"))

    op.drop_table("faults")
    op.drop_table("fault_events")

"""SQLAlchemy 2.0 tables of the policy library.

Faults, policies (with lineage parent -> child), policy artifacts (the SB3 zip bytes, in their own table so
that listing policies never reads a blob), fault events, adaptations, plants (the active policy of each
plant) and one counter row per policy name from which versions are allocated, so versions are never
reused. Constraint names come from a naming convention so that migrations are identical on SQLite and
PostgreSQL.
"""

from __future__ import annotations

from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from simulator.protocol import FINAL_ADAPTATION_STATUSES, AdaptationStatus

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}



class PolicyStatus(StrEnum):
    """A library policy's status: a candidate (active), kept for lineage only (retired), or a checkpoint
    an unfinished adaptation can resume from (never a candidate)."""

    ACTIVE = "active"
    RETIRED = "retired"
    CHECKPOINT = "checkpoint"


POLICY_STATUSES = tuple(status.value for status in PolicyStatus)
ADAPTATION_STATUSES = tuple(status.value for status in AdaptationStatus)
ADAPTATION_FINAL_STATUSES = FINAL_ADAPTATION_STATUSES


def utcnow() -> datetime:
    """The current time, timezone-aware UTC (what every timestamp column stores)."""
    return datetime.now(UTC)


class Base(DeclarativeBase):
    """Declarative base carrying the shared metadata."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class FaultRow(Base):
    """A fault, stored once per canonical key (equal faults have equal keys)."""

    __tablename__ = "faults"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key: Mapped[str] = mapped_column(String(512), unique=True)
    name: Mapped[str] = mapped_column(String(200))
    category: Mapped[str | None] = mapped_column(String(64), index=True)
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class PolicyNameRow(Base):
    """The last version handed out for a policy name; bumped under a row lock so versions never repeat."""

    __tablename__ = "policy_names"

    name: Mapped[str] = mapped_column(String(200), primary_key=True)
    last_version: Mapped[int] = mapped_column(Integer, default=0)


class PolicyRow(Base):
    """A stored policy's metadata (the artifact bytes live in :class:`PolicyArtifactRow`)."""

    __tablename__ = "policies"
    __table_args__ = (UniqueConstraint("name", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    version: Mapped[int] = mapped_column(Integer)
    fault_id: Mapped[int | None] = mapped_column(ForeignKey("faults.id"), index=True)
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id"), index=True)
    algorithm: Mapped[str] = mapped_column(String(32))
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSON)
    training: Mapped[dict[str, Any]] = mapped_column(JSON)
    seed: Mapped[int | None] = mapped_column(BigInteger)
    sb3_version: Mapped[str] = mapped_column(String(32))
    torch_version: Mapped[str] = mapped_column(String(32))
    gymnasium_version: Mapped[str] = mapped_column(String(32))
    observation_space: Mapped[str] = mapped_column(String(256))
    action_space: Mapped[str] = mapped_column(String(256))
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[str] = mapped_column(String(16), index=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class PolicyArtifactRow(Base):
    """The SB3 zip bytes of one policy."""

    __tablename__ = "policy_artifacts"

    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), primary_key=True)
    content: Mapped[bytes] = mapped_column(LargeBinary)


class PlantRow(Base):
    """A plant the controller has served, and its active policy (so a restarted controller resumes)."""

    __tablename__ = "plants"

    plant_id: Mapped[str] = mapped_column(String(200), primary_key=True)
    active_policy_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id"))
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class FaultEventRow(Base):
    """A fault-diagnosis event received for a plant; (plant_id, event_id) is unique so retries are no-ops."""

    __tablename__ = "fault_events"
    __table_args__ = (UniqueConstraint("plant_id", "event_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    plant_id: Mapped[str] = mapped_column(String(200))
    event_id: Mapped[str] = mapped_column(String(200))
    diagnosis: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    received_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class AdaptationRow(Base):
    """One adaptation: buffering, identification, ranking (every candidate's score), fine-tuning, outcome."""

    __tablename__ = "adaptations"
    __table_args__ = (Index("ix_adaptations_plant_id_status", "plant_id", "status"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    plant_id: Mapped[str] = mapped_column(String(200))
    fault_event_id: Mapped[int | None] = mapped_column(ForeignKey("fault_events.id"), index=True)
    status: Mapped[str] = mapped_column(String(16))
    scorer: Mapped[str | None] = mapped_column(String(64))
    buffer_summary: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    scores: Mapped[list[dict[str, Any]] | None] = mapped_column(JSON)
    chosen_policy_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id"))
    resulting_policy_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id"))
    checkpoint_policy_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id"))
    progress: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    #: the fault identified from the buffer (service.reuse.identification), or why it could not be
    identification: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))

"""Plain, frozen records the store hands out (no ORM objects leave :mod:`library_store.store`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any


def as_utc(moment: datetime | None) -> datetime | None:
    """``moment`` as an aware UTC datetime (SQLite returns naive datetimes for UTC values)."""
    if moment is None:
        return None
    if moment.tzinfo is None:
        return moment.replace(tzinfo=UTC)
    return moment.astimezone(UTC)


def _jsonable(record: Any) -> dict[str, Any]:
    fields = asdict(record)
    for name, value in fields.items():
        if isinstance(value, datetime):
            fields[name] = value.isoformat()
    return fields


@dataclass(frozen=True)
class PolicyRecord:
    """A stored policy's metadata; ``fault`` is ``Fault.to_dict()`` of the fault it was learned for."""

    id: int
    name: str
    version: int
    fault: dict[str, Any] | None
    fault_key: str | None
    fault_name: str | None
    category: str | None
    parent_id: int | None
    algorithm: str
    hyperparameters: dict[str, Any]
    training: dict[str, Any]
    seed: int | None
    sb3_version: str
    torch_version: str
    gymnasium_version: str
    observation_space: str
    action_space: str
    sha256: str
    size: int
    status: str
    created_at: datetime

    @property
    def mean_return(self) -> float | None:
        """The training summary's mean return, when it was recorded."""
        value = self.training.get("mean_return")
        return float(value) if isinstance(value, int | float) else None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (times as ISO 8601), plus ``mean_return``."""
        fields = _jsonable(self)
        fields["mean_return"] = self.mean_return
        return fields


@dataclass(frozen=True)
class PlantRecord:
    """A plant the controller has served and the policy it runs."""

    plant_id: str
    active_policy_id: int | None
    updated_at: datetime

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return _jsonable(self)


@dataclass(frozen=True)
class FaultEventRecord:
    """A fault-diagnosis event; ``adaptation_id`` is the adaptation it started, if one was recorded."""

    id: int
    plant_id: str
    event_id: str
    diagnosis: dict[str, Any] | None
    received_at: datetime
    adaptation_id: int | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return _jsonable(self)


@dataclass(frozen=True)
class AdaptationRecord:
    """One adaptation: candidates' scores (list of ``{policy_id, name, score}``), choice and outcome."""

    id: int
    plant_id: str
    fault_event_id: int | None
    status: str
    scorer: str | None
    buffer_summary: dict[str, Any] | None
    scores: list[dict[str, Any]] | None
    chosen_policy_id: int | None
    resulting_policy_id: int | None
    checkpoint_policy_id: int | None
    progress: dict[str, Any] | None
    error: str | None
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None
    #: what identification measured from the buffer (see ``service.api.schemas.IdentificationOut``)
    identification: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return _jsonable(self)

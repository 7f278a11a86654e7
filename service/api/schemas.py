"""Pydantic schemas of the HTTP/WebSocket protocol: one class for what comes in, another for what goes out.

The field names are the protocol of DESIGN.md; the OpenAPI schema generated from these classes is the
contract clients code against. Input classes do the validation that keeps bad input away from the
controller (finite numbers, six levels within each tank's height), so that the controller only ever sees
a well-formed :class:`service.controller.StepRequest`.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from simulator.plant import N_TANKS, NOMINAL_PARAMS

#: Tank heights (m) the levels are checked against; faults never change a tank's height.
TANK_HEIGHTS: tuple[float, ...] = tuple(float(h) for h in NOMINAL_PARAMS.height)

#: Largest seq/episode accepted (a signed 64-bit integer).
MAX_INT = 2**63 - 1
#: Largest library id (policies, adaptations): their columns are 32-bit integers on PostgreSQL, and a
#: larger id in a query is a database error there, not "not found".
MAX_ID = 2**31 - 1

PLANT_ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"

ModeName = Literal["nominal", "buffering", "ranking", "adapting"]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Level = Annotated[float, Field(allow_inf_nan=False, ge=0.0)]


class StepIn(BaseModel):
    """One control step from the simulator: the measurement after the last command."""

    seq: int = Field(ge=0, le=MAX_INT, description="Step number within the plant's stream; never decreases.")
    episode: int = Field(ge=0, le=MAX_INT, description="Episode number (a new episode resets the plant).")
    levels: list[Level] = Field(
        min_length=N_TANKS,
        max_length=N_TANKS,
        description="Fuel level of each tank (m), 0 <= level <= height.",
    )
    supplied: float = Field(
        ge=0.0, allow_inf_nan=False, description="Fuel delivered to the engines over the last step (m^3)."
    )
    terminated: bool = Field(default=False, description="The episode ended on this step (a wing ran dry).")
    truncated: bool = Field(default=False, description="The episode was cut off on this step (time limit).")

    @field_validator("levels")
    @classmethod
    def _within_tank_height(cls, levels: list[float]) -> list[float]:
        for index, (level, height) in enumerate(zip(levels, TANK_HEIGHTS, strict=True)):
            if level > height:
                raise ValueError(f"levels[{index}] = {level} is above the tank height {height} m")
        return levels


class StepOut(BaseModel):
    """The controller's answer to a step: the valve command to apply now."""

    seq: int = Field(description="The seq of the step this answers.")
    valves: list[Literal[0, 1]] = Field(description="Commanded valve state per tank (1 = open).")
    policy_id: int | None = Field(description="Library id of the policy that chose the command.")
    mode: ModeName = Field(description="The plant's controller mode.")


class DiagnosisIn(BaseModel):
    """The diagnosed fault, as the diagnosis system reports it (one fault component)."""

    kind: Literal["valve_stuck", "leak", "pump"]
    tanks: list[Annotated[int, Field(ge=0, le=N_TANKS - 1)]] = Field(min_length=1, max_length=N_TANKS)
    magnitude: FiniteFloat = Field(
        description="valve_stuck: minimum opening in [0, 1]; leak: m^3/s in (0, 0.1]; pump: capacity left."
    )


class FaultIn(BaseModel):
    """A fault-diagnosis event; the same event_id always refers to the same adaptation."""

    event_id: str = Field(
        min_length=1, max_length=200, description="Unique id of this event (idempotency key)."
    )
    diagnosis: DiagnosisIn | None = Field(
        default=None, description="The diagnosed fault; absent = unknown fault."
    )


class FaultAccepted(BaseModel):
    """The adaptation a fault event started (or had already started)."""

    plant_id: str
    event_id: str
    adaptation_id: int


class RankingEntry(BaseModel):
    """One candidate's score in the ranking of an adaptation."""

    policy_id: int | None
    name: str
    score: float | None


class FinetuneOut(BaseModel):
    """Progress of the online fine-tuning."""

    steps: int
    budget: int
    updates: int
    weights_version: int


class PlantOut(BaseModel):
    """The state of one plant's controller."""

    model_config = ConfigDict(extra="allow")

    plant_id: str
    mode: ModeName
    active_policy_id: int | None
    buffer_fill: int
    buffer_size: int
    adaptation_id: int | None
    ranking: list[RankingEntry] | None = None
    finetune: FinetuneOut | None = None
    recent_components: dict[str, float] = Field(default_factory=dict)
    steps: int


class PlantList(BaseModel):
    """Every plant the controller knows."""

    plants: list[PlantOut]


class Problem(BaseModel):
    """An error answer (HTTP body, or the ``error`` of a WebSocket message)."""

    detail: Any


class PolicyOut(BaseModel):
    """A policy of the library (metadata only; the SB3 zip is at ``/v1/policies/{id}/artifact``)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    version: int
    status: str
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
    size: int = Field(description="Size of the SB3 zip in bytes.")
    mean_return: float | None = Field(description="Mean return recorded by its training, if any.")
    created_at: datetime


class PolicyList(BaseModel):
    """Policies matching the filters, newest last."""

    policies: list[PolicyOut]


class AdaptationOut(BaseModel):
    """One adaptation: every candidate's score, the choice, fine-tuning progress and the outcome."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    plant_id: str
    fault_event_id: int | None
    status: str
    scorer: str | None
    scores: list[dict[str, Any]] | None
    chosen_policy_id: int | None
    resulting_policy_id: int | None
    checkpoint_policy_id: int | None
    progress: dict[str, Any] | None
    buffer_summary: dict[str, Any] | None
    error: str | None
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None


class AdaptationList(BaseModel):
    """Adaptations matching the filters."""

    adaptations: list[AdaptationOut]

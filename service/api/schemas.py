"""Pydantic schemas of the HTTP/WebSocket protocol: one class for what comes in, another for what goes out.

The field names are the protocol of DESIGN.md; the OpenAPI schema generated from these classes is the
contract clients code against. Input classes do the validation that keeps bad input away from the
controller (finite numbers, six levels within each tank's height), so that the controller only ever sees
a well-formed :class:`service.control.plant.StepRequest`.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    ValidatorFunctionWrapHandler,
    field_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from simulator.plant import N_TANKS, NOMINAL_PARAMS
from simulator.protocol import Mode

#: Tank heights (m) the levels are checked against; faults never change a tank's height.
TANK_HEIGHTS: tuple[float, ...] = tuple(float(h) for h in NOMINAL_PARAMS.height)

#: Largest seq/episode accepted (a signed 64-bit integer).
MAX_INT = 2**63 - 1
#: Largest library id (policies, adaptations): their columns are 32-bit integers on PostgreSQL, and a
#: larger id in a query is a database error there, not "not found".
MAX_ID = 2**31 - 1
#: List routes answer a page at a time: this many entries unless ``limit`` says otherwise, at most MAX_PAGE.
DEFAULT_PAGE = 100
MAX_PAGE = 1_000

PLANT_ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"

ModeName = Mode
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
    flying: str = Field(
        default="policy",
        description="What answered: 'policy' (policy_id names it) or a rule's name ('mpc', 'closed'), "
        "which FTC_ADAPTATION=twin's gate may choose; policy_id is null for a rule.",
    )


class DiagnosisIn(BaseModel):
    """One diagnosed fault component, as the diagnosis system reports it: ``kind`` in ``tanks``."""

    kind: Literal["valve_stuck", "leak", "pump"]
    tanks: list[Annotated[int, Field(ge=0, le=N_TANKS - 1)]] = Field(min_length=1, max_length=N_TANKS)
    magnitude: FiniteFloat = Field(
        description="valve_stuck: minimum opening in [0, 1]; leak: m^3/s in (0, 0.1]; pump: capacity left."
    )


class CompositeDiagnosisIn(BaseModel):
    """A diagnosed fault of several components (a leak together with a stuck valve, say).

    The form ``simulator.faults.Fault.to_dict()`` writes is accepted; of its keys only ``components`` and
    ``name`` matter (``category``, ``index`` and ``key`` follow from the components).
    """

    model_config = ConfigDict(extra="forbid")

    components: list[DiagnosisIn] = Field(
        min_length=1, max_length=3 * N_TANKS, description="The fault's components (at least one)."
    )
    name: str | None = Field(default=None, max_length=200, description="A name for the fault (optional).")
    category: str | None = Field(default=None, max_length=64, description="Ignored (from the components).")
    index: int | None = Field(default=None, description="Ignored (from the components).")
    key: str | None = Field(default=None, max_length=512, description="Ignored (from the components).")


#: The union's branch tags: never shown in an error's ``loc`` (see :meth:`FaultIn._one_shape`).
_DIAGNOSIS_TAGS = ("component", "composite", "list")


def _diagnosis_shape(value: Any) -> str:
    """Which form a diagnosis takes: a list of components, ``{"components": [...]}``, or one component."""
    if isinstance(value, list | tuple):
        return "list"
    if isinstance(value, CompositeDiagnosisIn) or (isinstance(value, dict) and "components" in value):
        return "composite"
    return "component"


#: A diagnosis in any of the forms a fault takes (``simulator.faults.parse_fault``).
Diagnosis = Annotated[
    Annotated[DiagnosisIn, Tag("component")]
    | Annotated[CompositeDiagnosisIn, Tag("composite")]
    | Annotated[list[DiagnosisIn], Tag("list")],
    Discriminator(_diagnosis_shape),
]


class FaultIn(BaseModel):
    """A fault-diagnosis event; the same event_id always refers to the same adaptation."""

    event_id: str = Field(
        min_length=1, max_length=200, description="Unique id of this event (idempotency key)."
    )
    diagnosis: Diagnosis | None = Field(
        default=None,
        description=(
            "The diagnosed fault: one component {kind, tanks, magnitude}, {\"components\": [...]} or a "
            "list of components; absent = unknown fault."
        ),
    )

    @field_validator("diagnosis", mode="wrap")
    @classmethod
    def _one_shape(cls, value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
        """Errors name the field inside the diagnosis (``diagnosis.kind``), not the union's branch."""
        try:
            return handler(value)
        except ValidationError as exc:
            errors = []
            for error in exc.errors():
                loc = tuple(error["loc"])
                if loc and loc[0] in _DIAGNOSIS_TAGS:
                    loc = loc[1:]
                errors.append(
                    InitErrorDetails(
                        type=PydanticCustomError(error["type"], error["msg"]), loc=loc, input=error["input"]
                    )
                )
            raise ValidationError.from_exception_data("diagnosis", errors) from None

    def diagnosis_spec(self) -> dict[str, Any] | None:
        """The diagnosis as ``simulator.faults.parse_fault`` takes it: one component as it came,
        several as ``{"components": [...]}`` (with ``name`` when given); None for an unknown fault."""
        diagnosis = self.diagnosis
        if diagnosis is None:
            return None
        if isinstance(diagnosis, DiagnosisIn):
            return diagnosis.model_dump()
        if isinstance(diagnosis, CompositeDiagnosisIn):
            spec: dict[str, Any] = {"components": [c.model_dump() for c in diagnosis.components]}
            if diagnosis.name is not None:
                spec["name"] = diagnosis.name
            return spec
        return {"components": [c.model_dump() for c in diagnosis]}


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
    flying: str = Field(default="policy", description="What answers the steps: 'policy' or a rule's name.")
    mpc_planning: dict[str, int] | None = Field(
        default=None,
        description="While MPC flies through the planner process: its steps planned one step ahead and "
        "used ('hit'), planned for the measured levels after a miss ('miss'), and planned inline ('inline').",
    )


class PlantList(BaseModel):
    """One page of the plants the controller knows, in plant-id order."""

    plants: list[PlantOut]
    total: int = Field(description="How many plants the controller knows in all.")
    next_after: str | None = Field(
        default=None, description="Pass as `after` for the next page; null on the last page."
    )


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
    next_after_id: int | None = Field(
        default=None, description="Pass as `after_id` for the next page; null on the last page."
    )


class IdentificationOut(BaseModel):
    """What the controller measured about the fault from the buffer (``service.reuse.identification``).

    Identification fits the 18 fault parameters of spec/plant.md (per tank: valve minimum opening, leak
    rate, pump capacity) to the buffered transitions. Parameters the buffer did not excite are listed in
    ``unidentified`` and nominal in ``fault``. When identification failed, ``error`` says why and the other
    measured fields are None (the adaptation went on as without it). Further fields of the identification's
    own record pass through unchanged.
    """

    model_config = ConfigDict(extra="allow")

    fault: dict[str, Any] | None = Field(
        default=None,
        description="The identified fault, in the form the fault routes and `ftc simulate --fault` accept.",
    )
    fault_key: str | None = Field(default=None, description="The identified fault's canonical key.")
    estimate: dict[str, float | None] | None = Field(
        default=None, description="The identified value of each of the 18 parameters (`vmin[0]`, ...)."
    )
    uncertainty: dict[str, float | None] | None = Field(
        default=None, description="The uncertainty of each parameter (one standard deviation)."
    )
    unidentified: list[Any] | None = Field(
        default=None, description="Parameters the buffer did not excite (nominal in `fault`, never guessed)."
    )
    residuals: dict[str, float | None] | None = Field(
        default=None,
        description="Fit residuals: identified fault, nominal plant, the diagnosis's fault, noise floor.",
    )
    explained: bool | None = Field(
        default=None, description="Whether the fault family explains the data (residual near noise floor)."
    )
    diagnosis_agrees: bool | None = Field(
        default=None, description="Whether the data agree with the diagnosis (None: there was no diagnosis)."
    )
    reward_params: Literal["identified", "diagnosis", "nominal"] | None = Field(
        default=None, description="Whose fault parameters the controller's reward uses from then on."
    )
    diagnosis: dict[str, Any] | None = Field(default=None, description="The diagnosis it was judged against.")
    sensor_noise: float | None = Field(default=None, description="The sensor noise (m) assumed (settings).")
    noise_estimate: float | None = Field(default=None, description="Sensor noise the residuals suggest (m).")
    transitions: int | None = Field(default=None, description="Transitions the fit used.")
    buffer_steps: int | None = Field(default=None, description="Transitions in the buffer.")
    wall_s: float | None = Field(
        default=None, description="Wall time the adaptation spent identifying (s), off the control path."
    )
    fit_wall_s: float | None = Field(default=None, description="Wall time of the fit itself (s).")
    error: str | None = Field(default=None, description="Why identification failed, if it did.")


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
    identification: IdentificationOut | None = Field(
        default=None, description="The fault measured from the buffer; None until the buffer is full."
    )
    error: str | None
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None


class AdaptationList(BaseModel):
    """Adaptations matching the filters."""

    adaptations: list[AdaptationOut]
    next_after_id: int | None = Field(
        default=None, description="Pass as `after_id` for the next page; null on the last page."
    )


# ------------------------------------------------------------------------------------- the dashboard
class SampleOut(BaseModel):
    """One control step as the plant's history holds it (see :mod:`service.control.telemetry_ring`)."""

    cursor: int = Field(description="Position in the plant's history (increases by one per step).")
    time: float = Field(description="When the controller answered it (seconds since the epoch).")
    seq: int
    episode: int
    levels: list[float] = Field(description="Levels measured (m), tanks 0-5.")
    supplied: float = Field(description="Fuel delivered to the engines over the last step (m^3).")
    valves: list[int] = Field(description="Valves commanded in answer (1 = open).")
    policy_id: int | None
    mode: ModeName
    reward: float | None = Field(description="Reward of the previous command (None: no transition).")
    components: dict[str, float] | None = Field(description="Its components (centre, activity, ...).")


class EpisodeReturnOut(BaseModel):
    """The return of one episode, as the controller computed it from the rewards of its commands."""

    episode: int
    ret: float = Field(alias="return", description="Sum of the episode's rewards.")
    steps: int
    rewarded_steps: int
    supplied: float = Field(description="Fuel delivered to the engines over the episode (m^3).")
    mean_deficit: float = Field(description="Mean fraction of the engines' demand not met.")
    policy_ids: list[int | None] = Field(description="Policies that flew it, in order.")
    first_cursor: int
    last_cursor: int
    complete: bool = Field(description="It ended (terminated or truncated), rather than being cut.")


class MarkOut(BaseModel):
    """An event placed in the history: a diagnosis, a mode change."""

    id: int
    cursor: int = Field(description="Cursor of the first step after it.")
    time: float
    kind: str = Field(description="diagnosis | mode")
    label: str
    detail: dict[str, Any] | None


class HistoryOut(BaseModel):
    """A plant's recent steps, episode returns, marks and live state (``GET /v1/plants/{id}/history``)."""

    plant_id: str
    live: dict[str, Any] = Field(description="Mode, active policy, adaptation, buffer fill, fine-tuning.")
    samples: list[SampleOut]
    cursor: int = Field(description="Pass it as ``after`` to get only what is newer.")
    episodes: list[EpisodeReturnOut]
    current_episode: EpisodeReturnOut | None
    marks: list[MarkOut]


class TicketOut(BaseModel):
    """A single-use ticket that opens the dashboard's push channel (``/v1/dashboard/live?ticket=``)."""

    ticket: str
    expires_in_s: float


class DistancesOut(BaseModel):
    """The policy distance matrix of the library (``ftc library distances``), computed in the background."""

    status: Literal["computing", "ready", "failed"]
    metric: str
    policies: list[dict[str, Any]] = Field(default_factory=list, description="id, name, category per row.")
    matrix: list[list[float]] | None = None
    buffer: dict[str, Any] | None = None
    error: str | None = None

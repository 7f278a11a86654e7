"""Scenario files for the simulator process: what happens to a plant, and when.

A scenario is a small YAML or JSON document. It says how long the run lasts (a number of episodes, a
number of steps, or "until the controller has adapted, then a few more episodes"), the seed, and a list of
fault events. Each event injects a fault into the plant at a step and, acting as the diagnosis system,
tells the controller about it after a delay -- or never, or with a wrong diagnosis, or without naming
the fault, so that the controller's robustness can be tested.

Example (scenarios/demo-leak.yaml)::

    name: demo-leak
    seed: 7
    after_adaptation: {episodes: 2, max_steps: 20000}
    events:
      - episode: 1                # from the first step of episode 1 (or step: k, counted over the run)
        fault: leak in tank 0     # catalogue index, catalogue name, description or {kind, tanks, magnitude}
        diagnosis: {delay: 5}     # the true fault, 5 steps later; "never" sends nothing

A diagnosis names a fault in any form a fault takes, several components included (a leak together with a
stuck valve: a list of ``{kind, tanks, magnitude}``, or ``{components: [...]}``); it must name at least one
component (a diagnosis of "no fault" is not an event: leave the event out, or send it ``anonymous``).
``sensor_noise`` (m, default 0) is the standard deviation of the plant's level sensors: the controller is
sent the noisy readings, the plant and the rewards use the true levels.

Steps are counted over the whole run (episode resets do not restart the count). A fault, once injected,
stays in the plant across resets (the paper's faults are abrupt and permanent); a later event's fault
replaces the earlier one.

Errors name the field: ``load_scenario`` raises :class:`ScenarioError` whose message starts with the
file name and lists each bad field as a dotted path (``events.0.diagnosis.delay: ...``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from simulator.faults import CATALOGUE, Fault, FaultSpecError, parse_fault

FaultSpec = int | str | dict[str, Any] | list[dict[str, Any]]

_TANK_WORDS = re.compile(r"\b(?:tanks?|valves?|pumps?)\s+((?:\d+(?:\s*(?:,|and|&)\s*)?)+)", re.IGNORECASE)


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the offending fields."""

    def __init__(self, message: str, fields: list[str] | None = None) -> None:
        super().__init__(message)
        self.fields = fields or []


def resolve_fault(spec: FaultSpec) -> Fault:
    """Turn a user's fault into a :class:`Fault`.

    Accepts everything :func:`simulator.faults.parse_fault` accepts (an index, a catalogue name, a
    ``{kind, tanks, magnitude}`` dict or a list of them) and, beyond it, a catalogue fault's description
    in words, such as ``"leak in tank 0"`` or ``"pumps 2 and 3 at 10 %"``: the words name the kind
    (leak / pump / valve) and the tank numbers, and the catalogue entry with exactly that kind and those
    tanks is chosen.

    :raises FaultSpecError: when nothing matches (the message lists what is allowed).
    """
    try:
        return parse_fault(spec)
    except FaultSpecError:
        if not isinstance(spec, str):
            raise
        described = _fault_from_description(spec)
        if described is None:
            raise
        return described


def _fault_from_description(text: str) -> Fault | None:
    """The catalogue fault a description in words names, or None when it names none (or several)."""
    lowered = text.lower()
    kinds = [
        kind
        for word, kind in (("leak", "leak"), ("pump", "pump"), ("valve", "valve_stuck"))
        if word in lowered
    ]
    if len(kinds) != 1:
        return None
    tanks: set[int] = set()
    for match in _TANK_WORDS.finditer(text):
        tanks.update(int(number) for number in re.findall(r"\d+", match.group(1)))
    magnitude = re.search(r"(\d+)\s*%", text)
    matches = []
    for fault in CATALOGUE:
        if not fault.components or any(c.kind != kinds[0] for c in fault.components):
            continue
        fault_tanks = {t for c in fault.components for t in c.tanks}
        if fault_tanks != tanks:
            continue
        if magnitude and kinds[0] == "valve_stuck":
            if any(round(c.magnitude * 100) != int(magnitude.group(1)) for c in fault.components):
                continue
        matches.append(fault)
    return matches[0] if len(matches) == 1 else None


class Diagnosis(BaseModel):
    """What the diagnosis system tells the controller after a fault.

    ``fault`` left out means the true (injected) fault; another fault makes a wrong diagnosis;
    ``anonymous: true`` sends the event without naming any fault (the controller must cope).
    """

    model_config = ConfigDict(extra="forbid")

    delay: int = Field(default=0, ge=0, description="Steps between the injection and the diagnosis event.")
    fault: FaultSpec | None = Field(default=None, description="The diagnosed fault; default: the true one.")
    anonymous: bool = Field(default=False, description="Send the event without a diagnosis.")

    @field_validator("fault")
    @classmethod
    def _known_fault(cls, value: FaultSpec | None) -> FaultSpec | None:
        if value is not None:
            _check_fault(value)
        return value

    @model_validator(mode="after")
    def _not_both(self) -> Diagnosis:
        if self.anonymous and self.fault is not None:
            raise ValueError("give either 'fault' (a named diagnosis) or 'anonymous: true', not both")
        return self


class FaultEvent(BaseModel):
    """Inject ``fault`` into the plant at ``step`` (or at the start of ``episode``), then diagnose it.

    Give exactly one of ``step`` (counted over the whole run) and ``episode`` (the fault is there from the
    first step of that episode, counted from 0): the latter makes whole episodes before and after the
    fault comparable, since episodes end when a wing runs dry and their lengths vary.
    """

    model_config = ConfigDict(extra="forbid")

    step: int | None = Field(default=None, ge=0, description="Run step (over episodes) of the fault.")
    episode: int | None = Field(
        default=None, ge=0, description="Episode from whose first step the fault acts."
    )
    fault: FaultSpec = Field(
        description="Catalogue index, name, description, {kind, tanks, magnitude}, or a list of them."
    )
    diagnosis: Diagnosis | None = Field(
        default_factory=Diagnosis, description='When and what to diagnose; "never" (or null) sends nothing.'
    )

    @field_validator("diagnosis", mode="before")
    @classmethod
    def _never(cls, value: Any) -> Any:
        if isinstance(value, str):
            if value.strip().lower() == "never":
                return None
            raise ValueError(f"expected a mapping such as {{delay: 5}} or the word 'never', got {value!r}")
        return value

    @field_validator("fault")
    @classmethod
    def _known_fault(cls, value: FaultSpec) -> FaultSpec:
        _check_fault(value)
        return value

    def resolved_fault(self) -> Fault:
        """The injected fault as a :class:`Fault`."""
        return resolve_fault(self.fault)

    @model_validator(mode="after")
    def _one_time(self) -> FaultEvent:
        if (self.step is None) == (self.episode is None):
            raise ValueError("give exactly one of 'step' and 'episode' (when the fault appears)")
        diagnosed = self.diagnosed_fault()
        if diagnosed is not None and not diagnosed.components:
            raise ValueError(
                f"diagnosis: a diagnosis names at least one fault component, and {diagnosed.name!r} has "
                "none; give diagnosis.fault, 'anonymous: true' or diagnosis 'never'"
            )
        return self

    def diagnosis_delay(self) -> int | None:
        """Steps from the injection to the diagnosis event, or None when it is never sent."""
        return None if self.diagnosis is None else self.diagnosis.delay

    def diagnosed_fault(self) -> Fault | None:
        """The fault named in the diagnosis event (None: anonymous or never sent)."""
        if self.diagnosis is None or self.diagnosis.anonymous:
            return None
        if self.diagnosis.fault is None:
            return self.resolved_fault()
        return resolve_fault(self.diagnosis.fault)


class AfterAdaptation(BaseModel):
    """Run until the controller has adapted (left ``adapting`` for ``nominal``), then ``episodes`` more."""

    model_config = ConfigDict(extra="forbid")

    episodes: int = Field(default=1, ge=0, description="Whole episodes to run after the adaptation ends.")
    max_steps: int = Field(ge=1, description="Give up (and end the run) after this many steps in any case.")


class Scenario(BaseModel):
    """A whole run of one or several plants."""

    model_config = ConfigDict(extra="forbid")

    name: str = "scenario"
    seed: int = Field(default=0, ge=0)
    episodes: int | None = Field(default=None, ge=1, description="End after this many episodes.")
    steps: int | None = Field(default=None, ge=1, description="End after this many steps.")
    after_adaptation: AfterAdaptation | None = None
    plants: list[str] | None = Field(default=None, min_length=1, description="Plant ids (CLI may override).")
    initial_levels: list[float] | None = Field(default=None, min_length=6, max_length=6)
    sensor_noise: float = Field(
        default=0.0, ge=0.0, allow_inf_nan=False, description="Std of the level sensors (m); 0 = exact."
    )
    realtime: float | None = Field(default=None, ge=0, description="Pace factor (1 = one step per second).")
    events: list[FaultEvent] = Field(default_factory=list)

    @field_validator("initial_levels")
    @classmethod
    def _levels_in_tanks(cls, value: list[float] | None) -> list[float] | None:
        if value is not None and any(not (0.0 <= level <= 1.0) for level in value):
            raise ValueError("every level must lie within [0, 1] m (the tank height)")
        return value

    @field_validator("plants")
    @classmethod
    def _distinct_plants(cls, value: list[str] | None) -> list[str] | None:
        if value is not None:
            if len(set(value)) != len(value):
                raise ValueError("plant ids must be distinct")
            for plant_id in value:
                if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", plant_id):
                    raise ValueError(f"plant id {plant_id!r}: use 1-64 letters, digits, '_', '.', '-'")
        return value

    @model_validator(mode="after")
    def _one_length(self) -> Scenario:
        given = [
            name for name in ("episodes", "steps", "after_adaptation") if getattr(self, name) is not None
        ]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of 'episodes', 'steps' or 'after_adaptation' (how long the run lasts); "
                f"got {given or 'none'}"
            )
        if self.steps is not None:
            for index, event in enumerate(self.events):
                if event.step is not None and event.step >= self.steps:
                    raise ValueError(
                        f"events.{index}.step: {event.step} is not before the end (steps={self.steps})"
                    )
        return self

    @property
    def step_limit(self) -> int | None:
        """The hard cap on run steps (None when the run ends by episodes only)."""
        if self.steps is not None:
            return self.steps
        if self.after_adaptation is not None:
            return self.after_adaptation.max_steps
        return None


def _check_fault(value: FaultSpec) -> None:
    try:
        resolve_fault(value)
    except FaultSpecError as exc:
        raise ValueError(str(exc)) from exc


def parse_scenario(document: Any, source: str = "scenario") -> Scenario:
    """Validate an already-parsed document (a dict) as a :class:`Scenario`.

    :raises ScenarioError: naming ``source`` and each bad field.
    """
    if not isinstance(document, dict):
        raise ScenarioError(
            f"{source}: a scenario must be a mapping of fields, got {type(document).__name__}"
        )
    try:
        return Scenario.model_validate(document)
    except ValidationError as exc:
        fields = []
        lines = []
        for error in exc.errors():
            field = ".".join(str(part) for part in error["loc"]) or "(top level)"
            fields.append(field)
            message = error["msg"].removeprefix("Value error, ")
            lines.append(f"  {field}: {message}")
        raise ScenarioError(f"{source}: invalid scenario\n" + "\n".join(lines), fields) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file (``.yaml``/``.yml`` or ``.json``).

    :raises ScenarioError: when the file is missing, is not valid YAML/JSON, or a field is wrong.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario file ({exc.strerror})") from None
    try:
        if path.suffix.lower() == ".json":
            document = json.loads(text)
        else:
            document = yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ScenarioError(
            f"{path}: not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'}: {exc}"
        ) from None
    return parse_scenario(document, source=str(path))

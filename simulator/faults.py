"""Faults of the fuel plant: the paper's catalogue (data) and parsing of faults users describe.

A fault is a set of parameter overrides of the nominal plant (spec/plant.md), made of components:

==============  ==============================================  ===========================================
kind            magnitude                                       effect on each listed tank i
==============  ==============================================  ===========================================
valve_stuck     minimum opening, in [0, 1] (0.25 = 25 %)        ``vmin_i = magnitude`` (can still open)
leak            leak rate in m^3/s, in (0, 0.1]                 ``L_i = magnitude``
pump            remaining capacity fraction, in [0, 1]          ``P_i = magnitude * P_i`` (0.1 = at 10 %)
==============  ==============================================  ===========================================

Several components make one fault (say, a leak and a stuck valve). A tank may appear in at most one
component of each kind, so that the overrides never conflict and the order of components does not
matter: :attr:`Fault.key` is the same string for equal faults, whatever the order of components or tanks.

The catalogue (indices 0-16 of the paper's experiments) is :data:`CATALOGUE`; names are the category
and the fault's rank inside it: ``nominal``, ``valves25-1`` .. ``valves25-4``, ``valves50-1`` ..
``valves50-4``, ``leaks-1`` .. ``leaks-4``, ``pumps-1`` .. ``pumps-4``. A user-described fault equal to a
catalogue fault parses to the catalogue entry.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from simulator.plant import N_TANKS, NOMINAL_PARAMS, PlantParams

#: Allowed magnitude range per kind: (low, high, low_inclusive).
MAGNITUDE_RANGES: dict[str, tuple[float, float, bool]] = {
    "valve_stuck": (0.0, 1.0, True),
    "leak": (0.0, 0.1, False),
    "pump": (0.0, 1.0, True),
}
KINDS = tuple(MAGNITUDE_RANGES)
_COMPONENT_KEYS = ("kind", "tanks", "magnitude")
_FAULT_KEYS = ("components", "name", "category", "index", "key")


class FaultSpecError(ValueError):
    """A fault description that cannot be understood; names the field and what it accepts.

    :param field: the offending field (``kind``, ``tanks``, ``magnitude``, ``components``, ``fault``)
    :param allowed: a human-readable description of the accepted values
    """

    def __init__(self, field: str, allowed: str, got: object) -> None:
        self.field = field
        self.allowed = allowed
        self.got = got
        super().__init__(f"invalid fault {field}: got {got!r}; allowed: {allowed}")


def _range_text(kind: str) -> str:
    low, high, inclusive = MAGNITUDE_RANGES[kind]
    return f"a number in {'[' if inclusive else '('}{low:g}, {high:g}] for kind {kind!r}"


@dataclass(frozen=True)
class FaultComponent:
    """One override: ``kind`` applied to ``tanks`` with ``magnitude`` (see the module table)."""

    kind: str
    tanks: tuple[int, ...]
    magnitude: float

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or self.kind not in MAGNITUDE_RANGES:
            raise FaultSpecError("kind", f"one of {', '.join(KINDS)}", self.kind)
        tanks = self.tanks
        if isinstance(tanks, int | np.integer) and not isinstance(tanks, bool):
            tanks = (tanks,)
        allowed_tanks = f"a non-empty list of distinct tank indices 0-{N_TANKS - 1}"
        if isinstance(tanks, str | bytes) or not isinstance(tanks, Iterable):
            raise FaultSpecError("tanks", allowed_tanks, self.tanks)
        tanks = tuple(tanks)
        if not tanks or any(
            isinstance(t, bool) or not isinstance(t, int | np.integer) or not 0 <= t < N_TANKS for t in tanks
        ):
            raise FaultSpecError("tanks", allowed_tanks, self.tanks)
        if len(set(tanks)) != len(tanks):
            raise FaultSpecError("tanks", allowed_tanks, self.tanks)
        magnitude = self.magnitude
        if isinstance(magnitude, bool) or not isinstance(magnitude, int | float | np.integer | np.floating):
            raise FaultSpecError("magnitude", _range_text(self.kind), magnitude)
        magnitude = float(magnitude)
        low, high, inclusive = MAGNITUDE_RANGES[self.kind]
        if not math.isfinite(magnitude) or magnitude > high or magnitude < low or (
            not inclusive and magnitude == low
        ):
            raise FaultSpecError("magnitude", _range_text(self.kind), self.magnitude)
        object.__setattr__(self, "tanks", tuple(sorted(int(t) for t in tanks)))
        object.__setattr__(self, "magnitude", magnitude)

    def to_dict(self) -> dict[str, Any]:
        """``{"kind", "tanks", "magnitude"}`` (JSON-ready)."""
        return {"kind": self.kind, "tanks": list(self.tanks), "magnitude": self.magnitude}


def _canonical(components: Iterable[FaultComponent]) -> tuple[FaultComponent, ...]:
    """Merge components of equal kind and magnitude, sort, and reject conflicting overrides."""
    groups: dict[tuple[str, float], set[int]] = {}
    seen: dict[str, set[int]] = {kind: set() for kind in KINDS}
    for component in components:
        clash = seen[component.kind].intersection(component.tanks)
        if clash:
            raise FaultSpecError(
                "components",
                f"each tank at most once per kind (tank {min(clash)} appears in two {component.kind!r} "
                "components)",
                component.to_dict(),
            )
        seen[component.kind].update(component.tanks)
        groups.setdefault((component.kind, component.magnitude), set()).update(component.tanks)
    merged = [FaultComponent(kind, tuple(sorted(tanks)), mag) for (kind, mag), tanks in groups.items()]
    return tuple(sorted(merged, key=lambda c: (KINDS.index(c.kind), c.tanks, c.magnitude)))


def fault_key(components: Iterable[FaultComponent]) -> str:
    """The canonical string of a set of components, e.g. ``leak[0]@0.005+valve_stuck[1,4]@0.25``."""
    parts = [
        f"{c.kind}[{','.join(str(t) for t in c.tanks)}]@{c.magnitude!r}"
        for c in sorted(_canonical(components), key=lambda c: (c.kind, c.tanks, c.magnitude))
    ]
    return "+".join(parts) if parts else "nominal"


@dataclass(frozen=True)
class Fault:
    """A named fault: its components (overrides of the nominal parameters) and, if any, catalogue index."""

    name: str
    category: str
    components: tuple[FaultComponent, ...]
    index: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "components", _canonical(self.components))

    @property
    def key(self) -> str:
        """Canonical string: equal faults have equal keys (order of components and tanks ignored)."""
        return fault_key(self.components)

    @property
    def is_nominal(self) -> bool:
        """True when the fault changes nothing."""
        return not self.components

    def apply(self, params: PlantParams = NOMINAL_PARAMS) -> PlantParams:
        """The parameters of ``params`` with this fault's overrides."""
        vmin = params.vmin.copy()
        pump = params.pump.copy()
        leak = params.leak.copy()
        for component in self.components:
            tanks = list(component.tanks)
            if component.kind == "valve_stuck":
                vmin[tanks] = component.magnitude
            elif component.kind == "leak":
                leak[tanks] = component.magnitude
            else:
                pump[tanks] = params.pump[tanks] * component.magnitude
        return params.replace(vmin=vmin, pump=pump, leak=leak)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description; :func:`parse_fault` turns it back into an equal fault."""
        return {
            "name": self.name,
            "category": self.category,
            "index": self.index,
            "key": self.key,
            "components": [c.to_dict() for c in self.components],
        }

    def describe(self) -> str:
        """A short sentence for people, e.g. ``leak 0.005 m^3/s in tank 0``."""
        if not self.components:
            return "no fault"
        words = []
        for c in self.components:
            tanks = " and ".join(str(t) for t in c.tanks)
            noun = "tank" if len(c.tanks) == 1 else "tanks"
            if c.kind == "valve_stuck":
                words.append(f"valve of {noun} {tanks} stuck at {c.magnitude * 100:g} %")
            elif c.kind == "leak":
                words.append(f"leak {c.magnitude:g} m^3/s in {noun} {tanks}")
            else:
                words.append(f"pump of {noun} {tanks} at {c.magnitude * 100:g} %")
        return "; ".join(words)


def _catalogue() -> tuple[Fault, ...]:
    rows: list[tuple[str, str, float, tuple[int, ...]]] = [
        ("valves25", "valve_stuck", 0.25, (1, 4)),
        ("valves25", "valve_stuck", 0.25, (2, 5)),
        ("valves25", "valve_stuck", 0.25, (0, 1)),
        ("valves25", "valve_stuck", 0.25, (1, 2)),
        ("valves50", "valve_stuck", 0.5, (1, 3)),
        ("valves50", "valve_stuck", 0.5, (2, 4)),
        ("valves50", "valve_stuck", 0.5, (0, 2)),
        ("valves50", "valve_stuck", 0.5, (1, 2)),
        ("leaks", "leak", 0.005, (0,)),
        ("leaks", "leak", 0.005, (1,)),
        ("leaks", "leak", 0.005, (4,)),
        ("leaks", "leak", 0.005, (5,)),
        ("pumps", "pump", 0.1, (1,)),
        ("pumps", "pump", 0.1, (2,)),
        ("pumps", "pump", 0.1, (2, 3)),
        ("pumps", "pump", 0.1, (3, 4)),
    ]
    faults = [Fault("nominal", "nominal", (), 0)]
    rank: dict[str, int] = {}
    for index, (category, kind, magnitude, tanks) in enumerate(rows, start=1):
        rank[category] = rank.get(category, 0) + 1
        faults.append(
            Fault(f"{category}-{rank[category]}", category, (FaultComponent(kind, tanks, magnitude),), index)
        )
    return tuple(faults)


#: The paper's fault catalogue; ``CATALOGUE[i].index == i``.
CATALOGUE: tuple[Fault, ...] = _catalogue()
NOMINAL = CATALOGUE[0]
#: Catalogue indices per category, in catalogue order.
CATEGORIES: dict[str, list[int]] = {}
for _fault in CATALOGUE:
    CATEGORIES.setdefault(_fault.category, []).append(_fault.index or 0)
_BY_NAME = {fault.name: fault for fault in CATALOGUE}
_BY_KEY = {fault.key: fault for fault in CATALOGUE}

_SPEC_ALLOWED = (
    f"a catalogue index 0-{len(CATALOGUE) - 1}, a catalogue name ({', '.join(_BY_NAME)}), "
    "a dict {kind, tanks, magnitude}, a list of such dicts, {\"components\": [...]}, "
    "a JSON string of any of these, or a Fault"
)


def _component(spec: object) -> FaultComponent:
    if isinstance(spec, FaultComponent):
        return spec
    if not isinstance(spec, Mapping):
        raise FaultSpecError("components", "dicts {kind, tanks, magnitude}", spec)
    unknown = set(spec) - set(_COMPONENT_KEYS)
    if unknown:
        raise FaultSpecError("components", f"keys {', '.join(_COMPONENT_KEYS)}", sorted(unknown))
    for key in _COMPONENT_KEYS:
        if key not in spec:
            allowed = {
                "kind": f"one of {', '.join(KINDS)}",
                "tanks": f"a non-empty list of distinct tank indices 0-{N_TANKS - 1}",
                "magnitude": "a number (range depends on kind)",
            }[key]
            raise FaultSpecError(key, allowed, None)
    return FaultComponent(spec["kind"], spec["tanks"], spec["magnitude"])


#: The form of :attr:`Fault.key` (``kind[t,...]@magnitude`` joined by ``+``), so that a key parses back.
_KEY_PART = r"(valve_stuck|leak|pump)\[(\d(?:,\d)*)\]@(\d[0-9.]*(?:e[+-]?\d+)?)"
_KEY_FORM = re.compile(rf"{_KEY_PART}(?:\+{_KEY_PART})*")


def _from_key(text: str) -> Fault:
    """The fault whose :attr:`Fault.key` is ``text`` (a composite target can be named by its key)."""
    components = []
    for part in re.split(r"\+(?=[a-z])", text):
        match = re.fullmatch(_KEY_PART, part)
        assert match is not None  # the whole text matched _KEY_FORM
        kind, tanks, magnitude = match.groups()
        components.append(FaultComponent(kind, tuple(int(t) for t in tanks.split(",")), float(magnitude)))
    return _from_components(components)


def _from_components(components: Iterable[FaultComponent], name: str | None = None) -> Fault:
    canonical = _canonical(components)
    key = fault_key(canonical)
    if key in _BY_KEY:
        return _BY_KEY[key]
    return Fault(name or key, "custom", canonical, None)


def parse_fault(spec: object) -> Fault:
    """A :class:`Fault` from any accepted description.

    Accepts an int catalogue index, a catalogue name, a fault's :attr:`~Fault.key` (e.g.
    ``leak[2]@0.004+valve_stuck[4]@0.5``), a dict ``{kind, tanks, magnitude}``, a list of such dicts,
    ``{"components": [...]}`` (optionally with ``name``; :meth:`Fault.to_dict` output works), a JSON
    string of any of these, a :class:`Fault` or ``None`` (nominal).

    :raises FaultSpecError: naming the field at fault and the values it accepts
    """
    if spec is None:
        return NOMINAL
    if isinstance(spec, Fault):
        return spec
    if isinstance(spec, FaultComponent):
        return _from_components([spec])
    if isinstance(spec, bool):
        raise FaultSpecError("fault", _SPEC_ALLOWED, spec)
    if isinstance(spec, int | np.integer):
        if not 0 <= int(spec) < len(CATALOGUE):
            raise FaultSpecError("index", f"an integer 0-{len(CATALOGUE) - 1}", spec)
        return CATALOGUE[int(spec)]
    if isinstance(spec, str):
        text = spec.strip()
        if text in _BY_NAME:
            return _BY_NAME[text]
        if _KEY_FORM.fullmatch(text):
            return _from_key(text)
        try:
            decoded = json.loads(text)
        except json.JSONDecodeError:
            raise FaultSpecError("fault", _SPEC_ALLOWED, spec) from None
        if isinstance(decoded, str):
            raise FaultSpecError("fault", _SPEC_ALLOWED, spec)
        return parse_fault(decoded)
    if isinstance(spec, Mapping):
        if "components" in spec:
            unknown = set(spec) - set(_FAULT_KEYS)
            if unknown:
                raise FaultSpecError("fault", f"keys {', '.join(_FAULT_KEYS)}", sorted(unknown))
            components = spec["components"]
            if isinstance(components, str | bytes | Mapping) or not isinstance(components, Iterable):
                raise FaultSpecError("components", "a list of dicts {kind, tanks, magnitude}", components)
            name = spec.get("name")
            parsed = [_component(c) for c in components]
            return _from_components(parsed, name if isinstance(name, str) else None)
        return _from_components([_component(spec)])
    if isinstance(spec, list | tuple):
        return _from_components([_component(c) for c in spec])
    raise FaultSpecError("fault", _SPEC_ALLOWED, spec)


#: Magnitude ranges of :func:`random_fault` per kind (inside the catalogue's admissible ranges).
RANDOM_FAULT_RANGES: dict[str, tuple[float, float]] = {
    "valve_stuck": (0.1, 0.6),
    "leak": (0.002, 0.01),
    "pump": (0.05, 0.5),
}


def random_fault(rng: np.random.Generator, *, components: tuple[int, int] = (1, 3)) -> Fault:
    """A random composite fault drawn from ``rng`` (seeded: the same generator state, the same fault).

    The number of components is uniform in ``components`` (inclusive); each has a kind drawn uniformly
    from valve_stuck, leak and pump, one or two distinct tanks (a tank appears at most once per kind;
    a kind whose tanks are all taken is skipped) and a magnitude uniform in :data:`RANDOM_FAULT_RANGES`:

    - valve_stuck: minimum opening 0.1-0.6;
    - leak: 0.002-0.01 m^3/s;
    - pump: remaining capacity 0.05-0.5 of nominal.

    :param rng: the generator the draws come from
    :param components: (fewest, most) components, 1 <= fewest <= most
    :return: a :class:`Fault` (catalogue entry when it happens to equal one, else category ``custom``)
    """
    low, high = components
    if not 1 <= low <= high:
        raise ValueError(f"components must satisfy 1 <= fewest <= most, got {components}")
    count = int(rng.integers(low, high + 1))
    taken: dict[str, set[int]] = {kind: set() for kind in KINDS}
    parts: list[FaultComponent] = []
    for _ in range(count):
        kind = KINDS[int(rng.integers(len(KINDS)))]
        free = [t for t in range(N_TANKS) if t not in taken[kind]]
        if not free:
            continue
        size = min(len(free), int(rng.integers(1, 3)))
        tanks = tuple(int(t) for t in rng.choice(free, size=size, replace=False))
        lo, hi = RANDOM_FAULT_RANGES[kind]
        magnitude = round(float(rng.uniform(lo, hi)), 4 if kind != "leak" else 5)
        taken[kind].update(tanks)
        parts.append(FaultComponent(kind, tanks, magnitude))
    return _from_components(parts)

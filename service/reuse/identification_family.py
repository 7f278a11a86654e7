"""The fault family's parameter vector: 18 numbers, three per tank, and its conversions.

The family (spec/plant.md) has, per tank i, the valve's minimum opening ``vmin_i`` in [0, 1], the leak
rate ``leak_i`` in [0, 0.1] m^3/s and the pump's remaining capacity ``pump_i`` in [0, 1] (a fraction of
the nominal capacity). Identification works on that vector ``theta`` (block order vmin, leak, pump, by
tank inside a block); this module holds its names, nominal value, bounds and scales, and converts it to
and from the simulator's :class:`~simulator.plant.PlantParams` and :class:`~simulator.faults.Fault`, so
every stage of identification and its users agree on one layout.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from simulator.faults import Fault, FaultComponent, parse_fault
from simulator.plant import N_TANKS, NOMINAL_PARAMS, PlantParams

#: The fault kind of each block of :data:`PARAMETER_NAMES` (the simulator's component kinds).
KIND_OF_BLOCK = ("valve_stuck", "leak", "pump")
PARAMETER_NAMES: tuple[str, ...] = tuple(
    f"{prefix}_{i}" for prefix in ("vmin", "leak", "pump") for i in range(N_TANKS)
)
N_PARAMETERS = len(PARAMETER_NAMES)
#: Nominal value of each parameter (vmin 0, leak 0, pump capacity fraction 1).
NOMINAL_THETA = np.array([0.0] * N_TANKS + [0.0] * N_TANKS + [1.0] * N_TANKS)
#: Admissible range (low, high) of each parameter.
LOWER = np.zeros(N_PARAMETERS)
UPPER = np.array([1.0] * N_TANKS + [0.1] * N_TANKS + [1.0] * N_TANKS)
#: Typical scale of each parameter (finite differences and LM scaling).
SCALE = np.array([1.0] * N_TANKS + [0.01] * N_TANKS + [1.0] * N_TANKS)


def block(p: int) -> int:
    """The block (0 vmin, 1 leak, 2 pump) of parameter index ``p``."""
    return p // N_TANKS


def kind_of(p: int) -> str:
    """The fault kind (``valve_stuck``, ``leak``, ``pump``) of parameter index ``p``."""
    return KIND_OF_BLOCK[block(p)]


def parameters_of_kinds(kinds: Iterable[str]) -> np.ndarray:
    """Mask (18,) of the parameters whose kind is in ``kinds`` (a family restricted to those kinds)."""
    allowed = set(kinds)
    return np.array([kind_of(p) in allowed for p in range(N_PARAMETERS)])


def theta_to_params(theta: np.ndarray, base: PlantParams = NOMINAL_PARAMS) -> PlantParams:
    """The plant of one parameter vector (18,) in :data:`PARAMETER_NAMES` order."""
    theta = np.asarray(theta, dtype=np.float64)
    return base.replace(
        vmin=theta[:N_TANKS], leak=theta[N_TANKS : 2 * N_TANKS], pump=base.pump * theta[2 * N_TANKS :]
    )


def fault_to_theta(fault: Fault | None) -> np.ndarray:
    """The parameter vector (18,) of a fault applied to the nominal plant."""
    if fault is None:
        return NOMINAL_THETA.copy()
    p = fault.apply(NOMINAL_PARAMS)
    return np.concatenate([p.vmin, p.leak, p.pump / NOMINAL_PARAMS.pump])


def magnitude(p: int, value: float) -> float:
    """``value`` of parameter ``p`` as a fault reports it: 5 significant digits, inside the bounds (so
    that a value that rounds to nominal counts as nominal)."""
    rounded = float(f"{value:.5g}")
    return min(max(rounded, LOWER[p]), UPPER[p])


def theta_to_fault(theta: np.ndarray) -> Fault:
    """The fault whose overrides give ``theta`` (one component per non-nominal parameter, merged when
    magnitudes are equal to 5 significant digits)."""
    parts = []
    for p in range(N_PARAMETERS):
        value = magnitude(p, float(theta[p]))
        if value == NOMINAL_THETA[p]:
            continue
        parts.append(FaultComponent(kind_of(p), (p % N_TANKS,), value))
    return parse_fault(parts) if parts else parse_fault(None)


def structure(theta: np.ndarray, among: np.ndarray | None = None) -> frozenset[tuple[str, int]]:
    """The set of (kind, tank) with a non-nominal value (optionally only where ``among`` is True)."""
    out = set()
    for p in range(N_PARAMETERS):
        if among is not None and not among[p]:
            continue
        if magnitude(p, float(theta[p])) != NOMINAL_THETA[p]:
            out.add((kind_of(p), p % N_TANKS))
    return frozenset(out)

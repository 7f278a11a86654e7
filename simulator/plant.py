"""Parameters and dynamics of the six-tank aircraft fuel-transfer plant (spec/plant.md).

Six tanks in a row across the wings (index 0 = left outermost ... 5 = right outermost) share one fuel
conduit; each tank has a valve to the conduit and a pump to its wing's engine feed. The state is the fuel
level of each tank in metres, the action the commanded valve state (1 = open).

Two implementations of the same dynamics live here:

* :func:`step_batch` advances N plants at once, each with its own parameters (numpy, batch axis first,
  no Python loop over the batch). Training and the vector environments use it.
* :func:`step` advances one plant with plain Python floats. The single environment uses it because a
  numpy call costs more than the whole six-tank arithmetic; the tests check it against
  :func:`step_batch` step for step on random faults and valves.

Choices the spec leaves open (a careful process engineer's reading, written down here):

1. Leak and pump drawing more than the tank holds: the pump's wish is ``min(P_i, D)`` (D = demand still
   unmet when the wing's schedule reaches the tank); when wish + leak exceeds the outflow the tank can
   sustain over the step, ``x_i * A_i / dt``, both are scaled by the same factor so that the tank just
   empties, and the scaled pump supply is what is subtracted from D (the next tank in the schedule
   covers the rest). Without a leak this is exactly the spec's ``s_i = min(P_i, x_i A_i / dt, D)``.
   A tank whose level is <= 0 leaks nothing.
2. The literal Heun step, exactly as spec/plant.md writes it, is what the paper's model computes and
   what the reference trajectories record -- including its corner where a nearly empty source tank is
   pumped dry and the conduit still draws from it, so that the *predictor* goes slightly negative and
   the spec's pump formula, evaluated there, returns a small negative supply (reference trajectory
   "random_binary_seed0", step 155). This is kept, because the corrected level stays positive.
   Only when the literal step would leave a tank outside [0, H] (a nearly empty tank with a strong leak
   or a large transfer; never in the reference data) is that plant's step recomputed in a guarded form:
   the conduit takes from a source no more than its pump and leak leave in it (the whole transfer scaled
   by one factor, so it still conserves fuel) and the predictor is clipped at 0. Every evaluation then
   removes at most ``x_i A_i / dt`` from tank i, which gives ``x' >= x / 2 >= 0`` per tank.
3. "Open" means an effective opening ``w_i > 0``: a valve stuck at s > 0 takes part in transfer even
   when commanded closed. Sources are the open tanks whose potential equals the maximum exactly
   (ties share the draw in proportion to conductance ``w / R``).
4. Levels are finally clipped to [0, H]; the literal step is only kept when it overshoots by less
   than ``BOUND_TOLERANCE`` = 1e-14 (rounding residue), so conservation holds to 1e-12.
5. Valve commands are read as ``u_i > 0.5`` so that 0/1 integers, booleans and floats all work.
6. ``supplied`` and ``leaked`` are volumes (m^3) over the step: dt times the mean of the two
   evaluations' rates, as the spec says for supply; leaked uses the same rule so that
   ``sum(A x') - sum(A x) == -supplied - leaked``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import NamedTuple

import numpy as np

N_TANKS = 6
N_WINGS = 2
LEFT_TANKS = (0, 1, 2)
RIGHT_TANKS = (3, 4, 5)
#: Engine-feed schedule, inner to outer: row k holds the k-th tank visited by (left, right) wing.
FEED_SCHEDULE = ((2, 3), (1, 4), (0, 5))
#: Lever arm of each tank about the aircraft's centre line (used by the reward).
LEVER_ARMS = (3.0, 2.0, 1.0, 1.0, 2.0, 3.0)

#: The literal Heun step is kept when it leaves every level within [-tol, H + tol] (the residue is
#: clipped); beyond, the guarded step is used (choice 2). Far below the 1e-12 conservation budget, far
#: above rounding (1e-16), so the scalar and batched paths take the same branch.
BOUND_TOLERANCE = 1e-14

_TANK_FIELDS = ("height", "area", "resistance", "vmin", "vmax", "pump", "leak")


def _tank_array(values: object, name: str, shape: tuple[int, ...]) -> np.ndarray:
    array = np.array(values, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class PlantParams:
    """Physical parameters of one plant; a fault is a set of overrides of these (simulator.faults).

    :param height: tank height H_i (m), shape (6,)
    :param area: tank cross-section A_i (m^2), shape (6,)
    :param resistance: valve resistance R_i, shape (6,)
    :param vmin: valve opening when commanded closed (a stuck valve has vmin > 0), shape (6,)
    :param vmax: valve opening when commanded open, shape (6,)
    :param pump: pump capacity P_i (m^3/s), shape (6,)
    :param leak: leak rate L_i (m^3/s), shape (6,)
    :param engine_demand: engine demand (left, right) (m^3/s), shape (2,)
    :param g: gravity (m/s^2)
    :param dt: control step (s)
    """

    height: np.ndarray = field(default_factory=lambda: np.ones(N_TANKS))
    area: np.ndarray = field(default_factory=lambda: np.ones(N_TANKS))
    resistance: np.ndarray = field(default_factory=lambda: np.full(N_TANKS, 1000.0))
    vmin: np.ndarray = field(default_factory=lambda: np.zeros(N_TANKS))
    vmax: np.ndarray = field(default_factory=lambda: np.ones(N_TANKS))
    pump: np.ndarray = field(default_factory=lambda: np.full(N_TANKS, 0.01))
    leak: np.ndarray = field(default_factory=lambda: np.zeros(N_TANKS))
    engine_demand: np.ndarray = field(default_factory=lambda: np.full(N_WINGS, 0.01))
    g: float = 10.0
    dt: float = 1.0

    def __post_init__(self) -> None:
        for name in _TANK_FIELDS:
            object.__setattr__(self, name, _tank_array(getattr(self, name), name, (N_TANKS,)))
        object.__setattr__(
            self, "engine_demand", _tank_array(self.engine_demand, "engine_demand", (N_WINGS,))
        )
        object.__setattr__(self, "g", float(self.g))
        object.__setattr__(self, "dt", float(self.dt))
        if np.any(self.height <= 0) or np.any(self.area <= 0) or np.any(self.resistance <= 0):
            raise ValueError("height, area and resistance must be positive")
        if self.dt <= 0:
            raise ValueError(f"dt must be positive, got {self.dt}")

    def replace(self, **changes: object) -> PlantParams:
        """A copy with some fields replaced (arrays are copied, never shared writable)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return PlantParams(**values)  # type: ignore[arg-type]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PlantParams):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self)
        )

    def __hash__(self) -> int:
        return hash(tuple(tuple(np.atleast_1d(getattr(self, f.name)).tolist()) for f in fields(self)))

    @cached_property
    def scalars(self) -> _ScalarParams:
        """The parameters as plain Python floats, for the scalar single-plant path."""
        return _ScalarParams(
            height=tuple(self.height.tolist()),
            area=tuple(self.area.tolist()),
            conductance_open=tuple((self.vmax / self.resistance).tolist()),
            conductance_closed=tuple((self.vmin / self.resistance).tolist()),
            vmin=tuple(self.vmin.tolist()),
            vmax=tuple(self.vmax.tolist()),
            pump=tuple(self.pump.tolist()),
            leak=tuple(self.leak.tolist()),
            engine_demand=tuple(self.engine_demand.tolist()),
            g=self.g,
            dt=self.dt,
        )


class _ScalarParams(NamedTuple):
    height: tuple[float, ...]
    area: tuple[float, ...]
    conductance_open: tuple[float, ...]
    conductance_closed: tuple[float, ...]
    vmin: tuple[float, ...]
    vmax: tuple[float, ...]
    pump: tuple[float, ...]
    leak: tuple[float, ...]
    engine_demand: tuple[float, ...]
    g: float
    dt: float


NOMINAL_PARAMS = PlantParams()


@dataclass(frozen=True, eq=False)
class BatchParams:
    """Parameters of N plants: the fields of :class:`PlantParams` with a leading batch axis.

    Tank fields have shape (N, 6), ``engine_demand`` (N, 2); ``g`` and ``dt`` are shared scalars.
    """

    height: np.ndarray
    area: np.ndarray
    resistance: np.ndarray
    vmin: np.ndarray
    vmax: np.ndarray
    pump: np.ndarray
    leak: np.ndarray
    engine_demand: np.ndarray
    g: float = 10.0
    dt: float = 1.0

    @classmethod
    def stack(cls, params: list[PlantParams] | tuple[PlantParams, ...]) -> BatchParams:
        """One row per plant, in order. All plants must share g and dt."""
        if len(params) == 0:
            raise ValueError("BatchParams.stack needs at least one PlantParams")
        g, dt = params[0].g, params[0].dt
        if any(p.g != g or p.dt != dt for p in params):
            raise ValueError("all plants of a batch must share g and dt")
        arrays = {name: np.stack([getattr(p, name) for p in params]) for name in _TANK_FIELDS}
        arrays["engine_demand"] = np.stack([p.engine_demand for p in params])
        return cls(**arrays, g=g, dt=dt)

    @classmethod
    def repeat(cls, params: PlantParams, n: int) -> BatchParams:
        """N copies of one plant."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        arrays = {name: np.tile(getattr(params, name), (n, 1)) for name in _TANK_FIELDS}
        arrays["engine_demand"] = np.tile(params.engine_demand, (n, 1))
        return cls(**arrays, g=params.g, dt=params.dt)

    @property
    def n(self) -> int:
        """Number of plants in the batch."""
        return int(self.height.shape[0])

    def row(self, i: int) -> PlantParams:
        """The parameters of plant i."""
        return PlantParams(
            **{name: getattr(self, name)[i] for name in (*_TANK_FIELDS, "engine_demand")},
            g=self.g,
            dt=self.dt,
        )

    def take(self, rows: np.ndarray | list[int]) -> BatchParams:
        """The sub-batch of the given rows (copies)."""
        return BatchParams(
            **{name: getattr(self, name)[rows] for name in (*_TANK_FIELDS, "engine_demand")},
            g=self.g,
            dt=self.dt,
        )

    def set_row(self, i: int, params: PlantParams) -> None:
        """Overwrite plant i's parameters in place (used when a vector env resets with a new fault)."""
        for name in (*_TANK_FIELDS, "engine_demand"):
            getattr(self, name)[i] = getattr(params, name)


class StepResult(NamedTuple):
    """Outcome of one control step.

    ``levels`` are the post-step levels (m); ``supplied`` the fuel delivered to the engines over the step
    and ``leaked`` the fuel lost through leaks over the step (both m^3). Batch: arrays (N, 6), (N,), (N,);
    single: a tuple of six floats, a float, a float.
    """

    levels: np.ndarray | tuple[float, ...]
    supplied: np.ndarray | float
    leaked: np.ndarray | float


# --------------------------------------------------------------------------------------------------
# Batched dynamics (numpy)
# --------------------------------------------------------------------------------------------------

_FEED_INDEX = np.array(FEED_SCHEDULE)  # (3, 2)


def _rates_batch(
    levels: np.ndarray, opening: np.ndarray, params: BatchParams, limited: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f(x, u) for a batch: level rates (N, 6), supply rate (N,), leak rate (N,).

    ``limited`` selects the guarded form of choice 2 (module docstring): the conduit takes from a
    source no more than its pump and leak leave in it.
    """
    dt = params.dt
    capacity = levels * params.area / dt  # most a tank can give over the step (m^3/s)
    pumped = np.empty_like(levels)
    leaking = np.empty_like(levels)
    demand = params.engine_demand.copy()  # (N, 2) still unmet
    for tanks in _FEED_INDEX:
        cap = capacity[:, tanks]
        leak = params.leak[:, tanks]
        wish = np.minimum(params.pump[:, tanks], demand)
        supply = np.minimum(wish, cap)
        drawn = wish + leak
        over = (drawn > cap) & (leak > 0.0)
        if over.any():
            # Choice 1: scale pump and leak together so that the tank just empties; a tank with nothing
            # in it (cap <= 0, only possible at the Heun predictor) leaks nothing.
            positive = over & (cap > 0.0)
            scale = np.divide(cap, drawn, out=np.zeros_like(cap), where=positive)
            supply = np.where(positive, wish * scale, supply)
            leak = np.where(positive, cap - supply, np.where(over, 0.0, leak))
        pumped[:, tanks] = supply
        leaking[:, tanks] = leak
        demand -= supply

    # Transfer through the shared conduit.
    is_open = opening > 0.0
    potential = params.g * levels
    conduit = np.max(np.where(is_open, potential, -np.inf), axis=1, keepdims=True)
    conduit[~np.isfinite(conduit)] = 0.0  # no open tank: nothing flows (masks below are all False)
    conductance = opening / params.resistance
    sinks = is_open & (potential < conduit)
    sources = is_open & (potential == conduit)
    inflow = np.where(sinks, (conduit - potential) * conductance, 0.0)
    total_inflow = inflow.sum(axis=1, keepdims=True)
    source_conductance = np.where(sources, conductance, 0.0)
    source_total = source_conductance.sum(axis=1, keepdims=True)
    share = np.divide(
        source_conductance, source_total, out=np.zeros_like(source_conductance), where=source_total > 0
    )
    outflow = total_inflow * share
    if limited:
        room = np.maximum(capacity - pumped - leaking, 0.0)
        short = outflow > room
        if short.any():
            ratio = np.divide(room, outflow, out=np.ones_like(room), where=short)
            factor = ratio.min(axis=1, keepdims=True)
            inflow = inflow * factor
            outflow = outflow * factor

    rates = (inflow - outflow - pumped - leaking) / params.area
    return rates, pumped.sum(axis=1), leaking.sum(axis=1)


def _heun_batch(
    levels: np.ndarray, opening: np.ndarray, params: BatchParams, limited: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    dt = params.dt
    rates1, supply1, leak1 = _rates_batch(levels, opening, params, limited)
    predicted = levels + dt * rates1
    if limited:
        np.maximum(predicted, 0.0, out=predicted)
    rates2, supply2, leak2 = _rates_batch(predicted, opening, params, limited)
    rates1 += rates2
    after = levels + (dt / 2.0) * rates1
    return after, (dt / 2.0) * (supply1 + supply2), (dt / 2.0) * (leak1 + leak2)


def step_batch(levels: np.ndarray, valves: np.ndarray, params: BatchParams) -> StepResult:
    """Advance N plants by one control step (one Heun step of length dt, valves held).

    :param levels: (N, 6) levels before the step (m), within [0, H]
    :param valves: (N, 6) commanded valve states (1 = open)
    :param params: the N plants' parameters
    :return: post-step levels (N, 6), supplied (N,) and leaked (N,) volumes over the step
    """
    levels = np.asarray(levels, dtype=np.float64)
    valves = np.asarray(valves)
    if levels.ndim != 2 or levels.shape[1] != N_TANKS:
        raise ValueError(f"levels must have shape (N, {N_TANKS}), got {levels.shape}")
    if valves.shape != levels.shape:
        raise ValueError(f"valves must have shape {levels.shape}, got {valves.shape}")
    if params.n != levels.shape[0]:
        raise ValueError(f"params hold {params.n} plants, levels {levels.shape[0]}")
    opening = np.where(valves > 0.5, params.vmax, params.vmin)
    after, supplied, leaked = _heun_batch(levels, opening, params, limited=False)
    outside = (after < -BOUND_TOLERANCE) | (after > params.height + BOUND_TOLERANCE)
    if outside.any():
        # Choice 2: redo the few plants whose literal step left [0, H] with the guarded flows.
        rows = np.flatnonzero(outside.any(axis=1))
        sub_after, sub_supplied, sub_leaked = _heun_batch(
            levels[rows], opening[rows], params.take(rows), limited=True
        )
        after[rows] = sub_after
        supplied[rows] = sub_supplied
        leaked[rows] = sub_leaked
    np.clip(after, 0.0, params.height, out=after)  # rounding residue only
    return StepResult(after, supplied, leaked)


# --------------------------------------------------------------------------------------------------
# Scalar dynamics (plain Python floats; same arithmetic as the batched path)
# --------------------------------------------------------------------------------------------------


def _rates_scalar(
    x: list[float] | tuple[float, ...],
    conductance: list[float],
    is_open: list[bool],
    p: _ScalarParams,
    limited: bool,
) -> tuple[list[float], float, float]:
    dt = p.dt
    area = p.area
    cap = [x[i] * area[i] / dt for i in range(N_TANKS)]
    pumped = [0.0] * N_TANKS
    leaking = list(p.leak)
    demand_left, demand_right = p.engine_demand
    pump_capacity = p.pump
    for left, right in FEED_SCHEDULE:
        # left wing
        pump = pump_capacity[left]
        wish = pump if pump < demand_left else demand_left
        c = cap[left]
        leak = leaking[left]
        if leak > 0.0 and wish + leak > c:
            if c > 0.0:
                supply = wish * (c / (wish + leak))
                leaking[left] = c - supply
            else:
                supply = wish if wish < c else c
                leaking[left] = 0.0
        else:
            supply = wish if wish < c else c
        pumped[left] = supply
        demand_left -= supply
        # right wing
        pump = pump_capacity[right]
        wish = pump if pump < demand_right else demand_right
        c = cap[right]
        leak = leaking[right]
        if leak > 0.0 and wish + leak > c:
            if c > 0.0:
                supply = wish * (c / (wish + leak))
                leaking[right] = c - supply
            else:
                supply = wish if wish < c else c
                leaking[right] = 0.0
        else:
            supply = wish if wish < c else c
        pumped[right] = supply
        demand_right -= supply

    # rate_i = (inflow_i - outflow_i - pumped_i - leaking_i) / A_i, summed in the batched path's order so
    # that both paths give the same bits (ties between sources are decided on exact equality).
    transfer = [0.0] * N_TANKS
    g = p.g
    potentials = [g * x[i] for i in range(N_TANKS)]
    open_potentials = [potentials[i] for i in range(N_TANKS) if is_open[i]]
    if len(open_potentials) >= 2:
        conduit = max(open_potentials)
        inflow = [0.0] * N_TANKS
        source_conductance = [0.0] * N_TANKS
        total_inflow = 0.0
        source_total = 0.0
        for i in range(N_TANKS):
            if is_open[i]:
                if potentials[i] < conduit:
                    q = (conduit - potentials[i]) * conductance[i]
                    inflow[i] = q
                    total_inflow += q
                else:
                    source_conductance[i] = conductance[i]
                    source_total += conductance[i]
        if total_inflow > 0.0 and source_total > 0.0:
            outflow = [total_inflow * (source_conductance[i] / source_total) for i in range(N_TANKS)]
            if limited:
                factor = 1.0
                for i in range(N_TANKS):
                    room = cap[i] - pumped[i] - leaking[i]
                    if room < 0.0:
                        room = 0.0
                    if outflow[i] > room:
                        ratio = room / outflow[i]
                        if ratio < factor:
                            factor = ratio
                if factor < 1.0:
                    inflow = [q * factor for q in inflow]
                    outflow = [q * factor for q in outflow]
            transfer = [inflow[i] - outflow[i] for i in range(N_TANKS)]
    rates = [(transfer[i] - pumped[i] - leaking[i]) / area[i] for i in range(N_TANKS)]
    return rates, sum(pumped), sum(leaking)


def _heun_scalar(
    levels: list[float] | tuple[float, ...],
    conductance: list[float],
    is_open: list[bool],
    p: _ScalarParams,
    limited: bool,
) -> tuple[list[float], float, float]:
    dt = p.dt
    rates1, supply1, leak1 = _rates_scalar(levels, conductance, is_open, p, limited)
    predicted = [levels[i] + dt * rates1[i] for i in range(N_TANKS)]
    if limited:
        predicted = [v if v > 0.0 else 0.0 for v in predicted]
    rates2, supply2, leak2 = _rates_scalar(predicted, conductance, is_open, p, limited)
    half = dt / 2.0
    after = [levels[i] + half * (rates1[i] + rates2[i]) for i in range(N_TANKS)]
    return after, half * (supply1 + supply2), half * (leak1 + leak2)


def step(
    levels: list[float] | tuple[float, ...] | np.ndarray,
    valves: list[int] | tuple[int, ...] | np.ndarray,
    params: PlantParams,
) -> StepResult:
    """Advance one plant by one control step; the scalar twin of :func:`step_batch`.

    :param levels: six levels before the step (m)
    :param valves: six commanded valve states (1 = open)
    :param params: the plant's parameters
    :return: post-step levels (tuple of six floats), supplied and leaked volumes over the step (floats)
    """
    if isinstance(levels, np.ndarray):
        levels = levels.tolist()
    if isinstance(valves, np.ndarray):
        valves = valves.tolist()
    if len(levels) != N_TANKS or len(valves) != N_TANKS:
        raise ValueError(f"levels and valves must each hold {N_TANKS} values")
    p = params.scalars
    is_open = []
    conductance = []
    for i in range(N_TANKS):
        if valves[i] > 0.5:
            is_open.append(p.vmax[i] > 0.0)
            conductance.append(p.conductance_open[i])
        else:
            is_open.append(p.vmin[i] > 0.0)
            conductance.append(p.conductance_closed[i])
    after, supplied, leaked = _heun_scalar(levels, conductance, is_open, p, False)
    height = p.height
    low = -BOUND_TOLERANCE
    if any(v < low for v in after) or any(after[i] > height[i] + BOUND_TOLERANCE for i in range(N_TANKS)):
        after, supplied, leaked = _heun_scalar(levels, conductance, is_open, p, True)
    return StepResult(
        tuple(0.0 if v < 0.0 else (height[i] if v > height[i] else v) for i, v in enumerate(after)),
        supplied,
        leaked,
    )

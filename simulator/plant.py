"""Parameters and dynamics of the six-tank aircraft fuel-transfer plant (spec/plant.md).

Six tanks in a row across the wings (index 0 = left outermost ... 5 = right outermost) share one fuel
conduit; each tank has a valve to the conduit and a pump to its wing's engine feed. The state is the fuel
level of each tank in metres, the action the commanded valve state (1 = open).

Two implementations of the same dynamics live here:

* :func:`step_batch` advances N plants at once, each with its own parameters (numpy, batch axis first
  in its interface, no Python loop over the batch; internally (6, N) arrays in feed order and reused
  per-thread scratch arrays, see docs/simulator.md). Training and the vector environments use it.
* :func:`step` advances one plant with plain Python floats; the single environment uses it. It performs
  the same floating-point operations in the same order as :func:`step_batch`, so both give the same
  bits (tested step for step on random faults and valves). Bit equality matters: source tanks are those
  exactly at the conduit's level, so a one-ulp difference could change which tank a tie draws from.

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

Size: the scalar and the batched form stay in one module, next to each other, so they can be read (and
kept) operation for operation alike.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import NamedTuple

import numpy as np

N_TANKS = 6
#: One valve per tank (tank <-> conduit): the action is one command per valve.
N_VALVES = N_TANKS
#: The 64 joint valve patterns, one per row (valve 0 first; ``itertools.product((0, 1), repeat=6)`` order).
VALVE_PATTERNS = np.array(list(itertools.product((0, 1), repeat=N_VALVES)), dtype=np.float64)
N_WINGS = 2
LEFT_TANKS = (0, 1, 2)
RIGHT_TANKS = (3, 4, 5)
#: Engine-feed schedule, inner to outer: row k holds the k-th tank visited by (left, right) wing.
FEED_SCHEDULE = ((2, 3), (1, 4), (0, 5))
#: Tanks in the order the schedule visits them (the internal layout of both step implementations).
FEED_ORDER = tuple(t for pair in FEED_SCHEDULE for t in pair)  # (2, 3, 1, 4, 0, 5)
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
        """The parameters as plain Python floats (tank order, and feed order for the scalar step)."""
        order = list(FEED_ORDER)
        g = self.g
        return _ScalarParams(
            height=tuple(self.height.tolist()),
            area=tuple(self.area.tolist()),
            vmin=tuple(self.vmin.tolist()),
            vmax=tuple(self.vmax.tolist()),
            engine_demand=tuple(self.engine_demand.tolist()),
            dt=self.dt,
            height_fed=tuple(self.height[order].tolist()),
            area_fed=tuple(self.area[order].tolist()),
            pump_fed=tuple(self.pump[order].tolist()),
            leak_fed=tuple(self.leak[order].tolist()),
            conductance_open_fed=tuple((g * (self.vmax / self.resistance))[order].tolist()),
            conductance_closed_fed=tuple((g * (self.vmin / self.resistance))[order].tolist()),
            unit_area=bool(np.all(self.area == 1.0)),
            has_leak=bool(np.any(self.leak > 0.0)),
            height_min=float(self.height.min()),
        )


class _ScalarParams(NamedTuple):
    height: tuple[float, ...]
    area: tuple[float, ...]
    vmin: tuple[float, ...]
    vmax: tuple[float, ...]
    engine_demand: tuple[float, ...]
    dt: float
    height_fed: tuple[float, ...]
    area_fed: tuple[float, ...]
    pump_fed: tuple[float, ...]
    leak_fed: tuple[float, ...]
    conductance_open_fed: tuple[float, ...]
    conductance_closed_fed: tuple[float, ...]
    unit_area: bool
    has_leak: bool
    height_min: float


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

    @cached_property
    def kernel(self) -> _Kernel:
        """Constants of the batched step in its internal layout (rebuilt after :meth:`set_row`)."""
        return _Kernel(self)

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
        self.__dict__.pop("kernel", None)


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
# Batched dynamics (numpy). Internally the tank axis comes first and in feed order, so that each stage
# of the engine-feed schedule is a contiguous (2, N) block: rows 2k and 2k+1 are the k-th tank visited
# by the left and the right wing.
# --------------------------------------------------------------------------------------------------

_ORDER = np.array(FEED_ORDER)
_CLOSED_OFFSET = 1e6  # far above any level (m), predictor included


class _Kernel:
    """Per-batch constants in the internal layout (6, N), feed order; skips operations that are exact
    identities (unit area, unit dt, no leak anywhere) so that the arithmetic matches the scalar path."""

    def __init__(self, params: BatchParams) -> None:
        t = lambda a: np.ascontiguousarray(a.T[_ORDER])  # noqa: E731
        self.n = params.n
        self.dt = params.dt
        self.area = t(params.area)
        self.unit_cap = bool(np.all(params.area == 1.0)) and params.dt == 1.0
        self.unit_area = bool(np.all(params.area == 1.0))
        self.height = t(params.height)
        self.pump = t(params.pump)
        self.leak = t(params.leak) if np.any(params.leak > 0.0) else None
        self.leak_mask = t(params.leak > 0.0)
        self.stage_leaks = [bool(self.leak_mask[2 * s : 2 * s + 2].any()) for s in range(3)]
        self.conductance_open = t(params.g * (params.vmax / params.resistance))
        self.conductance_closed = t(params.g * (params.vmin / params.resistance))
        self.demand = np.ascontiguousarray(params.engine_demand.T)
        self.local = threading.local()  # per-thread scratch arrays (_Workspace)
        uniform = bool(np.all(params.height == params.height.flat[0]))
        self.height_scalar = float(params.height.flat[0]) if uniform else None

    def take(self, columns: np.ndarray) -> _Kernel:
        sub = object.__new__(_Kernel)
        sub.__dict__.update(self.__dict__)
        names = ("area", "height", "pump", "conductance_open", "conductance_closed", "demand", "leak_mask")
        for name in names:
            setattr(sub, name, getattr(self, name)[:, columns])
        sub.leak = None if self.leak is None else self.leak[:, columns]
        sub.n = len(columns)
        sub.local = threading.local()
        return sub


class _Workspace:
    """Scratch arrays of one batch size, reused across steps: fresh (6, N) temporaries cost page faults
    that dominate the arithmetic at large N. One per thread (see :meth:`_Kernel.workspace`)."""

    def __init__(self, n: int) -> None:
        shape = (N_TANKS, n)
        self.x = np.empty(shape)
        self.conductance = np.empty(shape)
        self.offset = np.empty(shape)
        self.scratch = np.empty(shape)
        self.pumped = np.empty(shape)
        self.leaking = np.empty(shape)
        self.head = np.empty(shape)
        self.outflow = np.empty(shape)
        self.rates1 = np.empty(shape)
        self.rates2 = np.empty(shape)
        self.predicted = np.empty(shape)
        self.mask = np.empty(shape, dtype=bool)
        self.demand = np.empty((N_WINGS, n))
        self.wish = np.empty((N_WINGS, n))
        self.conduit = np.empty(n)
        self.total_inflow = np.empty(n)
        self.source_total = np.empty(n)
        self.denominator = np.empty(n)
        self.no_source = np.empty(n, dtype=bool)


def _workspace(k: _Kernel) -> _Workspace:
    ws = getattr(k.local, "workspace", None)
    if ws is None:
        ws = k.local.workspace = _Workspace(k.n)
    return ws


def _rates_batch(
    x: np.ndarray,
    conductance: np.ndarray,
    closed_offset: np.ndarray,
    k: _Kernel,
    limited: bool,
    ws: _Workspace,
    rates: np.ndarray,
    transfer: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """f(x, u) in the internal layout, into ``rates`` (6, N); also supply rate (N,), leak rate (N,) or None.

    ``limited`` selects the guarded form of choice 2 (module docstring). ``transfer=False`` says that no
    plant has more than one open tank: a lone open tank is its own source at the conduit's level, so
    every flow is zero; they are skipped, which leaves every rate's value unchanged (only the sign of a
    zero may differ).
    """
    if k.unit_cap:
        cap = x  # most a tank can give over the step (m^3/s)
    else:
        cap = np.multiply(x, k.area, out=ws.scratch)
        cap /= k.dt
    pumped = ws.pumped
    demand = ws.demand
    demand[...] = k.demand  # (2, N) still unmet
    wish = ws.wish
    leaking = None
    if k.leak is not None:
        leaking = ws.leaking
        leaking[...] = k.leak
    for stage in range(3):
        rows = slice(2 * stage, 2 * stage + 2)
        np.minimum(k.pump[rows], demand, out=wish)
        np.minimum(wish, cap[rows], out=pumped[rows])
        if leaking is not None and k.stage_leaks[stage]:
            leak = leaking[rows]
            c = cap[rows]
            over = wish + leak > c
            over &= k.leak_mask[rows]
            if over.any():
                # Choice 1: pump and leak scaled together so that the tank just empties; a tank with
                # nothing in it (c <= 0, only at the Heun predictor) leaks nothing.
                drawn = wish + leak
                positive = over & (c > 0.0)
                scale = np.divide(c, drawn, out=np.zeros_like(c), where=positive)
                supply = np.where(positive, wish * scale, pumped[rows])
                pumped[rows] = supply
                leaking[rows] = np.where(positive, c - supply, np.where(over, 0.0, leak))
        demand -= pumped[rows]

    if not transfer:  # no plant has two open tanks: no flow (see the docstring)
        np.negative(pumped, out=rates)
        if leaking is not None:
            rates -= leaking
        if not k.unit_area:
            rates /= k.area
        return rates, pumped.sum(axis=0), None if leaking is None else leaking.sum(axis=0)

    # Transfer through the shared conduit: sinks get g (x_c - x_j) w_j / R_j, drawn from the sources
    # (open tanks at the conduit's level, where x_c - x_j == 0 exactly) in proportion to conductance.
    # closed_offset is 0 for open tanks (x - 0 == x exactly) and 1e6 for closed ones, which keeps them
    # out of the max; a plant with no open tank gets a meaningless conduit level, but all its
    # conductances are 0, so nothing flows (a masked reduction would be 20x slower).
    conduit = np.max(np.subtract(x, closed_offset, out=ws.head), axis=0, out=ws.conduit)
    head = np.subtract(conduit, x, out=ws.head)
    inflow = np.multiply(head, conductance, out=rates)
    total_inflow = np.sum(inflow, axis=0, out=ws.total_inflow)
    outflow = np.multiply(np.equal(head, 0.0, out=ws.mask), conductance, out=ws.outflow)
    source_total = np.sum(outflow, axis=0, out=ws.source_total)
    # no source means no open tank, hence no inflow either: 0 / 1
    denominator = np.add(source_total, np.equal(source_total, 0.0, out=ws.no_source), out=ws.denominator)
    outflow *= np.divide(total_inflow, denominator, out=ws.denominator)
    if limited:
        room = cap - pumped
        if leaking is not None:
            room -= leaking
        np.maximum(room, 0.0, out=room)
        short = outflow > room
        if short.any():
            factor = np.divide(room, outflow, out=np.ones_like(room), where=short).min(axis=0)
            inflow *= factor
            outflow *= factor
    rates -= outflow
    rates -= pumped
    if leaking is not None:
        rates -= leaking
    if not k.unit_area:
        rates /= k.area
    return rates, pumped.sum(axis=0), None if leaking is None else leaking.sum(axis=0)


def _heun_batch(
    x: np.ndarray, conductance: np.ndarray, closed_offset: np.ndarray, k: _Kernel, limited: bool,
    ws: _Workspace, transfer: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Heun step; the new levels are left in ``ws.rates1``."""
    rates1, supply1, leak1 = _rates_batch(x, conductance, closed_offset, k, limited, ws, ws.rates1, transfer)
    predicted = ws.predicted
    if k.dt == 1.0:
        np.add(x, rates1, out=predicted)
    else:
        np.multiply(rates1, k.dt, out=predicted)
        predicted += x
    if limited:
        np.maximum(predicted, 0.0, out=predicted)
    rates2, supply2, leak2 = _rates_batch(
        predicted, conductance, closed_offset, k, limited, ws, ws.rates2, transfer
    )
    half = k.dt / 2.0
    rates1 += rates2
    rates1 *= half
    rates1 += x
    supplied = (supply1 + supply2) * half
    leaked = np.zeros(k.n) if leak1 is None or leak2 is None else (leak1 + leak2) * half
    return rates1, supplied, leaked


def step_batch(levels: np.ndarray, valves: np.ndarray, params: BatchParams) -> StepResult:
    """Advance N plants by one control step (one Heun step of length dt, valves held).

    In-place numpy on per-thread scratch arrays, no Python loop over the batch.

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
    k = params.kernel
    ws = _workspace(k)
    x = np.take(levels.T, _ORDER, axis=0, out=ws.x)
    conductance, closed_offset = _conduit_batch(valves.T[_ORDER] > 0.5, k, ws.conductance, ws.offset, ws)
    after, supplied, leaked = _advance_batch(x, conductance, closed_offset, k, ws)
    out = np.empty_like(levels)
    out[:, _ORDER] = after.T
    return StepResult(out, supplied, leaked)


def _conduit_batch(
    commanded: np.ndarray, k: _Kernel, conductance: np.ndarray, closed_offset: np.ndarray, ws: _Workspace
) -> tuple[np.ndarray, np.ndarray]:
    """Each tank's conductance g w / R and closed offset (6, N, internal layout) for the commanded-open
    mask ``commanded`` (6, N), written into the two given arrays."""
    # bool * float selects exactly (1 * c == c, 0 * c == 0), faster than np.where
    np.multiply(commanded, k.conductance_open, out=conductance)
    conductance += np.multiply(~commanded, k.conductance_closed, out=ws.scratch)
    np.multiply(np.less_equal(conductance, 0.0, out=ws.mask), _CLOSED_OFFSET, out=closed_offset)
    return conductance, closed_offset


def _advance_batch(
    x: np.ndarray, conductance: np.ndarray, closed_offset: np.ndarray, k: _Kernel, ws: _Workspace,
    transfer: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The step of :func:`step_batch` in the internal layout: levels (6, N, left in ``ws.rates1``),
    supplied (N,) and leaked (N,). ``transfer=False``: no plant has two open tanks (:func:`_rates_batch`)."""
    after, supplied, leaked = _heun_batch(x, conductance, closed_offset, k, False, ws, transfer)
    if k.height_scalar is not None:
        low, high = after.min(), after.max()
        outside_any = low < -BOUND_TOLERANCE or high > k.height_scalar + BOUND_TOLERANCE
        needs_clip = low < 0.0 or high > k.height_scalar
    else:
        outside_any = bool(((after < -BOUND_TOLERANCE) | (after > k.height + BOUND_TOLERANCE)).any())
        needs_clip = True
    if outside_any:
        # Choice 2: redo the few plants whose literal step left [0, H] with the guarded flows.
        outside = (after < -BOUND_TOLERANCE) | (after > k.height + BOUND_TOLERANCE)
        columns = np.flatnonzero(outside.any(axis=0))
        sub = k.take(columns)
        sub_after, sub_supplied, sub_leaked = _heun_batch(
            x[:, columns], conductance[:, columns], closed_offset[:, columns], sub, True, _Workspace(sub.n),
            transfer,
        )
        after[:, columns] = sub_after
        supplied[columns] = sub_supplied
        leaked[columns] = sub_leaked
    if outside_any or needs_clip:  # rounding residue only (the guarded step keeps within bounds)
        np.clip(after, 0.0, k.height_scalar if k.height_scalar is not None else k.height, out=after)
    return after, supplied, leaked


# --------------------------------------------------------------------------------------------------
# Scalar dynamics (plain Python floats in feed order; the same arithmetic, operation for operation, as
# the batched path, so that both give the same bits -- ties between sources are exact comparisons)
# --------------------------------------------------------------------------------------------------


def _rates_scalar(
    x: list[float], conductance: list[float], is_open: list[bool], p: _ScalarParams, limited: bool
) -> tuple[list[float], float, float]:
    dt = p.dt
    area = p.area_fed
    cap = x if p.unit_area and dt == 1.0 else [x[i] * area[i] / dt for i in range(N_TANKS)]
    pumped = [0.0] * N_TANKS
    has_leak = p.has_leak
    leaking = list(p.leak_fed) if has_leak else pumped  # never written when there is no leak
    pump_capacity = p.pump_fed
    demand_left, demand_right = p.engine_demand
    for i in range(N_TANKS):
        d = demand_right if i & 1 else demand_left
        pump = pump_capacity[i]
        wish = pump if pump < d else d
        c = cap[i]
        supply = wish if wish < c else c
        if has_leak:
            leak = leaking[i]
            if leak > 0.0 and wish + leak > c:
                if c > 0.0:
                    supply = wish * (c / (wish + leak))
                    leaking[i] = c - supply
                else:
                    leaking[i] = 0.0
        pumped[i] = supply
        if i & 1:
            demand_right = d - supply
        else:
            demand_left = d - supply

    conduit = -np.inf
    for i in range(N_TANKS):
        if is_open[i] and x[i] > conduit:
            conduit = x[i]
    if conduit == -np.inf:
        conduit = 0.0
    inflow = [0.0] * N_TANKS
    source_conductance = [0.0] * N_TANKS
    total_inflow = 0.0
    source_total = 0.0
    for i in range(N_TANKS):
        head = conduit - x[i]
        q = head * conductance[i]
        inflow[i] = q
        total_inflow += q
        if head == 0.0:  # a source (or a closed tank, whose conductance is 0)
            source_conductance[i] = conductance[i]
            source_total += conductance[i]
    ratio = total_inflow / source_total if source_total > 0.0 else 0.0
    outflow = [c * ratio for c in source_conductance]
    if limited:
        factor = 1.0
        for i in range(N_TANKS):
            room = cap[i] - pumped[i]
            if has_leak:
                room -= leaking[i]
            if room < 0.0:
                room = 0.0
            if outflow[i] > room:
                r = room / outflow[i]
                if r < factor:
                    factor = r
        inflow = [q * factor for q in inflow]
        outflow = [q * factor for q in outflow]
    if has_leak:
        rates = [inflow[i] - outflow[i] - pumped[i] - leaking[i] for i in range(N_TANKS)]
    else:
        rates = [inflow[i] - outflow[i] - pumped[i] for i in range(N_TANKS)]
    if not p.unit_area:
        rates = [rates[i] / area[i] for i in range(N_TANKS)]
    return rates, sum(pumped), sum(leaking) if has_leak else 0.0


def _heun_scalar(
    x: list[float], conductance: list[float], is_open: list[bool], p: _ScalarParams, limited: bool
) -> tuple[list[float], float, float]:
    dt = p.dt
    rates1, supply1, leak1 = _rates_scalar(x, conductance, is_open, p, limited)
    if dt == 1.0:
        predicted = [x[i] + rates1[i] for i in range(N_TANKS)]
    else:
        predicted = [x[i] + dt * rates1[i] for i in range(N_TANKS)]
    if limited:
        predicted = [v if v > 0.0 else 0.0 for v in predicted]
    rates2, supply2, leak2 = _rates_scalar(predicted, conductance, is_open, p, limited)
    half = dt / 2.0
    after = [(rates1[i] + rates2[i]) * half + x[i] for i in range(N_TANKS)]
    return after, (supply1 + supply2) * half, (leak1 + leak2) * half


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
    x = [levels[2], levels[3], levels[1], levels[4], levels[0], levels[5]]
    u = (valves[2], valves[3], valves[1], valves[4], valves[0], valves[5])
    c_open, c_closed = p.conductance_open_fed, p.conductance_closed_fed
    conductance = [c_open[i] if u[i] > 0.5 else c_closed[i] for i in range(N_TANKS)]
    is_open = [c > 0.0 for c in conductance]
    after, supplied, leaked = _heun_scalar(x, conductance, is_open, p, False)
    height = p.height_fed
    low, high = min(after), max(after)
    if high > p.height_min and any(after[i] > height[i] + BOUND_TOLERANCE for i in range(N_TANKS)):
        low = -np.inf
    if low < -BOUND_TOLERANCE:
        after, supplied, leaked = _heun_scalar(x, conductance, is_open, p, True)
        low, high = min(after), max(after)
    if low < 0.0 or high > p.height_min:
        after = [0.0 if v < 0.0 else (height[i] if v > height[i] else v) for i, v in enumerate(after)]
    clipped = after
    # back from feed order (2, 3, 1, 4, 0, 5) to tank order
    return StepResult(
        (clipped[4], clipped[2], clipped[0], clipped[1], clipped[3], clipped[5]), supplied, leaked
    )

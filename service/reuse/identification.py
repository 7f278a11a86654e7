"""Fault identification: the fault family's 18 parameters measured from a transition buffer.

The family (spec/plant.md) has, per tank i, the valve's minimum opening ``vmin_i`` in [0, 1], the leak
rate ``leak_i`` in [0, 0.1] m^3/s and the pump's remaining capacity ``pump_i`` in [0, 1] (a fraction of
the nominal capacity). :func:`identify` estimates them from a :class:`~service.reuse.buffer.TransitionBuffer`
(measured levels, commanded valves, measured next levels, fuel supplied) and an optional diagnosis.

How (the dynamics are piecewise -- min/max in the pumps, a valve joins the conduit only when its opening
is above zero -- so a plain descent from the nominal point gets stuck):

1. **Multi-step prediction.** The buffer is cut into its episodes (a ``done`` or a break in the chain
   ``next_levels[t] == levels[t+1]`` ends one) and each episode into windows of ``window`` steps. A
   candidate parameter set is scored by simulating every window from its measured start with the
   recorded valves and comparing the predicted levels and supply with the measured ones at every step.
   A leak or a valve's error grows along the window while the sensor noise does not, which is what makes
   the fit usable at 2 mm noise (a one-step fit is not). All candidates x all windows advance in one
   :func:`~simulator.plant.step_batch` call per window step.
2. **Greedy structure search.** Faults are few: from a start (the nominal plant, and the diagnosis when
   there is one) every absent parameter is tried at every value of a coarse grid in one batch; the one
   that lowers the cost most is added if the drop is significant (``significance``, in units of the
   noise's chi-square), and all present parameters are then refined jointly (a bounded
   Levenberg-Marquardt whose finite-difference Jacobian is one batched call). Repeated until no
   addition is significant; present parameters whose removal is not significant are pruned. The start
   with the lower penalised cost wins.
3. **Excitation.** Each parameter is scanned over a uniform grid of its range with the others at the
   estimate; a parameter for which the nominal value and most of its range fit the data as well as
   the estimate (a pump that never had to supply, a valve never closed while another was open, a leak
   in an empty tank) is reported *unidentified*: nominal in the point estimate, uniform over its
   range in the posterior. A parameter whose nominal value does not fit is identified even when its
   magnitude is poorly determined (its posterior is then wide). These scans run on the screening windows
   (every ``screen_stride`` steps, as before round 2); on all windows the bench gave the same structure
   on the same faults (issue 12: the 0.957 -> 0.867 drop blamed on them was two different samples).
4. **Posterior.** For each identified parameter, a 1-D conditional likelihood ``exp(-chi2 / 2)`` on a
   grid around the estimate (and the coarse grid) with the others fixed, on all windows, under a
   spike-and-slab prior (the nominal value, where the prediction jumps, against a uniform slab over the
   range, with prior odds slab : spike = exp(-significance / 2), the search's own charge for a
   component: with even odds the posterior put small spurious leaks and weak pumps into most samples,
   which the point estimate had rightly left out, and the sampled twin's returns drifted by several per
   cent); samples are drawn from these independently (correlations between parameters are ignored: an
   approximation), and the draws of a non-nominal parameter are spread ``posterior_inflation`` times
   further from the estimate (the conditional scans are too narrow: their 90 % intervals held 61 % of
   the true magnitudes at 2 mm).
5. **Explained verdict.** The noise floor is the RMS residual the *fitted* model itself gives on
   synthetic buffers: the fitted plant replayed from each episode's first measured state with the
   recorded valves, plus seeded sensor noise of the set level (``floor_replays`` replays, mean square).
   The data is explained when its RMS level residual (raw, not whitened: whitening would absorb a
   sensor's offset) is within ``explain_margin`` of that floor (plus ``explain_atol``), and, with sensor
   noise, no out-of-family alternative flags it.
6. **Out-of-family alternatives** (with sensor noise): one extra parameter outside the family, the fault
   held at the estimate: a valve's maximum opening (an open valve passing less than nominal: the family
   never does that) and a level sensor's constant offset (seen where the level is bounded: an empty tank
   that reads full of fuel, and through the conduit's potentials), each per tank over a grid. Its
   chi-square drop on the data is compared with the drop the same search gives on the noise-floor
   replays of the fitted plant, which carry the same noise (noisy window starts bias the conduit's max(),
   so even in-family data gains tens to hundreds of chi-square from either): the data is flagged when
   the drop exceeds ``alternative_factor`` times the replays' largest plus ``significance`` (a
   likelihood-ratio test calibrated by simulation). At zero noise the RMS test alone decides.

The chi-square accounts for the noise on each window's measured start (errors in variables): the
residuals of one window and tank share the start's error, so they are whitened by removing a share of
their sum (generalised least squares for covariance ``sigma^2 (I + 1 1^T)``), which leaves ``sigma^2 +
floor^2`` per residual; it divides by the mean number of windows a transition appears in. With noise, a
level read within 3 sigma of empty or full is left out (the sensor clips there). The start's error is
taken to carry through a window unchanged, exact for a tank outside the conduit and an approximation
inside it (which is why longer windows do not help: 40 steps made stuck-valve sizes worse).

Size: the stages above (windows and predictor, structure search, scans and posterior, the verdicts)
work on one private predictor object and its whitened residuals; they stay in one module until that
object has a public contract of its own (a split along these stages is the next step).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.reuse.buffer import TransitionBuffer
from simulator.faults import Fault, FaultComponent, parse_fault
from simulator.plant import N_TANKS, NOMINAL_PARAMS, BatchParams, PlantParams, step_batch

logger = logging.getLogger(__name__)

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

_SEARCH_GRIDS = (
    np.array([0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0]),  # vmin
    np.array([0.0005, 0.001, 0.002, 0.004, 0.006, 0.008, 0.01, 0.02, 0.05, 0.1]),  # leak
    np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 0.9]),  # pump
)
_PAIR_GRID = np.array([0.05, 0.1, 0.25, 0.5, 0.75, 1.0])
_SCAN_POINTS = 11
#: Relative moves (of a parameter's distance from nominal) tried by the refinement's line search.
_POLISH_MOVES = np.array([-3e-2, -1e-2, -3e-3, -1e-3, -3e-4, -1e-4, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2])
_POLISH_ROUNDS = 4
#: Finite-difference step of the refinement's Jacobian, relative to each parameter's scale.
_FD_STEP = 1e-4
#: A refinement near the noise level stops when an iteration lowers the chi-square by less than this.
_REFINE_TOLERANCE = 1e-2


def _block(p: int) -> int:
    return p // N_TANKS


def _search_grid(p: int) -> np.ndarray:
    return _SEARCH_GRIDS[_block(p)]


def _scan_grid(p: int) -> np.ndarray:
    return np.linspace(LOWER[p], UPPER[p], _SCAN_POINTS)


@dataclass(frozen=True)
class IdentificationSettings:
    """Knobs of :func:`identify`.

    :param sensor_noise: standard deviation of the level sensors (m)
    :param posterior_samples: rows of :attr:`Identification.samples`
    :param window: steps simulated ahead from each measured state
    :param stride: steps between window starts
    :param significance: chi-square drop that adds (or keeps) a parameter
    :param max_parameters: most non-nominal parameters the search adds
    :param unidentified_share: a parameter whose range fits the data over at least this share of its
        scan grid is unidentified
    :param explain_margin: relative excess of the RMS residual over the noise floor still explained
    :param explain_atol: absolute excess (m) still explained (covers rounding at zero noise)
    :param floor_replays: seeded noisy replays of the fitted plant averaged into the noise floor
    :param residual_floor: smallest residual scale (m) of the chi-square (keeps zero noise finite)
    :param refine_iterations: Levenberg-Marquardt iterations of the final refinement (a third of them
        for the refinements inside the search)
    :param screen_stride: steps between window starts when screening candidates (fewer windows)
    :param tries: best screened candidates refined per search round before the search stops
    :param alternative_factor: with sensor noise, an out-of-family alternative flags the data when its
        chi-square drop exceeds this multiple of the largest drop it gives on the noise-floor replays of
        the fitted plant, plus ``significance``
    :param posterior_inflation: the posterior draws of a non-nominal parameter are spread this much
        further from the estimate (calibration of the conditional scans, see bench_identify)
    """

    sensor_noise: float = 0.0
    posterior_samples: int = 64
    window: int = 20
    stride: int = 10
    significance: float = 36.0
    max_parameters: int = 8
    unidentified_share: float = 0.5
    explain_margin: float = 0.10
    explain_atol: float = 1e-6
    residual_floor: float = 1e-6
    floor_replays: int = 4
    refine_iterations: int = 25
    screen_stride: int = 20
    tries: int = 3
    alternative_factor: float = 2.5
    posterior_inflation: float = 2.0

    def __post_init__(self) -> None:
        if self.sensor_noise < 0 or not np.isfinite(self.sensor_noise):
            raise ValueError(f"sensor_noise must be a finite number >= 0, got {self.sensor_noise}")
        if min(self.window, self.stride, self.posterior_samples, self.floor_replays) < 1:
            raise ValueError("window, stride, posterior_samples and floor_replays must be >= 1")


@dataclass(frozen=True)
class Identification:
    """The outcome of :func:`identify`.

    ``fault`` is the point estimate (unidentified parameters nominal), ``estimate`` and ``uncertainty``
    (1-sigma) give all 18 parameters by :data:`PARAMETER_NAMES`, ``unidentified`` the parameters the
    buffer did not excite, ``residuals`` the RMS multi-step level-prediction error (m) of the
    identified, nominal and diagnosed plants and the noise floor, ``explained`` whether the family
    explains the data, ``diagnosis_agrees`` whether the diagnosis has the identified structure (None
    without one), ``samples`` (S, 18) posterior samples, ``out_of_family`` per alternative kind
    (``valve_max``, ``sensor_offset``; empty at zero noise) the tank and value that fit best, the
    chi-square drop on the data and on the noise-floor replays, and whether it flags the data (a
    flagged alternative makes ``explained`` False).
    """

    fault: Fault
    estimate: dict[str, float]
    uncertainty: dict[str, float]
    unidentified: tuple[str, ...]
    residuals: dict[str, float | None]
    explained: bool
    diagnosis_agrees: bool | None
    samples: np.ndarray = field(repr=False)
    diagnosis: Fault | None = None
    sensor_noise: float = 0.0
    noise_estimate: float | None = None
    transitions: int = 0
    wall_s: float = 0.0
    out_of_family: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def params(self) -> PlantParams:
        """The point estimate's plant parameters."""
        return theta_to_params(np.array([self.estimate[name] for name in PARAMETER_NAMES]))

    def posterior_params(self, n: int, seed: int = 0) -> list[PlantParams]:
        """``n`` plants drawn from the posterior samples (without replacement while ``n`` <= S)."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        rng = np.random.default_rng(seed)
        rows = rng.choice(len(self.samples), size=n, replace=n > len(self.samples))
        return [theta_to_params(self.samples[r]) for r in rows]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record without the samples; ``parse_fault(d["fault"])`` gives :attr:`fault` back."""
        return {
            "fault": {"components": [c.to_dict() for c in self.fault.components]},
            "fault_key": self.fault.key,
            "estimate": dict(self.estimate),
            "uncertainty": dict(self.uncertainty),
            "unidentified": list(self.unidentified),
            "residuals": dict(self.residuals),
            "explained": self.explained,
            "diagnosis": None if self.diagnosis is None else {
                "components": [c.to_dict() for c in self.diagnosis.components]
            },
            "diagnosis_agrees": self.diagnosis_agrees,
            "sensor_noise": self.sensor_noise,
            "noise_estimate": self.noise_estimate,
            "transitions": self.transitions,
            "wall_s": self.wall_s,
            "out_of_family": {kind: dict(a) for kind, a in self.out_of_family.items()},
        }


# --------------------------------------------------------------------------------------------------
# Parameters <-> plants
# --------------------------------------------------------------------------------------------------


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


def _magnitude(p: int, value: float) -> float:
    rounded = float(f"{value:.5g}")
    return min(max(rounded, LOWER[p]), UPPER[p])


def theta_to_fault(theta: np.ndarray) -> Fault:
    """The fault whose overrides give ``theta`` (one component per non-nominal parameter, merged when
    magnitudes are equal to 5 significant digits)."""
    parts = []
    for p in range(N_PARAMETERS):
        magnitude = _magnitude(p, float(theta[p]))
        if magnitude == NOMINAL_THETA[p]:
            continue
        parts.append(FaultComponent(KIND_OF_BLOCK[_block(p)], (p % N_TANKS,), magnitude))
    return parse_fault(parts) if parts else parse_fault(None)


def structure(theta: np.ndarray, among: np.ndarray | None = None) -> frozenset[tuple[str, int]]:
    """The set of (kind, tank) with a non-nominal value (optionally only where ``among`` is True)."""
    out = set()
    for p in range(N_PARAMETERS):
        if among is not None and not among[p]:
            continue
        if _magnitude(p, float(theta[p])) != NOMINAL_THETA[p]:
            out.add((KIND_OF_BLOCK[_block(p)], p % N_TANKS))
    return frozenset(out)


# --------------------------------------------------------------------------------------------------
# Windows and the batched multi-step predictor
# --------------------------------------------------------------------------------------------------


def segments(buffer: TransitionBuffer) -> list[tuple[int, int]]:
    """Episodes of the buffer as half-open transition ranges: a ``done`` or a broken chain ends one."""
    n = len(buffer)
    out = []
    start = 0
    for t in range(n):
        last = t == n - 1
        if last or buffer.dones[t] > 0.5 or not np.array_equal(buffer.next_levels[t], buffer.levels[t + 1]):
            out.append((start, t + 1))
            start = t + 1
    return out


def measured(
    buffer: TransitionBuffer, sigma: float, seed: int = 0, bias: tuple[int, float] | None = None
) -> TransitionBuffer:
    """The buffer as level sensors with noise ``sigma`` (m) and an optional ``bias`` (tank, m) report it.

    For tests and benchmarks of identification: each episode's states get one reading each, so a
    transition's ``next_levels`` stays the next one's ``levels``; readings are clipped to [0, 1] m.
    """
    rng = np.random.default_rng(seed)
    levels, next_levels = buffer.levels.copy(), buffer.next_levels.copy()
    for a, b in segments(buffer):
        states = np.vstack([buffer.levels[a:b], buffer.next_levels[b - 1 : b]])
        states = states + rng.normal(0.0, sigma, states.shape) if sigma > 0 else states.copy()
        if bias is not None:
            states[:, bias[0]] += bias[1]
        states = np.clip(states, 0.0, 1.0)
        levels[a:b], next_levels[a:b] = states[:-1], states[1:]
    return TransitionBuffer(
        levels=levels, valves=buffer.valves, rewards=buffer.rewards, next_levels=next_levels,
        dones=buffer.dones, log_probs=buffer.log_probs, supplied=buffer.supplied,
    )


@dataclass
class _Windows:
    start_levels: np.ndarray  # (M, 6)
    valves: np.ndarray  # (k, M, 6)
    target_levels: np.ndarray  # (k, M, 6)
    target_supplied: np.ndarray  # (k, M), 0 where unknown
    level_mask: np.ndarray  # (k, M) window step holds a transition
    level_valid: np.ndarray  # (k, M, 6) ... and its measured level is off the sensor's clipped ends
    supply_mask: np.ndarray  # (k, M) ... and its supply is known
    overlap: float  # mean number of windows per transition

    @property
    def m(self) -> int:
        return self.start_levels.shape[0]

    @property
    def k(self) -> int:
        return self.valves.shape[0]


def _windows(buffer: TransitionBuffer, window: int, stride: int, sigma: float = 0.0) -> _Windows:
    """Windows of ``window`` steps every ``stride`` steps of each episode.

    With sensor noise ``sigma`` a level read within 3 sigma of 0 or H is left out of the fit: the
    sensor clips there, so its error is not the zero-mean noise the chi-square assumes (a spurious weak
    pump could otherwise be fitted to the readings of an empty tank).
    """
    starts, lengths = [], []
    for a, b in segments(buffer):
        for s in range(a, b, stride):
            starts.append(s)
            lengths.append(min(window, b - s))
    m, k = len(starts), window
    valves = np.zeros((k, m, N_TANKS))
    target = np.zeros((k, m, N_TANKS))
    supplied = np.zeros((k, m))
    mask = np.zeros((k, m), dtype=bool)
    for w, (s, length) in enumerate(zip(starts, lengths, strict=True)):
        rows = np.arange(s, s + length)
        valves[:length, w] = buffer.valves[rows]
        target[:length, w] = buffer.next_levels[rows]
        supplied[:length, w] = buffer.supplied[rows]
        mask[:length, w] = True
    supply_mask = mask & np.isfinite(supplied)
    supplied = np.where(supply_mask, supplied, 0.0)
    overlap = float(mask.sum()) / max(len(buffer), 1)
    valid = np.repeat(mask[:, :, None], N_TANKS, axis=2)
    if sigma > 0:
        margin = 3.0 * sigma
        valid &= (target > margin) & (target < NOMINAL_PARAMS.height[None, None, :] - margin)
    return _Windows(
        buffer.levels[starts].copy(), valves, target, supplied, mask, valid, supply_mask, overlap
    )


def _batch_params(thetas: np.ndarray, repeat: int, vmax: np.ndarray | None = None) -> BatchParams:
    """BatchParams of C candidates, each repeated ``repeat`` times (candidate-major rows); ``vmax``
    (C, 6), the valves' maximum openings (an out-of-family alternative), nominal when None."""
    c = thetas.shape[0]
    n = c * repeat
    base = NOMINAL_PARAMS
    rep = lambda a: np.repeat(a, repeat, axis=0)  # noqa: E731
    tile = lambda a: np.broadcast_to(a, (n, *a.shape)).copy()  # noqa: E731
    return BatchParams(
        height=tile(base.height),
        area=tile(base.area),
        resistance=tile(base.resistance),
        vmin=rep(thetas[:, :N_TANKS]),
        vmax=tile(base.vmax) if vmax is None else rep(vmax),
        pump=rep(thetas[:, 2 * N_TANKS :] * base.pump),
        leak=rep(thetas[:, N_TANKS : 2 * N_TANKS]),
        engine_demand=tile(base.engine_demand),
        g=base.g,
        dt=base.dt,
    )


class _Predictor:
    """Scores candidate parameter vectors on the buffer's windows (all candidates in one batch)."""

    def __init__(self, windows: _Windows, sigma: float, floor: float) -> None:
        self.w = windows
        # each window's measured start carries its own sensor noise, shared by all its predictions: the
        # level residuals of one window and tank have covariance sigma^2 (I + 1 1^T); whitening by
        # (I - a 1 1^T), a = (1 - 1 / sqrt(k + 1)) / k, makes them independent with variance sigma^2
        # (the start's error is taken to carry through unchanged: exact for a tank outside the conduit)
        self.variance = sigma**2 + floor**2
        steps = windows.level_valid.sum(axis=0).astype(np.float64)  # (M, 6)
        self._offset_weight = np.where(
            steps > 0, (1.0 - 1.0 / np.sqrt(steps + 1.0)) / np.maximum(steps, 1.0), 0.0
        )
        self.evaluations = 0
        #: observations per transition-scale chi-square (its expected value at the truth)
        self.observations = float(
            (windows.level_valid.sum() + windows.supply_mask.sum()) / windows.overlap
        )

    def residuals(
        self,
        thetas: np.ndarray,
        whiten: bool = True,
        vmax: np.ndarray | None = None,
        offset: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Level residuals (C, k, M, 6), whitened for the start's noise unless ``whiten`` is False, and
        supply residuals (C, k, M); zero where masked.

        Out-of-family alternatives: ``vmax`` (C, 6) the valves' maximum openings; ``offset`` (C, 6) a
        constant offset (m) of each level sensor (the plant runs from the reading minus the offset,
        clipped to [0, H], and its predictions are read plus the offset).
        """
        w = self.w
        thetas = np.atleast_2d(np.clip(thetas, LOWER, UPPER))
        c, m = thetas.shape[0], w.m
        params = _batch_params(thetas, m, vmax)
        x0 = np.tile(w.start_levels, (c, 1))
        shift = None
        if offset is not None:
            shift = np.asarray(offset, dtype=np.float64)[:, None, :]  # (C, 1, 6)
            x0 = np.clip(x0 - np.repeat(offset, m, axis=0), 0.0, NOMINAL_PARAMS.height)
        level_res, supply_res = self._simulate(x0, params, c, shift)
        if whiten:
            start_error = level_res.sum(axis=1) * self._offset_weight[None]  # (C, M, 6)
            level_res -= start_error[:, None] * w.level_valid[None]
        self.evaluations += c
        return level_res, supply_res

    def _simulate(
        self, x: np.ndarray, params: BatchParams, c: int, shift: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Raw level (C, k, M, 6) and supply (C, k, M) residuals of the windows run from ``x``."""
        w = self.w
        m = w.m
        level_res = np.empty((c, w.k, m, N_TANKS))
        supply_res = np.empty((c, w.k, m))
        for j in range(w.k):
            out = step_batch(x, np.tile(w.valves[j], (c, 1)), params)
            x = out.levels
            read = x.reshape(c, m, N_TANKS) if shift is None else x.reshape(c, m, N_TANKS) + shift
            level_res[:, j] = (read - w.target_levels[j]) * w.level_valid[j]
            supply_res[:, j] = (out.supplied.reshape(c, m) - w.target_supplied[j]) * w.supply_mask[j]
        return level_res, supply_res

    def chi2(
        self,
        thetas: np.ndarray,
        vmax: np.ndarray | None = None,
        offset: np.ndarray | None = None,
    ) -> np.ndarray:
        """Chi-square of each candidate (C,), in units of the noise, per transition (overlap removed)."""
        level_res, supply_res = self.residuals(thetas, vmax=vmax, offset=offset)
        ssr = (level_res**2).sum(axis=(1, 2, 3)) + (supply_res**2).sum(axis=(1, 2))
        return ssr / self.variance / self.w.overlap

    def vector(self, thetas: np.ndarray) -> np.ndarray:
        """Whitened residual vectors (C, R) whose squared norm is :meth:`chi2`."""
        level_res, supply_res = self.residuals(thetas)
        c = level_res.shape[0]
        flat = np.concatenate([level_res.reshape(c, -1), supply_res.reshape(c, -1)], axis=1)
        return flat / np.sqrt(self.variance * self.w.overlap)

    def level_rms(self, theta: np.ndarray) -> float:
        """RMS level residual (m) of one candidate's multi-step prediction over all window steps (not
        whitened: a sensor's offset shows in the raw residuals, while whitening absorbs it)."""
        level_res, _ = self.residuals(theta[None], whiten=False)
        count = self.w.level_valid.sum()
        return float(np.sqrt((level_res**2).sum() / max(count, 1)))


# --------------------------------------------------------------------------------------------------
# Search
# --------------------------------------------------------------------------------------------------


def _levenberg_marquardt(
    pred: _Predictor, theta: np.ndarray, idx: np.ndarray, iterations: int
) -> tuple[np.ndarray, float]:
    """Bounded LM on ``theta[idx]``; the Jacobian (forward differences) and the trial steps of several
    dampings are each one batched evaluation."""
    scale = SCALE[idx]
    lam = 1e-3
    base = pred.vector(theta[None])[0]
    cost = float(base @ base)
    for _ in range(iterations):
        h = _FD_STEP * scale
        step_dir = np.where(theta[idx] + h > UPPER[idx], -h, h)
        probes = np.repeat(theta[None], len(idx), axis=0)
        probes[np.arange(len(idx)), idx] += step_dir
        jac = ((pred.vector(probes) - base) / step_dir[:, None]).T  # (R, A)
        g = jac.T @ base
        hess = jac.T @ jac
        diag = np.diag(hess).copy()
        diag[diag <= 0] = 1.0
        lams = np.concatenate([[0.0], lam * np.array([0.01, 1.0, 100.0, 1e4])])
        trials = np.repeat(theta[None], len(lams), axis=0)
        for r, lm in enumerate(lams):
            try:
                delta = np.linalg.lstsq(hess + lm * np.diag(diag), -g, rcond=None)[0]
            except np.linalg.LinAlgError:
                delta = np.zeros(len(idx))
            trials[r, idx] = np.clip(theta[idx] + delta, LOWER[idx], UPPER[idx])
        vectors = pred.vector(trials)
        costs = (vectors**2).sum(axis=1)
        best = int(np.argmin(costs))
        if costs[best] < cost:
            improvement = cost - costs[best]
            theta, base, cost = trials[best], vectors[best], float(costs[best])
            lam = max(lams[best] / 10.0, 1e-9)
            # converged, or (near the noise level) no longer moving the chi-square measurably
            noisy_fit = cost > 0.1 * pred.observations
            if improvement <= 1e-12 * cost or cost < 1e-20 or (noisy_fit and improvement < _REFINE_TOLERANCE):
                break
        else:
            lam = lams[-1] * 10.0
            if lam > 1e8:
                break
    return theta, cost


def _refine(
    pred: _Predictor, theta: np.ndarray, active: list[int], iterations: int
) -> tuple[np.ndarray, float]:
    """Refine the active parameters jointly; returns (theta, chi2).

    Levenberg-Marquardt, then a batched line search of small relative moves of each parameter, which
    crosses the small discontinuities of the multi-step prediction (a tank that empties one step
    earlier, a tie between sources) where LM stalls; LM again after every accepted move.
    """
    theta = theta.copy()
    if not active:
        return theta, float(pred.chi2(theta[None])[0])
    idx = np.array(active)
    theta, cost = _levenberg_marquardt(pred, theta, idx, iterations)
    for _ in range(_POLISH_ROUNDS):
        if cost < 1e-20:
            break
        trials = []
        for p in idx:
            span = max(abs(theta[p] - NOMINAL_THETA[p]), 0.01 * SCALE[p])
            for f in _POLISH_MOVES:
                trial = theta.copy()
                trial[p] = np.clip(theta[p] + f * span, LOWER[p], UPPER[p])
                trials.append(trial)
        costs = pred.chi2(np.array(trials))
        best = int(np.argmin(costs))
        if costs[best] >= cost - max(_REFINE_TOLERANCE, 1e-9 * cost):
            break
        theta, cost = _levenberg_marquardt(pred, trials[best], idx, iterations)
    return theta, cost


def _candidates(theta: np.ndarray, active: list[int]) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """Every absent parameter at every search-grid value, and every pair of absent stuck valves at a
    common opening (two stuck valves are needed for any flow while all others are closed)."""
    rows, labels = [], []
    for p in range(N_PARAMETERS):
        if p in active:
            continue
        for v in _search_grid(p):
            trial = theta.copy()
            trial[p] = v
            rows.append(trial)
            labels.append((p,))
    free_valves = [p for p in range(N_TANKS) if p not in active]
    for i, p in enumerate(free_valves):
        for q in free_valves[i + 1 :]:
            for v in _PAIR_GRID:
                trial = theta.copy()
                trial[[p, q]] = v
                rows.append(trial)
                labels.append((p, q))
    return np.array(rows), labels


def _greedy(
    pred: _Predictor, screen: _Predictor, start: np.ndarray, settings: IdentificationSettings
) -> tuple[np.ndarray, float]:
    """Forward selection with joint refinement, then pruning; returns (theta, chi2).

    Candidates are screened on ``screen`` (fewer windows); the best few are refined on ``pred`` and
    the first whose refined chi2 drops by ``significance`` is kept.
    """
    tau = settings.significance
    theta = start.copy()
    active = [p for p in range(N_PARAMETERS) if theta[p] != NOMINAL_THETA[p]]
    quick = max(1, settings.refine_iterations // 3)
    theta, cost = _refine(pred, theta, active, quick)
    while len(active) < settings.max_parameters:
        candidates, labels = _candidates(theta, active)
        if not len(candidates):
            break
        order = np.argsort(screen.chi2(candidates))
        tried: set[tuple[int, ...]] = set()
        accepted = False
        for r in order:
            if labels[r] in tried:
                continue
            tried.add(labels[r])
            if len(tried) > settings.tries:
                break
            trial_active = active + [p for p in labels[r] if p not in active]
            new_theta, new_cost = _refine(pred, candidates[r], trial_active, quick)
            if cost - new_cost >= tau:
                theta, cost, active = new_theta, new_cost, trial_active
                accepted = True
                break
        if not accepted:
            break
    # prune: a parameter whose removal costs less than tau goes back to nominal
    changed = True
    while changed and active:
        changed = False
        trials = np.repeat(theta[None], len(active), axis=0)
        for r, p in enumerate(active):
            trials[r, p] = NOMINAL_THETA[p]
        costs = pred.chi2(trials)
        r = int(np.argmin(costs))
        if costs[r] - cost < tau:
            active.pop(r)
            theta, cost = _refine(pred, trials[r], active, quick)
            changed = True
    absent = [p for p in range(N_PARAMETERS) if p not in active]
    theta[absent] = NOMINAL_THETA[absent]
    return _refine(pred, theta, active, settings.refine_iterations)


def _scan(
    pred: _Predictor, theta: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, float]:
    """Per parameter: scan values and chi2 (others at the estimate); the curvature sigma (18,) and the
    estimate's own chi2."""
    # curvature from one-sided finite differences
    h = 1e-6 * SCALE
    step_dir = np.where(theta + h > UPPER, -h, h)
    probes = np.repeat(theta[None], N_PARAMETERS, axis=0)
    probes[np.arange(N_PARAMETERS), np.arange(N_PARAMETERS)] += step_dir
    base = pred.vector(theta[None])[0]
    jac = (pred.vector(probes) - base) / step_dir[:, None]
    info = (jac**2).sum(axis=1)
    sigma = np.where(info > 0, 1.0 / np.sqrt(np.maximum(info, 1e-300)), UPPER - LOWER)
    sigma = np.minimum(sigma, UPPER - LOWER)
    values: list[np.ndarray] = []
    for p in range(N_PARAMETERS):
        local = theta[p] + sigma[p] * np.array([-3, -2, -1, -0.5, 0.5, 1, 2, 3])
        grid = np.concatenate([_scan_grid(p), local, [theta[p], NOMINAL_THETA[p]]])
        values.append(np.unique(np.clip(grid, LOWER[p], UPPER[p])))
    sizes = [len(v) for v in values]
    trials = np.repeat(theta[None], sum(sizes), axis=0)
    offset = 0
    for p, v in enumerate(values):
        trials[offset : offset + len(v), p] = v
        offset += len(v)
    costs = pred.chi2(np.vstack([trials, theta[None]]))
    split = np.split(costs[:-1], np.cumsum(sizes)[:-1])
    return values, [np.asarray(s) for s in split], sigma, float(costs[-1])


def _conditional(
    values: np.ndarray, costs: np.ndarray, cost: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The density exp(-(chi2 - min) / 2) on sorted ``values``, with chi2 interpolated linearly on 16
    sub-cells of each cell: (points, cell masses, rates). Within a sub-cell the density is
    exp(-rate (x - left end)), integrated exactly: the trapezoid rule gave a sub-cell next to a sharp
    peak (noise 0: chi2 from 9 to 1e10 over 0.006) half its width times the peak's edge, more than the
    peak itself, and the posterior of a noise-free pump spread over +-12 %."""
    cells_of = zip(values[:-1], values[1:], strict=True)
    fine = np.unique(np.concatenate([np.linspace(a, b, 17) for a, b in cells_of]))
    chi2 = np.interp(fine, values, costs)
    shifted = np.maximum(chi2 - min(cost, chi2.min()), 0.0)
    dens = np.exp(-0.5 * shifted)
    widths = np.diff(fine)
    drop = 0.5 * np.diff(shifted)  # exponent's change over each sub-cell
    flat = np.abs(drop) < 1e-9
    safe = np.where(flat, 1.0, drop)
    # the integral of exp(-c0/2 - drop t / w) over t in [0, w]: w (d0 - d1) / drop
    cells = np.where(flat, 0.5 * (dens[:-1] + dens[1:]) * widths, widths * (dens[:-1] - dens[1:]) / safe)
    rates = np.where(widths > 0, drop / np.where(widths > 0, widths, 1.0), 0.0)
    return fine, np.maximum(cells, 0.0), rates


def _sample_conditional(
    values: np.ndarray, cells: np.ndarray, n: int, rng: np.random.Generator, rates: np.ndarray | None = None
) -> np.ndarray:
    """``n`` draws: a cell by its mass, then a point in it by the density exp(-rate (x - left end))
    (uniform where ``rates`` is None or a rate is ~0)."""
    if len(values) < 2 or cells.sum() <= 0:
        return np.full(n, values[int(np.argmin(np.abs(values - values.mean())))] if len(values) else 0.0)
    cell = rng.choice(len(cells), size=n, p=cells / cells.sum())
    width = values[cell + 1] - values[cell]
    u = rng.random(n)
    if rates is None:
        return values[cell] + u * width
    exponent = np.abs(rates[cell]) * width
    tiny = exponent < 1e-9
    # inverse CDF of exp(-|r| t) on [0, w], measured from the cell's denser end
    rate = np.where(tiny, 1.0, np.abs(rates[cell]))
    t = np.where(tiny, u * width, -np.log1p(u * np.expm1(-exponent)) / rate)
    t = np.clip(t, 0.0, width)
    return np.where(rates[cell] >= 0, values[cell] + t, values[cell + 1] - t)


def _cell_moments(values: np.ndarray, cells: np.ndarray) -> tuple[float, float]:
    total = cells.sum()
    if total <= 0:
        return float(values.mean()), 0.0
    mids = 0.5 * (values[:-1] + values[1:])
    widths = np.diff(values)
    mean = float((cells * mids).sum() / total)
    second = float((cells * (mids**2 + widths**2 / 12.0)).sum() / total)
    return mean, float(np.sqrt(max(second - mean**2, 0.0)))


def _posterior(
    values: np.ndarray, costs: np.ndarray, cost: float, p: int, n: int, rng: np.random.Generator,
    penalty: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Samples (n,) and 1-sigma of one parameter's conditional posterior under a spike-and-slab prior:
    the nominal value (the prediction jumps there: a valve at 0 leaves the conduit) against a uniform
    slab over the range, with prior odds slab : spike = exp(-penalty / 2) (``penalty``: the chi-square
    the search charges for a component, so that the posterior agrees with the point estimate on which
    components are present). The spike weighs exp(-chi2_nominal / 2); the slab the likelihood's
    integral over the non-nominal scan values divided by the range."""
    nominal = NOMINAL_THETA[p]
    off = values != nominal
    floor = min(cost, costs.min())
    spike = float(np.exp(-0.5 * max(costs[~off][0] - floor, 0.0))) if (~off).any() else 0.0
    if off.sum() >= 2:
        v, cells, rates = _conditional(values[off], costs[off], floor)
    else:
        v, cells, rates = values[off], np.zeros(0), np.zeros(0)
    slab = float(cells.sum()) / (UPPER[p] - LOWER[p]) * float(np.exp(-0.5 * penalty))
    if spike + slab <= 0:
        return np.full(n, nominal), 0.0
    share = spike / (spike + slab)
    draws = _sample_conditional(v, cells, n, rng, rates) if slab > 0 else np.full(n, nominal)
    draws = np.where(rng.random(n) < share, nominal, draws)
    mean_slab, std_slab = _cell_moments(v, cells) if slab > 0 else (nominal, 0.0)
    mean = share * nominal + (1 - share) * mean_slab
    second = share * nominal**2 + (1 - share) * (std_slab**2 + mean_slab**2)
    return draws, float(np.sqrt(max(second - mean**2, 0.0)))


# --------------------------------------------------------------------------------------------------
# Out-of-family alternatives
# --------------------------------------------------------------------------------------------------

#: Out-of-family alternatives: one extra parameter per tank, each tried over a coarse grid with the fault
#: at its estimate, then around the best value: a valve's maximum opening, a level sensor's offset (m).
ALTERNATIVES = ("valve_max", "sensor_offset")
_VMAX_GRID = np.array([0.2, 0.35, 0.5, 0.65, 0.8, 0.9])
_OFFSET_GRID = np.array([1.0, 2.5, 5.0, 10.0, 20.0]) * 1e-3
_LOCAL_MOVES = np.array([-0.3, -0.15, -0.05, 0.05, 0.15, 0.3])


def _alternative_rows(kind: str, tank: int, values: np.ndarray) -> np.ndarray:
    """The vmax or offset rows (n, 6) of one alternative at ``values`` (the others nominal)."""
    rows = np.tile(NOMINAL_PARAMS.vmax if kind == "valve_max" else np.zeros(N_TANKS), (len(values), 1))
    rows[:, tank] = values
    return rows


def _alternative_chi2(pred: _Predictor, theta: np.ndarray, kind: str, rows: np.ndarray) -> np.ndarray:
    thetas = np.repeat(theta[None], len(rows), axis=0)
    if kind == "valve_max":
        return pred.chi2(thetas, vmax=rows)
    return pred.chi2(thetas, offset=rows)


def _alternative_gains(
    pred: _Predictor, theta: np.ndarray, cost: float
) -> dict[str, tuple[float, int, float]]:
    """Per alternative kind: the largest chi-square drop over the fault held at ``theta`` (cost
    ``cost``), the tank and the value that give it."""
    out: dict[str, tuple[float, int, float]] = {}
    for kind in ALTERNATIVES:
        grid = _VMAX_GRID if kind == "valve_max" else np.concatenate([-_OFFSET_GRID, _OFFSET_GRID])
        rows = np.vstack([_alternative_rows(kind, tank, grid) for tank in range(N_TANKS)])
        costs = _alternative_chi2(pred, theta, kind, rows)
        best = int(np.argmin(costs))
        tank, value = best // len(grid), float(grid[best % len(grid)])
        span = (1.0 - value) if kind == "valve_max" else abs(value)
        local = value + _LOCAL_MOVES * span
        if kind == "valve_max":
            local = np.clip(local, 0.05, 0.99)
        local_costs = _alternative_chi2(pred, theta, kind, _alternative_rows(kind, tank, local))
        if local_costs.min() < costs[best]:
            value, best_cost = float(local[int(np.argmin(local_costs))]), float(local_costs.min())
        else:
            best_cost = float(costs[best])
        out[kind] = (max(cost - best_cost, 0.0), tank, value)
    return out


# --------------------------------------------------------------------------------------------------
# Noise floor
# --------------------------------------------------------------------------------------------------


def _synthetic_buffer(
    buffer: TransitionBuffer, theta: np.ndarray, sigma: float, seed: int
) -> TransitionBuffer:
    """The fitted plant replayed from each episode's first measured state with the recorded valves,
    with seeded sensor noise ``sigma`` (clipped to [0, H]) on every measured level."""
    segs = segments(buffer)
    n = len(buffer)
    lengths = np.array([b - a for a, b in segs])
    starts = np.array([a for a, _ in segs])
    params = BatchParams.repeat(theta_to_params(theta), len(segs))
    true = np.zeros((n + len(segs), N_TANKS))  # states per segment, laid out segment after segment
    supplied = np.zeros(n)
    x = buffer.levels[starts].copy()
    rows_start = starts + np.arange(len(segs))  # offset of each segment's states in `true`
    true[rows_start] = x
    for j in range(int(lengths.max())):
        out = step_batch(x, buffer.valves[np.minimum(starts + j, n - 1)], params)
        x = out.levels
        live = j < lengths
        true[rows_start[live] + j + 1] = x[live]
        supplied[(starts + j)[live]] = out.supplied[live]
    rng = np.random.default_rng(seed)
    measured = np.clip(true + rng.normal(0.0, sigma, true.shape), 0.0, NOMINAL_PARAMS.height)
    levels = np.concatenate([measured[r : r + length] for r, length in zip(rows_start, lengths, strict=True)])
    next_levels = np.concatenate(
        [measured[r + 1 : r + 1 + length] for r, length in zip(rows_start, lengths, strict=True)]
    )
    dones = np.zeros(n)
    dones[starts + lengths - 1] = 1.0
    supplied = np.where(np.isfinite(buffer.supplied), supplied, np.nan)
    return TransitionBuffer(
        levels=levels, valves=buffer.valves, rewards=np.zeros(n), next_levels=next_levels, dones=dones,
        log_probs=np.zeros(n), supplied=supplied,
    )


# --------------------------------------------------------------------------------------------------
# identify
# --------------------------------------------------------------------------------------------------


def _unidentified(screen: _Predictor, theta: np.ndarray, settings: IdentificationSettings) -> np.ndarray:
    """Mask (18,) of the parameters unidentified at ``theta``: on ``screen``'s scans (the others at the
    estimate), the nominal value fits within ``significance`` and so does at least
    ``unidentified_share`` of the parameter's uniform scan grid."""
    values, costs, _, scan_cost = _scan(screen, theta)
    tau = settings.significance
    mask = np.zeros(N_PARAMETERS, dtype=bool)
    for p in range(N_PARAMETERS):
        on_grid = np.isin(values[p], _scan_grid(p))
        consistent = (costs[p][on_grid] - scan_cost) < tau
        nominal_fits = costs[p][values[p] == NOMINAL_THETA[p]][0] - scan_cost < tau
        # the data may fix a component's presence (nominal does not fit) but hardly its magnitude (a
        # stuck valve of the fullest tank drains at the sinks' rate): identified, with a wide posterior
        mask[p] = bool(nominal_fits) and consistent.mean() >= settings.unidentified_share
    return mask


def _diagnosis_agrees(
    diagnosis: Fault, theta: np.ndarray, sigma: np.ndarray, excited: np.ndarray
) -> bool:
    """The diagnosis has the identified structure among excited parameters, and each of its excited
    magnitudes lies within 3 sigma or 20 % of the estimate."""
    diag = fault_to_theta(diagnosis)
    if structure(diag, excited) != structure(theta, excited):
        return False
    for p in np.flatnonzero(excited):
        if diag[p] == NOMINAL_THETA[p] and theta[p] == NOMINAL_THETA[p]:
            continue
        tolerance = max(3.0 * sigma[p], 0.2 * abs(theta[p] - NOMINAL_THETA[p]), 1e-12)
        if abs(diag[p] - theta[p]) > tolerance:
            return False
    return True


def identify(
    buffer: TransitionBuffer,
    diagnosis: Fault | None = None,
    settings: IdentificationSettings | None = None,
    *,
    seed: int = 0,
) -> Identification:
    """Identify the fault family's parameters from ``buffer`` (see the module docstring).

    :param buffer: transitions of the plant under some behaviour (levels as measured)
    :param diagnosis: the fault the diagnosis names, if any (a start of the search and what
        ``diagnosis_agrees`` judges); anything :func:`~simulator.faults.parse_fault` takes
    :param settings: noise level and search knobs (defaults: noise-free sensors)
    :param seed: seeds the noise-floor replay and the posterior samples
    :return: the :class:`Identification`
    :raises ValueError: for an empty buffer
    """
    began = time.perf_counter()
    settings = settings or IdentificationSettings()
    if len(buffer) == 0:
        raise ValueError("cannot identify from an empty buffer")
    if diagnosis is not None:
        diagnosis = parse_fault(diagnosis)
    sigma_noise = settings.sensor_noise
    windows = _windows(buffer, settings.window, settings.stride, sigma_noise)
    pred = _Predictor(windows, sigma_noise, settings.residual_floor)
    screen = _Predictor(
        _windows(buffer, settings.window, max(settings.screen_stride, settings.stride), sigma_noise),
        sigma_noise,
        settings.residual_floor,
    )

    starts = [NOMINAL_THETA.copy()]
    if diagnosis is not None and not diagnosis.is_nominal:
        starts.append(fault_to_theta(diagnosis))
    best_theta, best_score, best_cost = NOMINAL_THETA.copy(), np.inf, np.inf

    def run(start: np.ndarray) -> None:
        nonlocal best_theta, best_score, best_cost
        theta, cost = _greedy(pred, screen, start, settings)
        present = sum(_magnitude(p, theta[p]) != NOMINAL_THETA[p] for p in range(N_PARAMETERS))
        score = cost + settings.significance * present
        if score < best_score:
            best_theta, best_score, best_cost = theta, score, cost

    for start in starts:
        run(start)
    theta, cost = best_theta, best_cost

    # which parameters are unidentified is decided on the screening windows, the posterior's scans use all
    # windows at the final estimate (issue 12; the structure is the same either way on bench_identify's
    # 30 and 46 faults at 2 mm: on leaks-3, removing a spurious valve_stuck[3] at 0.016 costs 162 chi2 on
    # all windows and 261 on the screening ones)
    unidentified_mask = _unidentified(screen, theta, settings)
    if np.any(unidentified_mask & (theta != NOMINAL_THETA)):
        theta = theta.copy()
        theta[unidentified_mask] = NOMINAL_THETA[unidentified_mask]
        active = [p for p in range(N_PARAMETERS) if theta[p] != NOMINAL_THETA[p]]
        theta, cost = _refine(pred, theta, active, settings.refine_iterations)
    excited = ~unidentified_mask
    values, costs, _, scan_cost = _scan(pred, theta)

    rng = np.random.default_rng(seed)
    n_samples = settings.posterior_samples
    samples = np.empty((n_samples, N_PARAMETERS))
    uncertainty = np.empty(N_PARAMETERS)
    for p in range(N_PARAMETERS):
        if unidentified_mask[p]:
            samples[:, p] = rng.uniform(LOWER[p], UPPER[p], n_samples)
            uncertainty[p] = (UPPER[p] - LOWER[p]) / np.sqrt(12.0)
            continue
        samples[:, p], uncertainty[p] = _posterior(
            values[p], costs[p], scan_cost, p, n_samples, rng, settings.significance
        )
        if theta[p] != NOMINAL_THETA[p] and settings.posterior_inflation != 1.0:
            # the conditional scan holds the others fixed and ignores the start-noise bias, so it is too
            # narrow: bench_identify's 90 % intervals held 61 % of the true faulty magnitudes at 2 mm
            off = samples[:, p] != NOMINAL_THETA[p]
            spread = settings.posterior_inflation * (samples[off, p] - theta[p])
            samples[off, p] = np.clip(theta[p] + spread, LOWER[p], UPPER[p])
            uncertainty[p] *= settings.posterior_inflation

    rms_identified = pred.level_rms(theta)
    rms_nominal = pred.level_rms(NOMINAL_THETA)
    rms_diagnosis = None if diagnosis is None else pred.level_rms(fault_to_theta(diagnosis))
    noise_floor = 0.0
    noise_estimate = None
    replay_gains: dict[str, list[float]] = {kind: [] for kind in ALTERNATIVES}
    if sigma_noise > 0:
        # the mean square over a few seeded replays: one replay's own scatter would widen the margin
        floors = []
        for replay in range(settings.floor_replays):
            synthetic = _synthetic_buffer(buffer, theta, sigma_noise, seed * settings.floor_replays + replay)
            synthetic_pred = _Predictor(
                _windows(synthetic, settings.window, settings.stride, sigma_noise), sigma_noise,
                settings.residual_floor,
            )
            floors.append(synthetic_pred.level_rms(theta) ** 2)
            synthetic_cost = float(synthetic_pred.chi2(theta[None])[0])
            for kind, (gain, _, _) in _alternative_gains(synthetic_pred, theta, synthetic_cost).items():
                replay_gains[kind].append(gain)
        noise_floor = float(np.sqrt(np.mean(floors)))
        if noise_floor > 0:
            noise_estimate = sigma_noise * rms_identified / noise_floor
    out_of_family: dict[str, dict[str, Any]] = {}
    if sigma_noise > 0:
        # at zero noise any misfit above explain_atol is already unexplained; the alternatives add nothing
        cost_here = float(pred.chi2(theta[None])[0])
        for kind, (gain, tank, value) in _alternative_gains(pred, theta, cost_here).items():
            replay = max(replay_gains[kind])
            threshold = settings.alternative_factor * replay + settings.significance
            out_of_family[kind] = {
                "tank": tank, "value": value, "gain": gain, "replay_gain": replay,
                "flagged": bool(gain > threshold),
            }
    rms_explained = rms_identified <= noise_floor * (1.0 + settings.explain_margin) + settings.explain_atol
    explained = rms_explained and not any(a["flagged"] for a in out_of_family.values())
    agrees = None if diagnosis is None else _diagnosis_agrees(diagnosis, theta, uncertainty, excited)
    wall = time.perf_counter() - began
    logger.debug(
        "identified %s in %.3f s (%d candidate evaluations); rms %.3g m, floor %.3g m",
        theta_to_fault(theta).key, wall, pred.evaluations, rms_identified, noise_floor,
    )
    return Identification(
        fault=theta_to_fault(theta),
        estimate={name: float(theta[p]) for p, name in enumerate(PARAMETER_NAMES)},
        uncertainty={name: float(uncertainty[p]) for p, name in enumerate(PARAMETER_NAMES)},
        unidentified=tuple(name for p, name in enumerate(PARAMETER_NAMES) if unidentified_mask[p]),
        residuals={
            "identified": rms_identified,
            "nominal": rms_nominal,
            "diagnosis": rms_diagnosis,
            "noise_floor": noise_floor,
        },
        explained=bool(explained),
        diagnosis_agrees=agrees,
        samples=samples,
        diagnosis=diagnosis,
        sensor_noise=sigma_noise,
        noise_estimate=noise_estimate,
        transitions=len(buffer),
        wall_s=wall,
        out_of_family=out_of_family,
    )

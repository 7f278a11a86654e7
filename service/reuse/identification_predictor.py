"""Windows of a transition buffer and the batched multi-step predictor that scores parameters on them.

The buffer is cut into its episodes (a ``done`` or a break in the chain ``next_levels[t] == levels[t+1]``
ends one) and each episode into windows of ``window`` steps. A candidate parameter vector is scored by
simulating every window from its measured start with the recorded valves and comparing the predicted
levels and supply with the measured ones at every step: a leak or a valve's error grows along the window
while the sensor noise does not, which is what makes the fit usable at 2 mm noise (a one-step fit is
not). All candidates x all windows advance in one :func:`~simulator.plant.step_batch` call per window
step.

The chi-square accounts for the noise on each window's measured start (errors in variables): the
residuals of one window and tank share the start's error, so they are whitened by removing a share of
their sum (generalised least squares for covariance ``sigma^2 (I + 1 1^T)``), which leaves ``sigma^2 +
floor^2`` per residual; it divides by the mean number of windows a transition appears in. With noise, a
level read within 3 sigma of empty or full is left out (the sensor clips there). The start's error is
taken to carry through a window unchanged, exact for a tank outside the conduit and an approximation
inside it (which is why longer windows do not help: 40 steps made stuck-valve sizes worse).

:func:`measured` (sensor noise and bias added to a clean buffer) lives here because it cuts the buffer
into the same episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.reuse.buffer import TransitionBuffer
from service.reuse.identification_family import LOWER, UPPER
from simulator.plant import N_TANKS, NOMINAL_PARAMS, BatchParams, step_batch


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
class Windows:
    """The buffer's windows as arrays of (window step, window, tank): M windows of k steps each."""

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


def make_windows(buffer: TransitionBuffer, window: int, stride: int, sigma: float = 0.0) -> Windows:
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
    return Windows(
        buffer.levels[starts].copy(), valves, target, supplied, mask, valid, supply_mask, overlap
    )


def batch_params(thetas: np.ndarray, repeat: int, vmax: np.ndarray | None = None) -> BatchParams:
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


class Predictor:
    """Scores candidate parameter vectors on the buffer's windows (all candidates in one batch)."""

    def __init__(self, windows: Windows, sigma: float, floor: float) -> None:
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
        params = batch_params(thetas, m, vmax)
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

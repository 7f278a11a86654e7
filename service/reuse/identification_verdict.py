"""The explained verdict: whether the fault family explains the data, or something outside it does.

**Noise floor.** The floor is the RMS residual the *fitted* model itself gives on synthetic buffers: the
fitted plant replayed from each episode's first measured state with the recorded valves, plus seeded
sensor noise of the set level (``floor_replays`` replays, mean square). The data is explained when its
RMS level residual (raw, not whitened: whitening would absorb a sensor's offset) is within
``explain_margin`` of that floor (plus ``explain_atol``), and, with sensor noise, no out-of-family
alternative flags it.

**Out-of-family alternatives** (with sensor noise): one extra parameter outside the family, the fault
held at the estimate: a valve's maximum opening (an open valve passing less than nominal: the family never
does that) and a level sensor's constant offset (seen where the level is bounded: an empty tank that
reads full of fuel, and through the conduit's potentials), each per tank over a grid. Its chi-square drop
on the data is compared with the drop the same search gives on the noise-floor replays of the fitted
plant, which carry the same noise (noisy window starts bias the conduit's max(), so even in-family data
gains tens to hundreds of chi-square from either): the data is flagged when the drop exceeds
``alternative_factor`` times the replays' largest plus ``significance`` (a likelihood-ratio test
calibrated by simulation). At zero noise the RMS test alone decides.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.reuse.buffer import TransitionBuffer
from service.reuse.identification_family import theta_to_params
from service.reuse.identification_predictor import Predictor, make_windows, segments
from service.reuse.identification_settings import IdentificationSettings
from simulator.plant import N_TANKS, NOMINAL_PARAMS, BatchParams, step_batch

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


def _alternative_chi2(pred: Predictor, theta: np.ndarray, kind: str, rows: np.ndarray) -> np.ndarray:
    """Chi-square (n,) of the fault ``theta`` with each alternative row (vmax or sensor offsets)."""
    thetas = np.repeat(theta[None], len(rows), axis=0)
    if kind == "valve_max":
        return pred.chi2(thetas, vmax=rows)
    return pred.chi2(thetas, offset=rows)


def alternative_gains(
    pred: Predictor, theta: np.ndarray, cost: float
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


def synthetic_buffer(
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


@dataclass(frozen=True)
class Verdict:
    """What :func:`verdict` decides: the noise floor (m), the noise level the residual implies (None at
    zero noise), the out-of-family alternatives' records by kind, and whether the family explains the
    data."""

    noise_floor: float
    noise_estimate: float | None
    out_of_family: dict[str, dict[str, Any]] = field(default_factory=dict)
    explained: bool = True


def verdict(
    buffer: TransitionBuffer,
    pred: Predictor,
    theta: np.ndarray,
    rms_identified: float,
    settings: IdentificationSettings,
    seed: int,
) -> Verdict:
    """The explained verdict on ``buffer`` (scored by ``pred``) at the estimate ``theta`` whose RMS level
    residual is ``rms_identified``: the noise floor from ``floor_replays`` seeded replays of the fitted
    plant, and with sensor noise the alternatives' gains on the data against their gains on the replays."""
    sigma_noise = settings.sensor_noise
    noise_floor = 0.0
    noise_estimate = None
    replay_gains: dict[str, list[float]] = {kind: [] for kind in ALTERNATIVES}
    if sigma_noise > 0:
        # the mean square over a few seeded replays: one replay's own scatter would widen the margin
        floors = []
        for replay in range(settings.floor_replays):
            synthetic = synthetic_buffer(buffer, theta, sigma_noise, seed * settings.floor_replays + replay)
            synthetic_pred = Predictor(
                make_windows(synthetic, settings.window, settings.stride, sigma_noise), sigma_noise,
                settings.residual_floor,
            )
            floors.append(synthetic_pred.level_rms(theta) ** 2)
            synthetic_cost = float(synthetic_pred.chi2(theta[None])[0])
            for kind, (gain, _, _) in alternative_gains(synthetic_pred, theta, synthetic_cost).items():
                replay_gains[kind].append(gain)
        noise_floor = float(np.sqrt(np.mean(floors)))
        if noise_floor > 0:
            noise_estimate = sigma_noise * rms_identified / noise_floor
    out_of_family: dict[str, dict[str, Any]] = {}
    if sigma_noise > 0:
        # at zero noise any misfit above explain_atol is already unexplained; the alternatives add nothing
        cost_here = float(pred.chi2(theta[None])[0])
        for kind, (gain, tank, value) in alternative_gains(pred, theta, cost_here).items():
            replay = max(replay_gains[kind])
            threshold = settings.alternative_factor * replay + settings.significance
            out_of_family[kind] = {
                "tank": tank, "value": value, "gain": gain, "replay_gain": replay,
                "flagged": bool(gain > threshold),
            }
    rms_explained = rms_identified <= noise_floor * (1.0 + settings.explain_margin) + settings.explain_atol
    explained = rms_explained and not any(a["flagged"] for a in out_of_family.values())
    return Verdict(noise_floor, noise_estimate, out_of_family, bool(explained))

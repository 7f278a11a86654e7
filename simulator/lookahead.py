"""Batched look-ahead of valve patterns: the predictor the model-predictive rule plans with.

The rule (:class:`service.reuse.rules.ModelPredictive`) scores each of the 64 valve patterns from each
state by the discounted reward of holding it for ``hold`` steps and then closing every valve, over
``horizon`` steps: ``64 N`` plants advanced ``horizon`` times per decision, which made MPC most of what
a ranking on the twin, an MPC-flown experiment run and an MPC-flown control step cost.

:meth:`PatternLookahead.returns` computes exactly what :func:`plain_returns`, the plain loop of
:func:`~simulator.plant.step_batch` and :func:`~simulator.reward.compute_reward` (the definition, kept
as the reference), computes: the same floating-point operations in the same order, so the same bits
(tests/simulator/test_lookahead.py), but 2-3x faster (benchmarks/bench_mpc_lookahead.py):

* the levels stay in the batched step's internal layout (feed order, tanks first) over the whole
  horizon instead of being transposed in and out at every step;
* each phase's conductances (the patterns, then all closed) are built once per call, not per step;
* a closed phase with at most one stuck valve per plant has no transfer at all (a single open tank is
  its own source), so the conduit's flows are skipped;
* the reward is :class:`~simulator.reward.FedReward`, the reward module's form for that layout: its
  parameter-only terms (each phase's activity, the normalisers, the spread's maximum) computed once
  per batch, its sums over the six tanks additions of contiguous rows.
"""

from __future__ import annotations

import numpy as np

from simulator.episode import WING_EMPTY_LEVEL, wings_empty
from simulator.plant import (
    _ORDER,
    FEED_ORDER,
    N_TANKS,
    BatchParams,
    _advance_batch,
    _conduit_batch,
    _workspace,
    step_batch,
)
from simulator.reward import FedReward, compute_reward

#: the internal-layout rows of each wing's tanks
_LEFT = tuple(FEED_ORDER.index(tank) for tank in (0, 1, 2))
_RIGHT = tuple(FEED_ORDER.index(tank) for tank in (3, 4, 5))


def plain_returns(levels: np.ndarray, patterns: np.ndarray, params: BatchParams, horizon: int, hold: int,
                  gamma: float) -> np.ndarray:
    """The reference :meth:`PatternLookahead.returns` must equal: each row (levels (N, 6), patterns
    (N, 6), one plant each) holds its pattern ``hold`` steps, then closes every valve, for ``horizon``
    steps of :func:`step_batch`, summing :func:`compute_reward` discounted by ``gamma`` until a wing
    empties."""
    x = np.asarray(levels, dtype=np.float64)
    patterns = np.asarray(patterns, dtype=np.float64)
    closed = np.zeros_like(patterns)
    alive = np.ones(x.shape[0], dtype=bool)
    total = np.zeros(x.shape[0])
    for k in range(horizon):
        valves = patterns if k < hold else closed
        result = step_batch(x, valves, params)
        reward, _ = compute_reward(result.levels, valves, result.supplied, params)
        total += np.where(alive, reward, 0.0) * gamma**k
        x = np.asarray(result.levels)
        alive &= ~wings_empty(x)
    return total


class PatternLookahead:
    """The constants of one look-ahead batch: ``params`` holds one plant per row of the batch (a state
    and a pattern each, ``(N * P, 6)`` for N states and P patterns, state-major) and ``patterns`` the
    valves of each row (``(N * P, 6)``); built once per batch size, reused by every decision."""

    def __init__(self, params: BatchParams, patterns: np.ndarray) -> None:
        patterns = np.asarray(patterns, dtype=np.float64)
        if patterns.shape != (params.n, N_TANKS):
            raise ValueError(f"patterns must have shape ({params.n}, {N_TANKS}), got {patterns.shape}")
        self.params = params
        self.patterns = patterns
        self.kernel = k = params.kernel
        ws = _workspace(k)
        self.open_conductance, self.open_offset = _conduit_batch(
            np.ascontiguousarray(patterns.T[_ORDER] > 0.5), k, np.empty((N_TANKS, k.n)),
            np.empty((N_TANKS, k.n)), ws,
        )
        closed = np.zeros((N_TANKS, k.n), dtype=bool)
        self.closed_conductance, self.closed_offset = _conduit_batch(
            closed, k, np.empty((N_TANKS, k.n)), np.empty((N_TANKS, k.n)), ws,
        )
        # with all valves closed only stuck valves are open; one open tank is its own source and its
        # conduit's level, so fuel moves only where two or more are open
        self.closed_transfer = bool(np.any(np.count_nonzero(self.closed_conductance > 0.0, axis=0) > 1))
        self.reward = FedReward(params)
        self.activity_open = self.reward.activity(patterns)
        self.activity_closed = self.reward.activity(np.zeros_like(patterns))

    def returns(self, levels: np.ndarray, horizon: int, hold: int, gamma: float) -> np.ndarray:
        """Discounted reward (N * P,) of each row: its pattern held ``hold`` steps, then all valves
        closed, over ``horizon`` steps from ``levels`` (N * P, 6, tank order); no reward after a step that
        leaves a wing's summed level below the empty level (simulator/episode.py)."""
        k = self.kernel
        ws = _workspace(k)
        x = np.ascontiguousarray(np.asarray(levels, dtype=np.float64).T[_ORDER])
        alive = np.ones(k.n, dtype=bool)
        total = np.zeros(k.n)
        for step in range(horizon):
            held = step < hold
            after, supplied, _ = _advance_batch(
                x,
                self.open_conductance if held else self.closed_conductance,
                self.open_offset if held else self.closed_offset,
                k, ws, transfer=held or self.closed_transfer,
            )
            reward = self.reward(after, self.activity_open if held else self.activity_closed, supplied)
            total += np.where(alive, reward, 0.0) * gamma**step
            np.copyto(x, after)
            left = x[_LEFT[0]] + x[_LEFT[1]] + x[_LEFT[2]]
            right = x[_RIGHT[0]] + x[_RIGHT[1]] + x[_RIGHT[2]]
            alive &= ~((left < WING_EMPTY_LEVEL) | (right < WING_EMPTY_LEVEL))
        return total


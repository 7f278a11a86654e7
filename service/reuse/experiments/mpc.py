"""Model-predictive reference controller: knows the true fault, searches the 64 valve patterns.

Receding horizon on the batched plant: at every control step each of the 2^6 = 64 valve patterns is
held for ``horizon`` steps from the measured levels on a copy of the plant with the true (faulty)
parameters, the predicted rewards (equation 4, :mod:`simulator.reward`) are summed, and the first
step of the best pattern is applied. A predicted episode end (a wing below 0.01 m) stops the sum for
that pattern. This is the practical upper bound the report normalises against: no learned controller
knows the fault this exactly. It is not an optimum: holding a pattern is a restriction, and the
horizon is short.
"""

from __future__ import annotations

import itertools

import numpy as np

from simulator.plant import LEFT_TANKS, RIGHT_TANKS, BatchParams, PlantParams, step_batch
from simulator.reward import compute_reward

#: All 64 valve patterns, row k is the binary expansion of k (valve 0 first).
VALVE_PATTERNS = np.array(list(itertools.product((0, 1), repeat=6)), dtype=np.float64)[:, ::-1].copy()
#: A wing whose summed level falls below this can no longer feed its engine (plant.md, Episodes).
WING_EMPTY_LEVEL = 0.01
DEFAULT_HORIZON = 5


class MpcController:
    """Receding-horizon search over the 64 valve patterns with the true plant parameters."""

    def __init__(self, params: PlantParams, horizon: int = DEFAULT_HORIZON) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.params = params
        self.horizon = horizon
        self._batch = BatchParams.repeat(params, len(VALVE_PATTERNS))

    def predicted_returns(self, levels: np.ndarray) -> np.ndarray:
        """Predicted reward sum of holding each pattern for the horizon, shape (64,)."""
        x = np.tile(np.asarray(levels, dtype=np.float64).reshape(1, 6), (len(VALVE_PATTERNS), 1))
        alive = np.ones(len(VALVE_PATTERNS), dtype=bool)
        total = np.zeros(len(VALVE_PATTERNS))
        for _ in range(self.horizon):
            result = step_batch(x, VALVE_PATTERNS, self._batch)
            reward, _ = compute_reward(result.levels, VALVE_PATTERNS, result.supplied, self._batch)
            total += np.where(alive, reward, 0.0)
            x = np.asarray(result.levels)
            wing_empty = (x[:, list(LEFT_TANKS)].sum(axis=1) < WING_EMPTY_LEVEL) | (
                x[:, list(RIGHT_TANKS)].sum(axis=1) < WING_EMPTY_LEVEL
            )
            alive &= ~wing_empty
        return total

    def act(self, levels: np.ndarray) -> np.ndarray:
        """The first step of the best pattern (ties: the lowest pattern index, i.e. fewer valves open)."""
        return VALVE_PATTERNS[int(np.argmax(self.predicted_returns(levels)))].astype(np.int8)

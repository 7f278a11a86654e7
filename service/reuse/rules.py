"""Rule baselines a control engineer tries first, and a model-predictive reference.

Every rule maps a batch of levels ``(N, 6)`` to valve commands ``(N, 6)`` (0/1 int8), so that
:func:`service.rl.training.evaluate` runs rules and learned policies the same way.

- ``closed``: all valves closed, always (no transfer; the pumps' fixed schedule does everything).
- ``random``: each valve open with probability 1/2, independently per step (a seeded generator).
- ``mpc``: receding-horizon search over the 64 valve patterns with the *true* plant parameters of the
  fault: each pattern is applied for ``hold`` steps and then all valves are closed until ``horizon``
  steps, rewards summed with discount ``gamma`` (zero once a wing runs dry); the best pattern's first
  step is applied. All N states x 64 patterns advance in one :func:`simulator.plant.step_batch` call per
  horizon step. It knows the fault, so it is the practical upper bound of any controller, not a
  competitor. Ties go to the pattern with fewer valves open.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from service.rl.ppo import GAMMA
from simulator.plant import VALVE_PATTERNS


class ValveRule(Protocol):
    """A non-learning controller."""

    name: str

    def act(self, levels: np.ndarray) -> np.ndarray:
        """Valve commands (N, 6) for levels (N, 6)."""
        ...


class ClosedValves:
    """All six valves closed at every step."""

    name = "closed"

    def act(self, levels: np.ndarray) -> np.ndarray:
        return np.zeros(np.asarray(levels).reshape(-1, 6).shape, dtype=np.int8)


class RandomValves:
    """Each valve open with probability ``p_open``, independently per valve and step (seeded)."""

    name = "random"

    def __init__(self, seed: int = 0, p_open: float = 0.5) -> None:
        if not 0.0 <= p_open <= 1.0:
            raise ValueError(f"p_open must lie in [0, 1], got {p_open}")
        self.p_open = p_open
        self._rng = np.random.default_rng(seed)

    def act(self, levels: np.ndarray) -> np.ndarray:
        shape = np.asarray(levels).reshape(-1, 6).shape
        return (self._rng.random(shape) < self.p_open).astype(np.int8)


# Patterns sorted by the number of open valves, so argmax's first-index tie-break prefers fewer open.
_ORDER = np.argsort(VALVE_PATTERNS.sum(axis=1), kind="stable")
_PATTERNS = VALVE_PATTERNS[_ORDER]


class ModelPredictive:
    """Receding-horizon search over the 64 valve patterns with the fault's true parameters.

    ``plants`` gives one fault per row of the levels instead (N plants with different faults planned in
    one batched call, as the experiments' rule runs do); ``act`` then takes exactly N rows.
    """

    name = "mpc"

    def __init__(self, fault: Any = None, horizon: int = 10, hold: int = 1, gamma: float = GAMMA, *,
                 plants: Sequence[Any] | None = None) -> None:
        from simulator.faults import parse_fault
        from simulator.plant import NOMINAL_PARAMS

        if horizon < 1 or not 1 <= hold <= horizon:
            raise ValueError(f"need horizon >= 1 and 1 <= hold <= horizon, got {horizon}, {hold}")
        self.params = parse_fault(fault).apply() if fault is not None else NOMINAL_PARAMS
        self.plant_params = None if plants is None else [parse_fault(f).apply() for f in plants]
        self.horizon = horizon
        self.hold = hold
        self.gamma = gamma
        self._lookaheads: dict[int, Any] = {}

    @classmethod
    def from_params(
        cls, params: Any, horizon: int = 10, hold: int = 1, gamma: float = GAMMA
    ) -> ModelPredictive:
        """An MPC planning with ``params`` (a :class:`~simulator.plant.PlantParams`) rather than a fault."""
        mpc = cls(horizon=horizon, hold=hold, gamma=gamma)
        mpc.params = params
        return mpc

    def _lookahead(self, n: int) -> Any:
        """The look-ahead of the 64 patterns from n states (built once per n)."""
        from simulator.lookahead import PatternLookahead
        from simulator.plant import BatchParams

        if n not in self._lookaheads:
            if self.plant_params is None:
                params = BatchParams.repeat(self.params, n * len(_PATTERNS))
            elif n != len(self.plant_params):
                raise ValueError(f"this MPC plans for {len(self.plant_params)} plants, got {n} rows")
            else:
                params = BatchParams.stack(
                    [params for params in self.plant_params for _ in range(len(_PATTERNS))]
                )
            self._lookaheads[n] = PatternLookahead(params, np.tile(_PATTERNS, (n, 1)))
        return self._lookaheads[n]

    def predicted_returns(self, levels: np.ndarray) -> np.ndarray:
        """Discounted predicted reward of each pattern from each state, (N, 64) in sorted pattern order
        (simulator/lookahead.py: the plant and the reward stepped ``horizon`` times, each pattern held
        ``hold`` steps and then all valves closed)."""
        x = np.repeat(np.asarray(levels, dtype=np.float64).reshape(-1, 6), len(_PATTERNS), axis=0)
        n = x.shape[0] // len(_PATTERNS)
        total = self._lookahead(n).returns(x, self.horizon, self.hold, self.gamma)
        return total.reshape(n, len(_PATTERNS))

    def act(self, levels: np.ndarray) -> np.ndarray:
        best = np.argmax(self.predicted_returns(levels), axis=1)
        return _PATTERNS[best].astype(np.int8)


RULES = ("closed", "random", "mpc")


def make_rule(name: str, fault: Any = None, seed: int = 0) -> ValveRule:
    """The rule called ``name`` (``closed``, ``random``, ``mpc``) for ``fault``."""
    if name == "closed":
        return ClosedValves()
    if name == "random":
        return RandomValves(seed=seed)
    if name == "mpc":
        return ModelPredictive(fault)
    raise ValueError(f"unknown rule {name!r}; known rules: {', '.join(RULES)}")

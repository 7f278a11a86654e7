"""Episode rules shared by the single and the batched environments (spec/plant.md, "Episodes")."""

from __future__ import annotations

import numpy as np

from simulator.plant import N_TANKS

#: Truncation: total capacity / total demand = 6 m^3 / 0.02 m^3/s = 300 steps.
MAX_EPISODE_STEPS = 300
#: Termination: a wing whose summed level drops below this can no longer feed its engine (m).
WING_EMPTY_LEVEL = 0.01
#: Reset levels are H * (1 - RESET_SPREAD * U), U uniform in [0, 1).
RESET_SPREAD = 0.2


def random_levels(rng: np.random.Generator, height: np.ndarray) -> np.ndarray:
    """Initial levels drawn from ``rng``: ``H_i * (1 - 0.2 * U_i)``, U_i uniform in [0, 1)."""
    return height * (1.0 - RESET_SPREAD * rng.random(N_TANKS))


def checked_levels(levels: object, height: np.ndarray) -> np.ndarray:
    """Explicit initial levels (reset option ``levels``): six finite numbers within [0, H].

    :raises ValueError: naming the option and the accepted values
    """
    try:
        array = np.array(levels, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"reset option 'levels' must be {N_TANKS} numbers in [0, H], got {levels!r}"
        ) from None
    if array.shape != (N_TANKS,) or not np.all(np.isfinite(array)):
        raise ValueError(f"reset option 'levels' must be {N_TANKS} finite numbers, got {levels!r}")
    if np.any(array < 0.0) or np.any(array > height):
        raise ValueError(
            f"reset option 'levels' must lie within [0, H] = [0, {height.tolist()}], got {array.tolist()}"
        )
    return array


def wings_empty(levels: np.ndarray) -> np.ndarray:
    """True where either wing's summed level is below :data:`WING_EMPTY_LEVEL`; levels (..., 6)."""
    left = levels[..., 0] + levels[..., 1] + levels[..., 2]
    right = levels[..., 3] + levels[..., 4] + levels[..., 5]
    return (left < WING_EMPTY_LEVEL) | (right < WING_EMPTY_LEVEL)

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


#: The sensor-noise generator is spawned from the plant's seeded generator under this key, so that noise
#: draws never consume the reset draws (a noise of 0 draws nothing and leaves every trajectory unchanged).
NOISE_STREAM_KEY = 0x5E4501


def noise_generator(rng: np.random.Generator) -> np.random.Generator:
    """The level sensors' own generator, derived from (not drawn from) the plant's seeded ``rng``.

    The same seed gives the same noise in :class:`~simulator.env.FuelTanksEnv` and in a plant of a
    :class:`~simulator.vector.PlantBatch`; ``rng``'s state is left untouched.
    """
    seed_seq = rng.bit_generator.seed_seq
    if not isinstance(seed_seq, np.random.SeedSequence):  # a generator built without a SeedSequence
        raise TypeError("the plant's generator has no SeedSequence to derive the sensor noise from")
    child = np.random.SeedSequence(
        seed_seq.entropy, spawn_key=(*seed_seq.spawn_key, NOISE_STREAM_KEY), pool_size=seed_seq.pool_size
    )
    return np.random.Generator(np.random.PCG64(child))


def checked_noise(value: object) -> float:
    """The reset option / scenario field ``sensor_noise``: a finite standard deviation >= 0 (m).

    :raises ValueError: naming the option and the accepted values
    """
    try:
        sigma = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"sensor_noise must be a number >= 0 (m), got {value!r}") from None
    if isinstance(value, bool) or not np.isfinite(sigma) or sigma < 0.0:
        raise ValueError(f"sensor_noise must be a finite number >= 0 (m), got {value!r}")
    return sigma


def measure(levels: np.ndarray, sigma: float, rng: np.random.Generator, height: np.ndarray) -> np.ndarray:
    """What the level sensors read: ``levels + sigma * z`` clipped to ``[0, H]``, z six standard normal
    draws of ``rng`` (the batched plants draw the same stream in blocks and compute the same way).

    With ``sigma == 0`` this is a copy of ``levels`` and nothing is drawn from ``rng``.
    """
    if sigma == 0.0:
        return np.array(levels, dtype=np.float64)
    noisy = np.asarray(levels, dtype=np.float64) + sigma * rng.standard_normal(N_TANKS)
    return np.clip(noisy, 0.0, height)

"""Batched environments: many plants per numpy call, for training and experiments.

:class:`PlantBatch` holds N plants (levels, per-plant fault parameters, step counters, one seeded random
generator per plant) and steps them all with :func:`simulator.plant.step_batch`, resetting the plants
whose episode ended on the same call. Two faces share it:

* :class:`service.rl.vecenv.FuelTanksVecEnv`, a Stable-Baselines3 ``VecEnv`` (it lives in the service
  because the simulator never imports Stable-Baselines3 or torch);
* :class:`FuelTanksVectorEnv` (from :func:`make_vector_env`), a Gymnasium ``VectorEnv`` in the
  ``SAME_STEP`` autoreset mode (``infos["final_obs"]`` and ``infos["_final_obs"]``).

Plant i seeded with s + i follows exactly the episodes of ``FuelTanksEnv`` reset with seed s + i and
then without seeds, under the same actions (tested), so results carry over between the two forms.
``faults`` is None (nominal), one fault spec for every plant, or a list with one spec per plant (a
single fault with several components is then given as ``{"components": [...]}``, a JSON string or a
:class:`~simulator.faults.Fault`).

Sensor noise (``sensor_noise``, the level sensors' standard deviation in m; 0 by default) works as in
``FuelTanksEnv``: the observations are the readings (true level + N(0, sigma^2), clipped to [0, H], from a
per-plant generator derived from the plant's seed), the plant integrates and rewards the true levels, and
the step's true levels come along (``true_levels``). A reset option ``sensor_noise`` lasts one episode.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode

from simulator.episode import (
    MAX_EPISODE_STEPS,
    checked_levels,
    checked_noise,
    noise_generator,
    random_levels,
    wings_empty,
)
from simulator.faults import Fault, parse_fault
from simulator.plant import N_TANKS, BatchParams, PlantParams, step_batch
from simulator.reward import compute_reward

__all__ = ["PlantBatch", "FuelTanksVectorEnv", "make_vector_env", "observation_space", "resolve_faults"]

#: Sensor readings whose noise a plant draws from its generator at once.
NOISE_BLOCK = 64

#: What a plant's reset accepts (as ``FuelTanksEnv.reset``'s options).
RESET_OPTIONS = ("levels", "fault", "sensor_noise")


def _check_option_names(option: dict[str, Any]) -> None:
    unknown = set(option) - set(RESET_OPTIONS)
    if unknown:
        raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: {', '.join(RESET_OPTIONS)}")


def resolve_faults(faults: object, n: int) -> list[Fault]:
    """One :class:`Fault` per plant from ``None``, one spec, or a list of ``n`` specs."""
    if isinstance(faults, list):
        if len(faults) != n:
            raise ValueError(f"faults: a list must hold one fault per plant ({n}), got {len(faults)}")
        return [parse_fault(spec) for spec in faults]
    fault = parse_fault(faults)
    return [fault] * n


class PlantBatch:
    """N plants with episodes: the state and rules both vector environments share.

    :param n: number of plants
    :param faults: None, one spec, or a list of n specs (each plant's own fault between resets)
    :param max_episode_steps: truncation horizon
    :param sensor_noise: standard deviation of the level sensors (m) of every plant, between resets

    ``levels`` holds the true levels, ``measured`` what the sensors read (equal when the noise is 0).
    """

    def __init__(
        self,
        n: int,
        faults: object = None,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        sensor_noise: float = 0.0,
    ) -> None:
        if n < 1:
            raise ValueError(f"the number of plants must be >= 1, got {n}")
        self.n = int(n)
        self.max_episode_steps = int(max_episode_steps)
        self.default_faults: list[Fault] = resolve_faults(faults, self.n)
        self.faults: list[Fault] = list(self.default_faults)
        unique: dict[str, int] = {}
        params: list[PlantParams] = []
        rows = np.empty(self.n, dtype=np.intp)
        for i, fault in enumerate(self.default_faults):
            if fault.key not in unique:
                unique[fault.key] = len(params)
                params.append(fault.apply())
            rows[i] = unique[fault.key]
        self.params: BatchParams = BatchParams.stack(params).take(rows)
        self.levels = np.repeat(self.params.height[:1], self.n, axis=0)
        self.measured = self.levels.copy()
        self.default_sensor_noise = checked_noise(sensor_noise)
        self.sensor_noise = np.full(self.n, self.default_sensor_noise)
        self._noise_rngs: list[np.random.Generator | None] = [None] * self.n
        # standard normal draws of each plant's noise generator, taken NOISE_BLOCK readings at a time
        self._noise_draws = np.zeros((self.n, NOISE_BLOCK, N_TANKS))
        self._noise_next = np.full(self.n, NOISE_BLOCK, dtype=np.intp)  # NOISE_BLOCK: block used up
        self.elapsed = np.zeros(self.n, dtype=np.int64)
        self.valves = np.zeros((self.n, N_TANKS), dtype=np.int8)
        self._overridden = np.zeros(self.n, dtype=bool)  # fault differs from the default this episode
        self._rngs: list[np.random.Generator | None] = [None] * self.n

    def set_fault(self, row: int, fault: Fault) -> None:
        """Plant ``row`` runs with ``fault`` from now on (until its next reset)."""
        self.faults[row] = fault
        self.params.set_row(row, fault.apply())
        self._overridden[row] = fault.key != self.default_faults[row].key

    def seed(self, row: int, seed: int | None) -> None:
        """A fresh generator for plant ``row`` (as ``gymnasium.Env.reset(seed=seed)`` makes one)."""
        self._rngs[row] = seeding.np_random(seed)[0]
        self._noise_rngs[row] = None  # derived again from the new seed when first needed
        self._noise_next[row] = NOISE_BLOCK

    def _noise(self, rows: np.ndarray) -> np.ndarray:
        """The next standard normal draws ``(len(rows), 6)`` of the given plants' noise generators.

        Each generator's stream is consumed in order, a block of readings at a time, so plant i reads
        exactly what ``FuelTanksEnv`` with the same seed reads (:func:`simulator.episode.measure`).
        """
        for row in rows[self._noise_next[rows] >= NOISE_BLOCK].tolist():
            rng = self._noise_rngs[row]
            if rng is None:
                base = self._rngs[row]
                if base is None:
                    base = self._rngs[row] = seeding.np_random(None)[0]
                rng = self._noise_rngs[row] = noise_generator(base)
            self._noise_draws[row] = rng.standard_normal((NOISE_BLOCK, N_TANKS))
            self._noise_next[row] = 0
        draws = self._noise_draws[rows, self._noise_next[rows]]
        self._noise_next[rows] += 1
        return draws

    def _measure(self, row: int, levels: np.ndarray) -> np.ndarray:
        """Plant ``row``'s sensor reading of ``levels``."""
        sigma = float(self.sensor_noise[row])
        if sigma == 0.0:
            return np.array(levels, dtype=np.float64)
        noisy = np.asarray(levels, dtype=np.float64) + sigma * self._noise(np.array([row]))[0]
        return np.clip(noisy, 0.0, self.params.height[row])

    def reset_rows(self, rows: Iterable[int], options: Sequence[dict[str, Any] | None] | None = None) -> None:
        """Start a new episode for the given plants; ``options[k]`` as for ``FuelTanksEnv.reset``."""
        for k, row in enumerate(rows):
            option = (options[k] if options is not None else None) or {}
            _check_option_names(option)
            if option.get("fault") is not None:
                self.set_fault(row, parse_fault(option["fault"]))
            elif self._overridden[row]:
                self.set_fault(row, self.default_faults[row])
            rng = self._rngs[row]
            if rng is None:
                rng = self._rngs[row] = seeding.np_random(None)[0]
            height = self.params.height[row]
            if option.get("levels") is not None:
                self.levels[row] = checked_levels(option["levels"], height)
            else:
                self.levels[row] = random_levels(rng, height)
            noise = option.get("sensor_noise")
            self.sensor_noise[row] = checked_noise(noise) if noise is not None else self.default_sensor_noise
            if self.sensor_noise[row] > 0.0 and self.measured is self.levels:
                self.measured = self.levels.copy()
            self.measured[row] = self._measure(row, self.levels[row])
            self.elapsed[row] = 0
            self.valves[row] = 0

    def step(self, valves: np.ndarray) -> dict[str, Any]:
        """One control step of every plant, with autoreset of the finished ones.

        :return: dict with ``obs`` (sensor readings after autoreset), ``reward``, ``terminated``,
            ``truncated``, ``components`` (dict of arrays), ``supplied``, ``leaked``, ``true_levels`` (the
            step's true post-step levels, before autoreset), ``done_rows`` (indices) and ``final_levels``
            (their last readings, ``(len(done_rows), 6)``)
        """
        valves = np.asarray(valves)
        if valves.shape != (self.n, N_TANKS):
            raise ValueError(f"actions must have shape ({self.n}, {N_TANKS}), got {valves.shape}")
        result = step_batch(self.levels, valves, self.params)
        after = np.asarray(result.levels)
        reward, components = compute_reward(after, valves, result.supplied, self.params)
        self.levels = after
        true_levels = after.copy()
        noisy = np.flatnonzero(self.sensor_noise > 0.0)
        if noisy.size:
            self.measured = after.copy()
            readings = after[noisy] + self.sensor_noise[noisy, None] * self._noise(noisy)
            self.measured[noisy] = np.clip(readings, 0.0, self.params.height[noisy])
        else:
            self.measured = after  # the readings are the levels (reset_rows separates them before noise)
        self.valves[:] = valves > 0.5
        self.elapsed += 1
        terminated = wings_empty(self.levels)
        truncated = self.elapsed >= self.max_episode_steps
        done_rows = np.flatnonzero(terminated | truncated)
        final_levels = self.measured[done_rows].copy()
        if done_rows.size:
            self.reset_rows(done_rows.tolist())
        return {
            "obs": self.measured.copy(),
            "reward": reward,
            "terminated": terminated,
            "truncated": truncated,
            "components": components,
            "supplied": result.supplied,
            "leaked": result.leaked,
            "true_levels": true_levels,
            "done_rows": done_rows,
            "final_levels": final_levels,
        }

    def image(self, row: int) -> np.ndarray:
        """An RGB picture of plant ``row`` (see :mod:`simulator.render`)."""
        from simulator.render import draw_plant

        return draw_plant(
            self.levels[row], self.valves[row], self.params.row(row), fault=self.faults[row],
            step=int(self.elapsed[row]),
        )


def observation_space(batch: PlantBatch) -> spaces.Box:
    """The observation space of one plant of ``batch`` (levels in [0, H], float64)."""
    return spaces.Box(0.0, batch.params.height[0].copy(), shape=(N_TANKS,), dtype=np.float64)


class FuelTanksVectorEnv(gym.vector.VectorEnv):
    """A Gymnasium ``VectorEnv`` of N plants (autoreset mode ``SAME_STEP``).

    ``reset(seed=s)`` seeds plant i with s + i (or ``seed[i]`` from a list); ``options`` may hold
    ``levels`` ((6,) for all or (N, 6)), ``fault`` (one spec for all, or a list of N) and
    ``sensor_noise`` (one number for all, or a list of N).
    ``step`` returns infos ``components`` (dict of (N,) arrays), ``supplied``, ``leaked``, ``true_levels``
    ((N, 6), before autoreset) and, for plants whose episode ended, ``final_obs`` (object array) with the
    mask ``_final_obs``.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        faults: object = None,
        render_mode: str | None = None,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        seed: int | None = None,
        sensor_noise: float = 0.0,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.batch = PlantBatch(num_envs, faults, max_episode_steps, sensor_noise)
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.single_observation_space = observation_space(self.batch)
        self.single_action_space = spaces.MultiBinary(N_TANKS)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._pending_seed = seed

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and self._pending_seed is not None:
            seed = self._pending_seed
        self._pending_seed = None
        n = self.num_envs
        if seed is not None:
            seeds = [seed + i for i in range(n)] if isinstance(seed, int) else list(seed)
            if len(seeds) != n:
                raise ValueError(f"seed: a list must hold {n} seeds, got {len(seeds)}")
            for row, row_seed in enumerate(seeds):
                self.batch.seed(row, row_seed)
        per_row: list[dict[str, Any] | None] = [None] * n
        if options:
            _check_option_names(options)
            faults = resolve_faults(options["fault"], n) if options.get("fault") is not None else [None] * n
            levels = options.get("levels")
            if levels is not None:
                array = np.asarray(levels, dtype=np.float64)
                levels_rows = [array] * n if array.ndim == 1 else list(array)
                if len(levels_rows) != n:
                    raise ValueError(f"reset option 'levels' must be (6,) or ({n}, 6), got {array.shape}")
            else:
                levels_rows = [None] * n
            noise = options.get("sensor_noise")
            if isinstance(noise, list | tuple | np.ndarray):
                noise_rows = list(noise)
                if len(noise_rows) != n:
                    raise ValueError(f"reset option 'sensor_noise': a list must hold {n} values")
            else:
                noise_rows = [noise] * n
            per_row = [
                {"fault": faults[i], "levels": levels_rows[i], "sensor_noise": noise_rows[i]}
                for i in range(n)
            ]
        self.batch.reset_rows(range(n), per_row)
        names = np.array([f.name for f in self.batch.faults], dtype=object)
        return self.batch.measured.copy(), {"fault": names, "true_levels": self.batch.levels.copy()}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        out = self.batch.step(np.asarray(actions).reshape(self.num_envs, N_TANKS))
        infos: dict[str, Any] = {
            "components": out["components"],
            "supplied": out["supplied"],
            "leaked": out["leaked"],
            "true_levels": out["true_levels"],
        }
        if out["done_rows"].size:
            final_obs = np.full(self.num_envs, None, dtype=object)
            mask = np.zeros(self.num_envs, dtype=bool)
            for k, row in enumerate(out["done_rows"].tolist()):
                final_obs[row] = out["final_levels"][k]
                mask[row] = True
            infos["final_obs"] = final_obs
            infos["_final_obs"] = mask
        return out["obs"], out["reward"], out["terminated"], out["truncated"], infos

    def inject_fault(self, spec: object, indices: Sequence[int] | None = None) -> Fault:
        """An abrupt fault in the given plants (all by default), keeping their levels."""
        fault = parse_fault(spec)
        for i in range(self.num_envs) if indices is None else indices:
            self.batch.set_fault(int(i), fault)
        return fault

    def render(self) -> tuple[Any, ...] | None:
        if self.render_mode != "rgb_array":
            return None
        return tuple(self.batch.image(i) for i in range(self.num_envs))


def make_vector_env(
    num_envs: int,
    faults: object = None,
    seed: int | None = None,
    render_mode: str | None = None,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    sensor_noise: float = 0.0,
    **kwargs: Any,
) -> FuelTanksVectorEnv:
    """A Gymnasium ``VectorEnv`` of ``num_envs`` plants (also ``gymnasium.make_vec("FuelTanks-v0", n)``).

    ``fault=`` (the single-env keyword) is accepted as an alias of ``faults``.
    """
    if "fault" in kwargs:
        faults = kwargs.pop("fault")
    if kwargs:
        raise TypeError(f"unexpected arguments {sorted(kwargs)}")
    return FuelTanksVectorEnv(num_envs, faults, render_mode, max_episode_steps, seed, sensor_noise)

"""The Stable-Baselines3 ``VecEnv`` of the fuel plant: N plants of one :class:`~simulator.vector.PlantBatch`.

Autoreset as SB3 expects: the returned observation of a finished plant is its new episode's first one;
the last one is in ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` tells a
time-out. Plant i seeded s + i follows exactly ``FuelTanksEnv`` reset with seed s + i (tested). It lives
here, not in simulator/, because the simulator and the simulator process never import torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from simulator.episode import MAX_EPISODE_STEPS
from simulator.faults import Fault, parse_fault
from simulator.plant import N_TANKS
from simulator.reward import COMPONENTS
from simulator.vector import PlantBatch, observation_space

__all__ = ["FuelTanksVecEnv"]


class FuelTanksVecEnv(VecEnv):
    """A Stable-Baselines3 ``VecEnv`` of N plants backed by one :class:`PlantBatch`.

    :param n_envs: number of plants
    :param faults: None, one fault spec, or a list of one spec per plant
    :param seed: plant i's first reset uses seed + i (like ``VecEnv.seed``); None draws fresh entropy
    :param render_mode: None or ``"rgb_array"``
    :param max_episode_steps: truncation horizon (300)
    :param step_infos: put ``components``, ``supplied``, ``leaked``, ``fault`` and ``true_levels`` in
        every step's info dict (as ``FuelTanksEnv`` does); turn off for large batches, where building N
        dicts per step costs more than the plant itself. ``last_components`` always holds the batch arrays.
    :param sensor_noise: standard deviation of the level sensors (m); ``set_options`` may hold
        ``sensor_noise`` too (one reset)
    """

    def __init__(
        self,
        n_envs: int,
        faults: object = None,
        seed: int | None = None,
        render_mode: str | None = None,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        step_infos: bool = True,
        sensor_noise: float = 0.0,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.batch = PlantBatch(n_envs, faults, max_episode_steps, sensor_noise)
        self._render_mode = render_mode
        self.step_infos = step_infos
        self.last_components: dict[str, np.ndarray] = {}
        self._actions: np.ndarray | None = None
        super().__init__(n_envs, observation_space(self.batch), spaces.MultiBinary(N_TANKS))
        if seed is not None:
            self.seed(seed)

    # -- VecEnv API -------------------------------------------------------------------------------

    def reset(self) -> np.ndarray:
        """Reset every plant (seeds from :meth:`seed`, options from :meth:`set_options`, used once)."""
        batch = self.batch
        for row, seed in enumerate(self._seeds):
            if seed is not None:
                batch.seed(row, seed)
        batch.reset_rows(range(self.num_envs), self._options)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{"fault": fault.name} for fault in batch.faults]
        return batch.measured.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called before step_async()")
        out = self.batch.step(self._actions.reshape(self.num_envs, N_TANKS))
        self._actions = None
        self.last_components = out["components"]
        terminated, truncated = out["terminated"], out["truncated"]
        time_limit = (truncated & ~terminated).tolist()
        if self.step_infos:
            columns = [out["components"][name].tolist() for name in COMPONENTS]
            supplied = out["supplied"].tolist()
            leaked = out["leaked"].tolist()
            true_levels = out["true_levels"]
            infos: list[dict[str, Any]] = [
                {
                    "components": dict(zip(COMPONENTS, values, strict=True)),
                    "supplied": supplied[i],
                    "leaked": leaked[i],
                    "fault": self.batch.faults[i].name,
                    "true_levels": true_levels[i],
                    "TimeLimit.truncated": time_limit[i],
                }
                for i, values in enumerate(zip(*columns, strict=True))
            ]
        else:
            infos = [{"TimeLimit.truncated": flag} for flag in time_limit]
        for k, row in enumerate(out["done_rows"].tolist()):
            infos[row]["terminal_observation"] = out["final_levels"][k]
            self.reset_infos[row] = {"fault": self.batch.faults[row].name}
        dones = terminated | truncated
        return out["obs"], out["reward"], dones, infos

    def close(self) -> None:
        """Nothing to release (no subprocesses)."""

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        return list(self._get_indices(indices))

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Per-plant ``render_mode``, ``fault``, ``default_fault``, ``levels``, ``params``, ``elapsed_steps``,
        ``max_episode_steps``."""
        rows = self._indices(indices)
        batch = self.batch
        getters = {
            "render_mode": lambda i: self._render_mode,
            "fault": lambda i: batch.faults[i],
            "default_fault": lambda i: batch.default_faults[i],
            "levels": lambda i: batch.levels[i].copy(),
            "params": lambda i: batch.params.row(i),
            "elapsed_steps": lambda i: int(batch.elapsed[i]),
            "max_episode_steps": lambda i: batch.max_episode_steps,
        }
        if attr_name not in getters:
            raise AttributeError(
                f"FuelTanksVecEnv has no per-plant attribute {attr_name!r}; known: {sorted(getters)}"
            )
        return [getters[attr_name](i) for i in rows]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Only ``default_fault`` can be set (a spec; it applies from each plant's next reset)."""
        if attr_name != "default_fault":
            raise AttributeError(f"FuelTanksVecEnv can only set 'default_fault', not {attr_name!r}")
        fault = parse_fault(value)
        for i in self._indices(indices):
            self.batch.default_faults[i] = fault

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """``inject_fault(spec)`` (abrupt fault, levels kept) and ``render()`` per plant."""
        rows = self._indices(indices)
        if method_name == "inject_fault":
            spec = method_args[0] if method_args else method_kwargs["spec"]
            return [self.inject_fault(spec, [i])[0] for i in rows]
        if method_name == "render":
            return [self.batch.image(i) for i in rows]
        raise AttributeError(
            f"FuelTanksVecEnv has no per-plant method {method_name!r}; known: inject_fault, render"
        )

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self._render_mode != "rgb_array":
            return [None for _ in range(self.num_envs)]
        return [self.batch.image(i) for i in range(self.num_envs)]

    # -- faults -----------------------------------------------------------------------------------

    def inject_fault(self, spec: object, indices: VecEnvIndices = None) -> list[Fault]:
        """An abrupt fault in the given plants (all by default), keeping their levels."""
        fault = parse_fault(spec)
        rows = self._indices(indices)
        for i in rows:
            self.batch.set_fault(i, fault)
        return [fault] * len(rows)

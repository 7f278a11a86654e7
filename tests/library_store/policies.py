"""PPO models for the library's tests: untrained (construction only), small, on FuelTanks-v0's spaces."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3 import A2C, PPO

SMALL_PPO = {"n_steps": 64, "batch_size": 32, "policy_kwargs": {"net_arch": [16]}, "device": "cpu"}


class SpacesEnv(gym.Env[np.ndarray, np.ndarray]):
    """An environment that only declares spaces (SB3 needs one to build a model)."""

    def __init__(self, observation_space: gym.Space[Any], action_space: gym.Space[Any]) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, False, False, {}


def fuel_tanks_env() -> gym.Env[Any, Any]:
    """FuelTanks-v0, from the simulator."""
    import simulator  # noqa: F401  (registers FuelTanks-v0)

    return gym.make("FuelTanks-v0")


def fuel_tanks_ppo(seed: int = 0) -> PPO:
    """An untrained PPO policy for FuelTanks-v0."""
    return PPO("MlpPolicy", fuel_tanks_env(), seed=seed, **SMALL_PPO)


def ppo_on(observation_space: gym.Space[Any], action_space: gym.Space[Any], seed: int = 0) -> PPO:
    """An untrained PPO policy for other spaces (to test rejection)."""
    return PPO("MlpPolicy", SpacesEnv(observation_space, action_space), seed=seed, **SMALL_PPO)


def fuel_tanks_a2c(seed: int = 0) -> A2C:
    """An A2C model with the right spaces (not PPO, so the library must refuse it)."""
    return A2C(
        "MlpPolicy", fuel_tanks_env(), seed=seed, n_steps=8, policy_kwargs={"net_arch": [16]}, device="cpu"
    )


def probe_levels(n: int = 16, seed: int = 0) -> np.ndarray:
    """Fixed level vectors to compare two policies' actions on."""
    return np.random.default_rng(seed).uniform(0.0, 1.0, size=(n, 6))


def actions(model: PPO, levels: np.ndarray) -> np.ndarray:
    """Deterministic actions of ``model`` on ``levels``."""
    chosen, _ = model.predict(levels, deterministic=True)
    return np.asarray(chosen)


LEAK_TANK1 = {"kind": "leak", "tanks": [1], "magnitude": 0.05}
PUMP_TANK2 = {"kind": "pump", "tanks": [2], "magnitude": 0.1}

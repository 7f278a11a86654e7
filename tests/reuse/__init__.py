"""Tests of service.reuse; helpers shared by them.

``TinyValveEnv`` has the plant's spaces (levels Box(0, 1, (6,)), valves MultiBinary(6)) and nothing else:
it lets the scorer and distance tests build real SB3 PPO policies without the simulator, and
``constant_policy`` sets a policy's heads so its valve probabilities and value are known by hand.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from torch import nn


class TinyValveEnv(gym.Env):
    """Levels drift down by 0.01 a step; reward 1; ends after 20 steps. Only the spaces matter."""

    observation_space = gym.spaces.Box(0.0, 1.0, (6,), np.float64)
    action_space = gym.spaces.MultiBinary(6)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._levels = 1.0 - 0.2 * self.np_random.random(6)
        self._t = 0
        return self._levels.copy(), {}

    def step(self, action):
        self._t += 1
        self._levels = np.clip(self._levels - 0.01, 0.0, 1.0)
        return self._levels.copy(), 1.0, False, self._t >= 20, {}


def make_model(seed: int = 0) -> PPO:
    """A real SB3 PPO with the library's network layout (separate 96-96 tanh actor and critic)."""
    return PPO(
        "MlpPolicy",
        TinyValveEnv(),
        n_steps=20,
        batch_size=20,
        seed=seed,
        device="cpu",
        policy_kwargs={"net_arch": {"pi": [96, 96], "vf": [96, 96]}, "activation_fn": nn.Tanh},
    )


def constant_policy(open_probs: list[float], value: float, seed: int = 0) -> PPO:
    """A PPO whose valve-open probabilities and critic value are the same in every state."""
    model = make_model(seed)
    p = np.asarray(open_probs, dtype=np.float64)
    with torch.no_grad():
        model.policy.action_net.weight.zero_()
        model.policy.action_net.bias.copy_(torch.as_tensor(np.log(p / (1.0 - p)), dtype=torch.float32))
        model.policy.value_net.weight.zero_()
        model.policy.value_net.bias.fill_(value)
    return model

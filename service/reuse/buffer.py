"""The transition buffer M that the controller fills after a fault event and the scorers rank on.

One row per control step under the behaviour (extant) policy: the levels it saw, the valves it
commanded, the reward that followed, the levels after the step, whether the episode ended there, the
behaviour policy's log-probability of the commanded valves, and the fuel supplied to the engines over
the step (m^3; the deficit sensor, which fault identification uses as a second observation; NaN where it
was not measured). Arrays are float64 numpy so the buffer can be stored, compared and replayed without
torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.rl.ppo import GAMMA
from simulator.plant import N_VALVES


def _empty(*shape: int) -> np.ndarray:
    return np.zeros((0, *shape), dtype=np.float64)


@dataclass
class TransitionBuffer:
    """Transitions ``(x_t, u_t, r_t, x_{t+1}, done_t, log pi(u_t|x_t), supplied_t)`` of one behaviour policy.

    ``rewards[t]`` is the reward received for commanding ``valves[t]`` in ``levels[t]`` (the paper's
    r_{t+1}); ``dones[t]`` is 1.0 when the episode ended after step t (terminated or truncated);
    ``supplied[t]`` the fuel delivered over that step (NaN when unknown; left out, it is all NaN).
    """

    levels: np.ndarray = field(default_factory=lambda: _empty(N_VALVES))
    valves: np.ndarray = field(default_factory=lambda: _empty(N_VALVES))
    rewards: np.ndarray = field(default_factory=lambda: _empty())
    next_levels: np.ndarray = field(default_factory=lambda: _empty(N_VALVES))
    dones: np.ndarray = field(default_factory=lambda: _empty())
    log_probs: np.ndarray = field(default_factory=lambda: _empty())
    supplied: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.levels = np.asarray(self.levels, dtype=np.float64).reshape(-1, N_VALVES)
        self.valves = np.asarray(self.valves, dtype=np.float64).reshape(-1, N_VALVES)
        self.next_levels = np.asarray(self.next_levels, dtype=np.float64).reshape(-1, N_VALVES)
        self.rewards = np.asarray(self.rewards, dtype=np.float64).reshape(-1)
        self.dones = np.asarray(self.dones, dtype=np.float64).reshape(-1)
        self.log_probs = np.asarray(self.log_probs, dtype=np.float64).reshape(-1)
        if self.supplied is None:
            self.supplied = np.full(len(self.rewards), np.nan)
        self.supplied = np.asarray(self.supplied, dtype=np.float64).reshape(-1)
        n = len(self.levels)
        sizes = {
            "levels": n,
            "valves": len(self.valves),
            "rewards": len(self.rewards),
            "next_levels": len(self.next_levels),
            "dones": len(self.dones),
            "log_probs": len(self.log_probs),
            "supplied": len(self.supplied),
        }
        if len(set(sizes.values())) != 1:
            raise ValueError(f"buffer arrays disagree in length: {sizes}")

    @classmethod
    def from_arrays(
        cls,
        levels: Any,
        valves: Any,
        rewards: Any,
        next_levels: Any,
        dones: Any,
        log_probs: Any,
        supplied: Any = None,
    ) -> TransitionBuffer:
        """Build a buffer from array-likes (lists or numpy); raises ValueError on ragged input."""
        return cls(
            levels=np.array(levels, dtype=np.float64),
            valves=np.array(valves, dtype=np.float64),
            rewards=np.array(rewards, dtype=np.float64),
            next_levels=np.array(next_levels, dtype=np.float64),
            dones=np.array(dones, dtype=np.float64),
            log_probs=np.array(log_probs, dtype=np.float64),
            supplied=None if supplied is None else np.array(supplied, dtype=np.float64),
        )

    def append(
        self,
        levels: Any,
        valves: Any,
        reward: float,
        next_levels: Any,
        done: bool,
        log_prob: float,
        supplied: float = float("nan"),
    ) -> None:
        """Add one transition at the end."""
        self.levels = np.vstack([self.levels, np.asarray(levels, dtype=np.float64).reshape(1, N_VALVES)])
        self.valves = np.vstack([self.valves, np.asarray(valves, dtype=np.float64).reshape(1, N_VALVES)])
        self.next_levels = np.vstack(
            [self.next_levels, np.asarray(next_levels, dtype=np.float64).reshape(1, N_VALVES)]
        )
        self.rewards = np.append(self.rewards, float(reward))
        self.dones = np.append(self.dones, float(bool(done)))
        self.log_probs = np.append(self.log_probs, float(log_prob))
        self.supplied = np.append(self.supplied, float(supplied))

    def __len__(self) -> int:
        return len(self.rewards)

    def discounted_returns(self, gamma: float = GAMMA, tail_value: float = 0.0) -> np.ndarray:
        """Monte-Carlo return following each action, reset at episode ends.

        ``G[t] = rewards[t] + gamma * (1 - dones[t]) * G[t+1]``; the row after the last is ``tail_value``
        (0 by default: the last row is not bootstrapped, the buffer ends there; a value estimate of the
        last next state bootstraps it, unless the last step ended an episode). With the default this is
        the paper's G_{t+1} for the action u_t.
        """
        returns = np.zeros_like(self.rewards)
        running = float(tail_value)
        for t in range(len(self.rewards) - 1, -1, -1):
            running = self.rewards[t] + gamma * (1.0 - self.dones[t]) * running
            returns[t] = running
        return returns

    def to_dict(self) -> dict[str, list]:
        """Plain lists (JSON-ready)."""
        return {
            "levels": self.levels.tolist(),
            "valves": self.valves.tolist(),
            "rewards": self.rewards.tolist(),
            "next_levels": self.next_levels.tolist(),
            "dones": self.dones.tolist(),
            "log_probs": self.log_probs.tolist(),
            "supplied": [None if np.isnan(v) else v for v in self.supplied.tolist()],
        }


def collect_buffer(model: Any, fault: Any = None, steps: int = 500, seed: int = 0) -> TransitionBuffer:
    """Run ``model`` (an SB3 PPO) on the plant with ``fault`` for ``steps`` steps and buffer it.

    Actions are sampled (the behaviour policy is stochastic, as online); resets are seeded by ``seed``,
    so the same call gives the same buffer. Every episode runs on the faulty plant (each reset passes
    the fault again: a reset without it reverts the env to its default, nominal plant).
    """
    import torch

    from simulator.env import FuelTanksEnv

    env = FuelTanksEnv()
    options = {"fault": fault} if fault is not None else None
    levels, _ = env.reset(seed=seed, options=options)
    buffer = TransitionBuffer()
    torch.manual_seed(seed)
    policy = model.policy
    for _ in range(steps):
        obs_t = torch.as_tensor(np.asarray(levels, dtype=np.float32)).reshape(1, -1)
        with torch.no_grad():
            dist = policy.get_distribution(obs_t)
            action = dist.sample()
            log_prob = float(dist.log_prob(action).sum())
        valves = action.cpu().numpy().reshape(-1).astype(np.int8)
        next_levels, reward, terminated, truncated, info = env.step(valves)
        done = bool(terminated or truncated)
        buffer.append(levels, valves, float(reward), next_levels, done, log_prob, float(info["supplied"]))
        levels = next_levels
        if done:
            levels, _ = env.reset(options=options)
    return buffer

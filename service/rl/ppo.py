"""The one PPO configuration: the settings, the reward scale and the constructor every learner uses.

Library training (:mod:`service.rl.training`, the cohort engine), online fine-tuning
(:mod:`service.rl.online`) and the experiments all build their PPO from :data:`PPO_CONFIG` through
:func:`make_ppo`, so a policy trained offline and fine-tuned online sees the same hyperparameters and
the same reward scale. A leaf module: it imports no other module of this project's service.
"""

from __future__ import annotations

import copy
import hashlib
import json
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor
from torch import nn

#: The discount of every return in this project (the paper's PPO setting).
GAMMA = 0.99
#: Constant factor applied to every reward PPO learns from (training and online fine-tuning alike).
REWARD_SCALE = 0.01
#: Environment steps per PPO update (all parallel environments together), as in the paper.
ROLLOUT_STEPS = 500
PPO_CONFIG: dict[str, Any] = {
    "learning_rate": 1e-3,
    "n_envs": 10,
    "rollout_steps": ROLLOUT_STEPS,
    "batch_size": 100,
    "n_epochs": 10,
    "gamma": GAMMA,
    "gae_lambda": 1.0,
    "clip_range": 0.2,
    "ent_coef": 0.01,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "normalize_advantage": True,
    "reward_scale": REWARD_SCALE,
    "net_arch": {"pi": [96, 96], "vf": [96, 96]},
    "activation": "tanh",
    "total_steps": 200_000,
    "initial_open_probability": 0.08,
    "select_every": 5_000,
    "select_episodes": 10,
    "restarts": 2,
}

_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}
_PPO_KEYS = (
    "learning_rate",
    "batch_size",
    "n_epochs",
    "gamma",
    "gae_lambda",
    "clip_range",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "normalize_advantage",
)


def scale_reward(reward: float | np.ndarray) -> float | np.ndarray:
    """The reward as PPO learns from it (``reward * REWARD_SCALE``); online fine-tuning uses this too."""
    return reward * PPO_CONFIG["reward_scale"]


def config_hash(config: dict[str, Any] | None = None, steps: int | None = None) -> str:
    """Short stable hash of a configuration (and budget): a library policy's identity with fault and seed."""
    body = dict(config or PPO_CONFIG)
    if steps is not None:
        body["total_steps"] = int(steps)
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class ScaledReward(VecEnvWrapper):
    """Multiplies the rewards of a VecEnv by a constant (episode statistics below it stay in plant units)."""

    def __init__(self, venv: VecEnv, scale: float) -> None:
        super().__init__(venv)
        self.scale = float(scale)

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        observations, rewards, dones, infos = self.venv.step_wait()
        return observations, rewards * self.scale, dones, infos


def make_ppo(env: Any, seed: int = 0, **overrides: Any) -> PPO:
    """A PPO with :data:`PPO_CONFIG` (keys of it overridden by ``overrides``) on ``env``.

    ``env`` is a VecEnv (e.g. :class:`simulator.env.FuelTanksVecEnv`) or a gymnasium Env (wrapped in a
    one-environment VecEnv). Each update uses ``rollout_steps`` environment steps in total, so
    ``n_steps = rollout_steps // num_envs``. The env is wrapped in a VecMonitor (episode returns in
    plant units) and then, when ``reward_scale`` is not 1, in :class:`ScaledReward`. ``env``
    may be None for a model that is only trained by feeding its rollout buffer (online fine-tuning).
    """
    config = {**PPO_CONFIG, **overrides}
    unknown = set(overrides) - set(PPO_CONFIG) - {"n_steps", "device", "verbose"}
    if unknown:
        raise ValueError(f"unknown PPO settings {sorted(unknown)}; known: {sorted(PPO_CONFIG)}")
    if env is not None and not isinstance(env, VecEnv):
        from stable_baselines3.common.vec_env import DummyVecEnv

        single = env
        env = DummyVecEnv([lambda: single])
    n_envs = env.num_envs if env is not None else 1
    n_steps = int(config.get("n_steps") or max(1, config["rollout_steps"] // n_envs))
    if env is not None:
        if not _has_monitor(env):
            env = VecMonitor(env)
        if config["reward_scale"] != 1.0:
            env = ScaledReward(env, config["reward_scale"])
    kwargs = {key: config[key] for key in _PPO_KEYS}
    batch = min(int(kwargs["batch_size"]), n_steps * n_envs)
    kwargs["batch_size"] = batch
    policy_kwargs = {
        "net_arch": copy.deepcopy(config["net_arch"]),
        "activation_fn": _ACTIVATIONS[config["activation"]],
    }
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=n_steps,
        seed=seed,
        device=config.get("device", "cpu"),
        verbose=config.get("verbose", 0),
        policy_kwargs=policy_kwargs,
        _init_setup_model=env is not None,
        **kwargs,
    )
    if env is not None and config["initial_open_probability"] is not None:
        closed_by_default(model, float(config["initial_open_probability"]))
    return model


def closed_by_default(model: PPO, open_probability: float) -> None:
    """Start ``model``'s valves closed: every valve's Bernoulli opens with ``open_probability``.

    Sets the bias of the actor's output layer (``action_net``, one logit per valve) to
    ``log(p / (1 - p))``. Its weights stay SB3's orthogonal initialisation with gain 0.01, so the logits
    hardly depend on the levels and every valve starts open with about ``p`` whatever the state: the
    untrained policy's deterministic action is all valves closed, and exploration is occasional openings.
    :func:`make_ppo` calls this only for a freshly initialised policy; weights loaded afterwards (a
    library policy, fine-tuning) replace it.

    :raises ValueError: unless 0 < ``open_probability`` < 1
    """
    if not 0.0 < open_probability < 1.0:
        raise ValueError(f"initial_open_probability must be in (0, 1), got {open_probability}")
    action_net = model.policy.action_net
    if not isinstance(action_net, nn.Linear):  # pragma: no cover - SB3's MultiBinary head is Linear
        raise TypeError(f"expected a linear action head, got {type(action_net).__name__}")
    logit = float(np.log(open_probability / (1.0 - open_probability)))
    with torch.no_grad():
        action_net.bias.fill_(logit)


def _has_monitor(env: VecEnv) -> bool:
    while isinstance(env, VecEnvWrapper):
        if isinstance(env, VecMonitor):
            return True
        env = env.venv
    return False


# --------------------------------------------------------------------------------------- evaluation

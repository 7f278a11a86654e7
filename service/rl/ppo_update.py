"""The update half of online PPO, shared by the control thread (lockstep) and the learner process.

:class:`_Learner` fills SB3's ``RolloutBuffer`` from a rollout of streamed transitions, bootstraps from the
last observation's value, runs ``PPO.train()`` and makes the next behaviour copy;
:func:`model_state` / :func:`load_model_state` carry what an update changed (weights, optimizer state,
counters) across a process boundary as numpy. A leaf below :mod:`service.rl.online` and
:mod:`service.rl.learner_process`, so neither imports the other to reach it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.logger import Logger

from service.rl.behaviour import N_VALVES, BehaviourPolicy

logger = logging.getLogger(__name__)

#: Nice increment of the learner process: under CPU contention the kernel favours the process answering
#: control steps over a PPO update, which only has to finish in time.
LEARNER_NICE = 5


@dataclass(frozen=True)
class UpdateReport:
    """What one PPO update did; handed to ``on_update`` after the new weights are published.

    :param version: the weights version now answering steps
    :param updates: PPO updates done by this tuner so far
    :param timesteps: transitions observed when the rollout was complete
    :param rollout_reward: mean reward over the rollout
    :param rollout_versions: (lowest, highest) weights version that chose the rollout's actions
    :param losses: SB3's train/* figures for this update (policy_gradient_loss, value_loss, ...)
    """

    version: int
    updates: int
    timesteps: int
    rollout_reward: float
    rollout_versions: tuple[int, int]
    losses: dict[str, float]


@dataclass
class _Rollout:
    """One rollout of contiguous transitions, in SB3's shapes (n_envs = 1)."""

    levels: np.ndarray  # (n, 6) float64
    actions: np.ndarray  # (n, 6) float32
    rewards: np.ndarray  # (n,) dtype of the rewards given
    episode_starts: np.ndarray  # (n,) bool
    values: np.ndarray  # (n,) float32
    log_probs: np.ndarray  # (n,) float32
    versions: np.ndarray  # (n,) int64
    last_levels: np.ndarray | None = None  # (6,) next levels of the final transition
    last_done: bool = False
    timesteps: int = 0  # transitions observed when this rollout was complete


def _prepare_model(model: PPO, n_steps: int) -> None:
    """Make ``model`` trainable outside ``learn()``: a one-stream rollout buffer, a silent logger."""
    buffer = getattr(model, "rollout_buffer", None)
    if buffer is None or buffer.n_envs != 1 or buffer.buffer_size != n_steps:
        model.rollout_buffer = RolloutBuffer(
            n_steps,
            model.observation_space,
            model.action_space,
            device=model.device,
            gamma=model.gamma,
            gae_lambda=model.gae_lambda,
            n_envs=1,
        )
    model.n_envs = 1
    model.n_steps = n_steps
    if getattr(model, "_logger", None) is None:
        model.set_logger(Logger(folder=None, output_formats=[]))
    model.policy.set_training_mode(False)


#: The model attributes besides the network and the optimizer that an update changes and a saved archive
#: records (what a serving process copies back from the learner process).
_COUNTERS = ("num_timesteps", "_n_updates", "_current_progress_remaining")


def _tree_to_numpy(value: Any) -> Any:
    """A nested state (dicts, lists, tensors) with every tensor as a numpy array (picklable, no torch IPC)."""
    if isinstance(value, th.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, dict):
        return {key: _tree_to_numpy(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_tree_to_numpy(item) for item in value)
    return value


def _tree_to_torch(value: Any) -> Any:
    """The inverse of :func:`_tree_to_numpy` (numpy arrays back to tensors; 0-d arrays too)."""
    if isinstance(value, np.ndarray):
        return th.from_numpy(np.array(value))
    if isinstance(value, dict):
        return {key: _tree_to_torch(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_tree_to_torch(item) for item in value)
    return value


def model_state(model: PPO) -> dict[str, Any]:
    """What an update changed in ``model``, as numpy: policy weights, optimizer state, counters."""
    return {
        "policy": _tree_to_numpy(model.policy.state_dict()),
        "optimizer": _tree_to_numpy(model.policy.optimizer.state_dict()),
        "counters": {name: getattr(model, name) for name in _COUNTERS},
    }


def load_model_state(model: PPO, state: dict[str, Any]) -> None:
    """Give ``model`` the weights, optimizer state and counters of :func:`model_state` (bit for bit)."""
    model.policy.load_state_dict(_tree_to_torch(state["policy"]))
    model.policy.optimizer.load_state_dict(_tree_to_torch(state["optimizer"]))
    for name, value in state["counters"].items():
        setattr(model, name, value)


class _Learner:
    """The update half of online PPO: the model and the behaviour copies of the versions it published.

    Used in the control thread in lockstep, and inside the learner process otherwise (see
    :mod:`service.rl.learner_process`), so both run the very same update.

    :param model: the PPO model it trains in place
    :param n_steps: transitions per rollout
    :param total_timesteps: the budget for SB3's progress-dependent schedules (None: progress stays 1)
    :param exact: the behaviour copies take the torch path (lockstep) rather than the numpy one
    :param seed: seed of the copies' numpy samplers
    :param keep_versions: how many recent copies to keep for re-evaluating rollouts
    :param policy_id: library id carried by the copies
    """

    def __init__(
        self,
        model: PPO,
        n_steps: int,
        *,
        total_timesteps: int | None,
        exact: bool,
        seed: int | None,
        keep_versions: int,
        policy_id: int | None,
    ) -> None:
        self.model = model
        self.n_steps = n_steps
        self.total_timesteps = total_timesteps
        self.exact = exact
        self.seed = seed
        self.keep_versions = keep_versions
        _prepare_model(model, n_steps)
        self.behaviour = BehaviourPolicy(model.policy, 0, policy_id, exact=exact, seed=seed)
        #: recent published copies by version, to re-evaluate the rollouts they chose
        self.published: dict[int, BehaviourPolicy] = {0: self.behaviour}
        self.updates = 0

    def reevaluate(self, rollout: _Rollout) -> None:
        """Replace the fast path's values and log-probabilities by the torch policy's, one batch per version.

        Each transition is re-evaluated with the copy that chose it (its weights version), so PPO's ratio is
        still taken against the behaviour policy; a version no longer kept (a learner far behind) keeps
        the values the fast path recorded, which agree to float32 rounding.
        """
        for version in np.unique(rollout.versions):
            behaviour = self.published.get(int(version))
            if behaviour is None:
                continue
            rows = rollout.versions == version
            values, log_probs = behaviour.evaluate(rollout.levels[rows], rollout.actions[rows])
            rollout.values[rows] = values
            rollout.log_probs[rows] = log_probs

    def update(self, rollout: _Rollout, *, reevaluate: bool) -> UpdateReport:
        """Fill SB3's rollout buffer from ``rollout``, run ``model.train()``, make the next behaviour copy."""
        model = self.model
        if reevaluate:
            self.reevaluate(rollout)
        buffer = model.rollout_buffer
        buffer.reset()
        for i in range(self.n_steps):
            buffer.add(
                rollout.levels[i : i + 1],
                rollout.actions[i : i + 1],
                rollout.rewards[i : i + 1],
                rollout.episode_starts[i : i + 1],
                th.as_tensor(rollout.values[i : i + 1].reshape(1, 1)),
                th.as_tensor(rollout.log_probs[i : i + 1]),
            )
        assert rollout.last_levels is not None
        with th.no_grad():
            last_values = model.policy.predict_values(
                th.as_tensor(rollout.last_levels.reshape(1, N_VALVES), device=model.device)
            )
        buffer.compute_returns_and_advantage(last_values=last_values, dones=np.array([rollout.last_done]))

        model.num_timesteps = rollout.timesteps
        if self.total_timesteps:
            model._update_current_progress_remaining(rollout.timesteps, self.total_timesteps)
        model.train()
        model.policy.set_training_mode(False)

        new_version = self.behaviour.version + 1
        behaviour = BehaviourPolicy(
            model.policy, new_version, self.behaviour.policy_id, exact=self.exact, seed=self.seed
        )
        self.published[new_version] = behaviour
        for old in [v for v in self.published if v <= new_version - self.keep_versions]:
            del self.published[old]
        self.behaviour = behaviour
        self.updates += 1
        values = model.logger.name_to_value
        return UpdateReport(
            version=new_version,
            updates=self.updates,
            timesteps=rollout.timesteps,
            rollout_reward=float(np.mean(rollout.rewards)),
            rollout_versions=(int(rollout.versions.min()), int(rollout.versions.max())),
            losses={k.split("/", 1)[1]: float(v) for k, v in values.items() if k.startswith("train/")},
        )



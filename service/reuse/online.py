"""Online PPO fine-tuning fed by streamed transitions.

The controller receives one measurement at a time from a live plant; it cannot hand the plant to
Stable-Baselines3's ``learn()`` loop. This module splits PPO the way SB3's maintainers suggest for that
situation: *collection* (answer each step, store the transition) is done here, and the *update* is SB3's
own ``RolloutBuffer`` + ``compute_returns_and_advantage`` + ``PPO.train()``.

Two roles:

* **behaviour copy** -- a frozen copy of the policy network that answers every control step
  (:class:`BehaviourPolicy`: the actor samples the valves, or takes their mode when asked for the
  deterministic action; the critic's value and the action's log-probability are kept with the transition,
  as PPO needs them). In lockstep it runs SB3's torch operations; otherwise a numpy copy of the small MLP
  answers in a few tens of microseconds. A copy is replaced, never mutated: each update gives a new one,
  published with a single reference assignment with its *weights version*, so a step always sees one
  consistent set of weights. Every transition carries the version that chose it.
* **learner** (:class:`_Learner`) -- when ``n_steps`` transitions have been observed, the rollout is
  trained on: the learner re-evaluates each rollout's values and log-probabilities with the torch copy of
  the version that chose them (one batch per version; the fast path's agree only to float32 rounding),
  fills SB3's rollout buffer, bootstraps from the value of the last observation, runs ``model.train()``
  and makes the next version. Outside lockstep it runs in a separate process
  (:mod:`service.reuse.learner_process`, nice +5, one torch thread), so an update shares no interpreter
  lock with the steps: the rollout is sent to it, and it sends back the new weights, the optimizer state
  and the update's report; a receiver thread in the serving process builds and publishes the new
  behaviour copy and keeps the state, which :attr:`OnlineFineTuner.model` loads when read (checkpoints,
  consolidation). The control thread never waits: if the learner has fallen behind by more than
  ``max_pending_rollouts`` rollouts, the newest rollout is dropped and counted (``dropped_transitions``,
  and ``ftc_dropped_transitions_total``). A failed update, or a learner process that died, sets
  :attr:`OnlineFineTuner.error`; the next ``observe`` raises it.

``lockstep=True`` runs the update in the calling thread at the moment the rollout completes. With the same
seed and the same data this reproduces SB3's ``learn()`` bit for bit (see tests/controller/test_online.py):
actions are sampled with the same torch operations as ``policy.forward`` on the global torch generator, the
rollout buffer's minibatch permutation draws from the global numpy generator at the same moments, a
time-limit truncation adds ``gamma * V(terminal observation)`` to the reward exactly as SB3 does (its issue
#633), the first transition and every transition after an episode end are marked as episode starts, and the
learning-rate / clip-range progress is advanced from the step count and the budget (``total_timesteps``) the
same way.

Transitions must be contiguous: ``observe`` is called once per step, in order, with the ``next_levels`` of
one call being the ``levels`` of the next unless that transition ended the episode.
"""

from __future__ import annotations

import copy
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor
from torch import nn
from torch.nn import functional as F

from library_store import serialization
from service import metrics

if TYPE_CHECKING:
    from service.reuse.learner_process import LearnerProcess

logger = logging.getLogger(__name__)

N_VALVES = 6
#: Nice increment of the learner process: under CPU contention the kernel favours the process answering
#: control steps over a PPO update, which only has to finish in time.
LEARNER_NICE = 5


@dataclass(frozen=True)
class Decision:
    """The behaviour policy's answer to one measurement.

    :param valves: commanded valve states (0/1 per tank), int8, shape (6,)
    :param action: the sampled action as the policy returned it (float32, shape (6,)), what PPO stores
    :param log_prob: log-probability of ``action`` under the behaviour weights
    :param value: the behaviour critic's value of the measurement
    :param version: the weights version that chose the action
    """

    valves: np.ndarray
    action: np.ndarray
    log_prob: float
    value: float
    version: int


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


def _frozen_copy(policy: ActorCriticPolicy) -> ActorCriticPolicy:
    """A copy of ``policy`` for answering steps: same weights, no optimizer, no gradients.

    ``deepcopy`` (rather than building a new policy) keeps the global torch generator untouched. The optimizer
    and the last action distribution (which holds tensors of the last training graph, not copyable) are
    left out of the copy.
    """
    memo: dict[int, Any] = {id(policy.optimizer): None}
    last_distribution = getattr(policy.action_dist, "distribution", None)
    if last_distribution is not None:
        memo[id(last_distribution)] = None
    behaviour = copy.deepcopy(policy, memo)
    behaviour.set_training_mode(False)
    for parameter in behaviour.parameters():
        parameter.requires_grad_(False)
    return behaviour


_TorchFn = Callable[[th.Tensor], th.Tensor]
_NumpyFn = Callable[[np.ndarray], np.ndarray]
#: activations a plain MLP may use: (the torch function ``nn.<X>.forward`` calls, its numpy counterpart)
_ACTIVATIONS: dict[type[nn.Module], tuple[_TorchFn, _NumpyFn]] = {
    nn.Tanh: (th.tanh, np.tanh),
    nn.ReLU: (th.relu, lambda x: np.maximum(x, 0.0)),
    nn.Identity: (lambda x: x, lambda x: x),
}


@dataclass(frozen=True)
class _Chain:
    """A ``Linear``/activation stack read out of a policy: torch tensors and numpy float32 copies.

    The torch ops are the ones ``nn.Linear`` and ``nn.Tanh`` run (``F.linear``, ``torch.tanh``) on the very
    same parameter tensors, so their results are bit-identical to calling the modules, without the module
    call overhead; the numpy copies (read-only) serve the fast sampling path.
    """

    torch_ops: tuple[tuple[str, Any, Any], ...]
    numpy_ops: tuple[tuple[str, Any, Any], ...]
    #: state-dict prefix of each op's Linear (None for activations), to rebuild the chain from weights
    names: tuple[str | None, ...] = ()

    @staticmethod
    def of(*modules: nn.Module, names: dict[int, str] | None = None) -> _Chain | None:
        """The chain of ``modules`` (``Sequential`` flattened); None unless all are Linear or activations.

        ``names`` maps ``id(module)`` to its state-dict prefix (``policy.named_modules()``).
        """
        flat: list[nn.Module] = []
        for module in modules:
            flat.extend(module if isinstance(module, nn.Sequential) else [module])
        torch_ops: list[tuple[str, Any, Any]] = []
        numpy_ops: list[tuple[str, Any, Any]] = []
        prefixes: list[str | None] = []
        for module in flat:
            if isinstance(module, nn.Linear):
                weight = module.weight.detach()
                bias = module.bias.detach() if module.bias is not None else None
                torch_ops.append(("linear", weight, bias))
                bias_np = None if bias is None else bias.numpy()
                numpy_ops.append(("linear", *_numpy_linear(weight.numpy(), bias_np)))
                prefixes.append((names or {}).get(id(module)))
            elif type(module) in _ACTIVATIONS:
                torch_fn, numpy_fn = _ACTIVATIONS[type(module)]
                torch_ops.append(("activation", torch_fn, None))
                numpy_ops.append(("activation", numpy_fn, None))
                prefixes.append(None)
            else:
                return None
        return _Chain(tuple(torch_ops), tuple(numpy_ops), tuple(prefixes))

    def with_weights(self, weights: dict[str, np.ndarray]) -> _Chain | None:
        """The same chain on ``weights`` (a state dict as numpy arrays); None if a name is unknown."""
        torch_ops: list[tuple[str, Any, Any]] = []
        numpy_ops: list[tuple[str, Any, Any]] = []
        for (kind, a, b), (_, na, nb), prefix in zip(self.torch_ops, self.numpy_ops, self.names, strict=True):
            if kind != "linear":
                torch_ops.append((kind, a, b))
                numpy_ops.append((kind, na, nb))
                continue
            if prefix is None or f"{prefix}.weight" not in weights:
                return None
            weight = np.asarray(weights[f"{prefix}.weight"], dtype=np.float32)
            bias = weights.get(f"{prefix}.bias")
            bias = None if bias is None else np.asarray(bias, dtype=np.float32)
            torch_ops.append(("linear", th.from_numpy(weight.copy()),
                              None if bias is None else th.from_numpy(bias.copy())))
            numpy_ops.append(("linear", *_numpy_linear(weight, bias)))
        return _Chain(tuple(torch_ops), tuple(numpy_ops), self.names)

    def torch(self, x: th.Tensor) -> th.Tensor:
        for kind, a, b in self.torch_ops:
            x = F.linear(x, a, b) if kind == "linear" else a(x)
        return x

    def numpy(self, x: np.ndarray) -> np.ndarray:
        for kind, a, b in self.numpy_ops:
            x = x @ a + b if kind == "linear" else a(x)
        return x


def _module_with(template: ActorCriticPolicy, weights: dict[str, np.ndarray]) -> ActorCriticPolicy:
    """A frozen copy of ``template`` carrying ``weights`` (a state dict as numpy arrays)."""
    frozen = copy.deepcopy(template)
    with th.no_grad():
        for name, tensor in frozen.state_dict().items():
            tensor.copy_(th.as_tensor(weights[name]))
    return frozen


def _numpy_linear(weight: np.ndarray, bias: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Read-only float32 (in, out) weight and bias of a Linear layer for ``row @ weight_t + bias``."""
    weight_t = np.array(weight.T, dtype=np.float32)
    bias_np = (np.array(bias, dtype=np.float32) if bias is not None
               else np.zeros(weight_t.shape[1], dtype=np.float32))
    weight_t.flags.writeable = False
    bias_np.flags.writeable = False
    return weight_t, bias_np


def _plain_mlp(policy: ActorCriticPolicy) -> tuple[_Chain, _Chain] | None:
    """(actor -> logits, critic -> value) chains when the policy is a plain MLP on the flat observation."""
    extractors = [policy.features_extractor]
    if not policy.share_features_extractor:
        extractors = [policy.pi_features_extractor, policy.vf_features_extractor]
    if not all(type(e) is FlattenExtractor for e in extractors):
        return None
    mlp = policy.mlp_extractor
    if not isinstance(mlp, MlpExtractor):
        return None
    names = {id(module): name for name, module in policy.named_modules()}
    actor = _Chain.of(mlp.policy_net, policy.action_net, names=names)
    critic = _Chain.of(mlp.value_net, policy.value_net, names=names)
    if actor is None or critic is None:
        return None
    return actor, critic


def _torch_outputs(
    policy: ActorCriticPolicy, obs: th.Tensor, chains: tuple[_Chain, _Chain] | None
) -> tuple[th.Tensor, th.Tensor]:
    """(Bernoulli logits, values) of a float32 observation batch, as ``policy.forward`` computes them."""
    if chains is not None:
        return chains[0].torch(obs), chains[1].torch(obs)
    features = policy.extract_features(obs)
    if policy.share_features_extractor:
        latent_pi, latent_vf = policy.mlp_extractor(features)
    else:
        pi_features, vf_features = features
        latent_pi = policy.mlp_extractor.forward_actor(pi_features)
        latent_vf = policy.mlp_extractor.forward_critic(vf_features)
    return policy.action_net(latent_pi), policy.value_net(latent_vf)


def _bernoulli_log_prob(logits: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """Summed log-probability of ``actions``, as ``Bernoulli(logits=l).log_prob(a).sum(dim=1)`` gives it."""
    return -F.binary_cross_entropy_with_logits(logits, actions, reduction="none").sum(dim=1)


class BehaviourPolicy:
    """A frozen copy of a PPO policy that chooses valves for measurements; safe to share between threads.

    SB3's ``policy.forward`` stores the action distribution on the policy object, so two threads using one
    policy could sample from each other's distribution; it also builds a ``torch.distributions.Bernoulli``
    and runs a dozen module calls per step, which costs far more than the arithmetic of a 6-96-96-6 MLP. This
    class mutates nothing and has two paths:

    * ``exact=True`` (lockstep runs): the same torch operations as ``forward`` on the same tensors
      (``F.linear`` / ``torch.tanh`` / ``torch.sigmoid`` / ``torch.bernoulli`` on the global torch generator,
      the log-probability as ``Bernoulli.log_prob`` computes it), under ``torch.inference_mode``; actions,
      values and log-probabilities are bit-identical to ``forward``'s, and the generator draws are the ones
      SB3's ``learn()`` would make.
    * ``exact=False`` (the service): the same network on read-only numpy float32 copies of the weights,
      valves drawn from this copy's own ``numpy.random.Generator`` (``seed``). Values and log-probabilities
      agree with torch's to float32 rounding; the learner recomputes them with the torch policy before they
      enter SB3's rollout buffer (:meth:`_Learner.reevaluate`).

    A policy that is not a plain MLP on the flat observation (another features extractor or layer type)
    always takes a torch path through its own modules.

    :param policy: the policy (or PPO model) to copy
    :param version: the weights version this copy carries
    :param policy_id: the library id of the policy, if stored (for replies and logs)
    :param exact: use the torch path (bit-identical to SB3, global torch generator)
    :param seed: seed of the numpy generator of the fast path (None: fresh entropy)
    """

    def __init__(
        self,
        policy: ActorCriticPolicy | PPO,
        version: int = 0,
        policy_id: int | None = None,
        *,
        exact: bool = True,
        seed: int | None = None,
    ) -> None:
        source = policy.policy if isinstance(policy, PPO) else policy
        if not isinstance(source.action_space, spaces.MultiBinary):
            raise ValueError(f"a valve policy needs a MultiBinary action space, got {source.action_space}")
        self._adopt(_frozen_copy(source), version, policy_id, exact, seed)

    def _adopt(
        self, frozen: ActorCriticPolicy, version: int, policy_id: int | None, exact: bool, seed: int | None
    ) -> None:
        """Take ``frozen`` (a copy nobody else holds) as this copy's network."""
        self._policy: ActorCriticPolicy | None = frozen
        self._template = frozen
        self._weights: dict[str, np.ndarray] | None = None
        self._device = frozen.device
        self.version = version
        self.policy_id = policy_id
        self.exact = exact
        self._seed = seed
        self._chains = _plain_mlp(frozen) if frozen.device.type == "cpu" else None
        self._rng = np.random.default_rng(None if seed is None else [seed, version])

    @property
    def policy(self) -> ActorCriticPolicy:
        """The torch policy of this copy (built on first use for a copy made by :meth:`with_weights`)."""
        if self._policy is None:
            assert self._weights is not None
            self._policy = _module_with(self._template, self._weights)
        return self._policy

    def with_weights(self, weights: dict[str, np.ndarray], version: int) -> BehaviourPolicy:
        """A new copy of the same network carrying ``weights`` (a policy ``state_dict`` as numpy arrays).

        What the serving process builds from the weights a learner process sends back: this copy is left
        as it is (steps may be using it), the new one is published in its place. For a plain MLP only the
        small chains are rebuilt (tens of microseconds); the torch module, which steps on the fast path
        never touch, is copied only if something asks for :attr:`policy` -- a deep copy costs
        milliseconds with the interpreter lock held, and would stall the control steps once per update.
        """
        fresh = BehaviourPolicy.__new__(BehaviourPolicy)
        chains = None
        if self._chains is not None:
            actor, critic = (chain.with_weights(weights) for chain in self._chains)
            chains = (actor, critic) if actor is not None and critic is not None else None
        if chains is None:  # not a plain MLP: the module itself answers, so copy it now
            frozen = _module_with(self._template, weights)
            fresh._adopt(frozen, version, self.policy_id, self.exact, self._seed)
            return fresh
        fresh._adopt(self._template, version, self.policy_id, self.exact, self._seed)
        fresh._policy, fresh._weights, fresh._chains = None, weights, chains
        return fresh

    def act(
        self,
        levels: np.ndarray | list[float] | tuple[float, ...],
        deterministic: bool = False,
        *,
        score: bool = True,
    ) -> Decision:
        """Choose valves for one measurement.

        :param levels: the six measured levels
        :param deterministic: take the mode of each valve's Bernoulli (open when its probability is over one
            half, as SB3's ``predict(deterministic=True)``) instead of sampling; the log-probability recorded
            is still that of the action taken
        :param score: also compute the critic's value and the action's log-probability. The fast path
            skips both when False (they are then NaN): a command that nothing learns from or scores (a
            nominal step) needs neither, and they are half of its arithmetic. The torch path always
            computes them.
        """
        if self.exact or self._chains is None:
            return self._act_torch(np.asarray(levels, dtype=np.float32).reshape(1, N_VALVES), deterministic)
        return self._act_numpy(np.asarray(levels, dtype=np.float32).reshape(N_VALVES), deterministic, score)

    def _act_torch(self, row: np.ndarray, deterministic: bool) -> Decision:
        obs = th.from_numpy(row).to(self._device)
        with th.inference_mode():
            logits, values = self._outputs(obs)
            probs = th.sigmoid(logits)
            actions = th.round(probs) if deterministic else th.bernoulli(probs)
            log_probs = _bernoulli_log_prob(logits, actions)
        action = actions.cpu().numpy().reshape(N_VALVES)
        return Decision(
            valves=action.astype(np.int8),
            action=action,
            log_prob=float(log_probs[0]),
            value=float(values[0, 0]),
            version=self.version,
        )

    def _act_numpy(self, obs: np.ndarray, deterministic: bool, score: bool = True) -> Decision:
        assert self._chains is not None
        actor, critic = self._chains
        logits = actor.numpy(obs)
        probs = 1.0 / (1.0 + np.exp(-logits))
        opened = probs > 0.5 if deterministic else self._rng.random(N_VALVES) < probs
        if score:
            value = float(critic.numpy(obs)[0])
            # log p(a) = -softplus(-l) for an open valve, -softplus(l) for a closed one
            log_prob = -float(np.logaddexp(0.0, np.where(opened, -logits, logits)).sum())
        else:
            value = log_prob = math.nan
        return Decision(
            valves=opened.astype(np.int8),
            action=opened.astype(np.float32),
            log_prob=log_prob,
            value=value,
            version=self.version,
        )

    def evaluate(self, levels: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(values, summed log-probabilities) of a batch of measurements and actions, with the torch policy.

        :param levels: (n, 6) measurements
        :param actions: (n, 6) actions taken
        :return: float32 arrays of shape (n,)
        """
        obs = th.as_tensor(np.asarray(levels, dtype=np.float32), device=self._device)
        taken = th.as_tensor(np.asarray(actions, dtype=np.float32), device=self._device)
        with th.inference_mode():
            logits, values = self._outputs(obs)
            log_probs = _bernoulli_log_prob(logits, taken)
        return values.cpu().numpy().reshape(-1), log_probs.cpu().numpy().reshape(-1)

    def _outputs(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """(logits, values) of a float32 batch: the chains' torch ops when the network is a plain MLP."""
        if self._chains is not None:
            return self._chains[0].torch(obs), self._chains[1].torch(obs)
        return _torch_outputs(self.policy, obs, None)

    def value(self, levels: np.ndarray | list[float] | tuple[float, ...]) -> th.Tensor:
        """The critic's value of one measurement, shaped as SB3's ``predict_values(...)[0]`` (1,).

        A plain MLP is evaluated with its chain (the same torch operations on the same weights as
        ``predict_values``, so the same bits), without building the torch module of the copy.
        """
        if self._chains is not None:
            obs = th.as_tensor(np.asarray(levels, dtype=np.float32).reshape(1, N_VALVES), device=self._device)
            with th.no_grad():
                return self._chains[1].torch(obs)[0]
        obs = self.policy.obs_to_tensor(np.asarray(levels, dtype=np.float64))[0]
        with th.no_grad():
            return self.policy.predict_values(obs)[0]  # type: ignore[arg-type]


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
    :mod:`service.reuse.learner_process`), so both run the very same update.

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


class OnlineFineTuner:
    """PPO fine-tuning of ``model`` on transitions streamed from a live plant.

    :param model: the PPO model to fine-tune (its ``n_steps``, ``batch_size``, ``n_epochs`` etc. are used;
        trained in place by the caller in lockstep mode; otherwise a copy is trained in the learner process
        and :attr:`model` is brought up to date from it when read)
    :param lockstep: run each update in the thread that completes the rollout (reproducible)
    :param total_timesteps: the fine-tuning budget, for SB3's progress-dependent schedules (None: progress
        stays at 1, i.e. the initial learning rate and clip range)
    :param max_pending_rollouts: rollouts that may wait for the learner (besides the one it is training
        on) before new ones are dropped
    :param on_update: called after every update is published (in the learner process's receiver thread,
        or the caller's in lockstep); :attr:`model` then holds that update's weights and optimizer state,
        so it is a safe point to checkpoint it
    :param plant_id: label for logs
    :param policy_id: library id of the policy being fine-tuned (carried by the behaviour copies)
    :param n_steps: transitions per rollout (default ``model.n_steps``; a library policy trained on N
        parallel envs has ``n_steps = rollout_steps / N``, so the controller passes the rollout size)
    :param learner: the learner process to train in (shared by the plants of a controller); None starts
        one for this tuner alone, stopped by :meth:`close`. Unused in lockstep.
    :param archive_every: outside lockstep, the learner process also writes the SB3 archive (weights and
        optimizer state) after every update whose number plus ``archive_offset`` is a multiple of this,
        so :meth:`model_bytes` costs the serving process nothing then (the controller's checkpoints)
    :param archive_offset: updates done before this tuner (an adaptation resumed from a checkpoint)
    """

    def __init__(
        self,
        model: PPO,
        lockstep: bool = False,
        *,
        total_timesteps: int | None = None,
        max_pending_rollouts: int = 2,
        on_update: Callable[[UpdateReport], None] | None = None,
        plant_id: str = "",
        policy_id: int | None = None,
        n_steps: int | None = None,
        learner: LearnerProcess | None = None,
        archive_every: int | None = None,
        archive_offset: int = 0,
    ) -> None:
        if not isinstance(model.action_space, spaces.MultiBinary):
            raise ValueError(f"OnlineFineTuner needs a MultiBinary action space, got {model.action_space}")
        if max_pending_rollouts < 1:
            raise ValueError("max_pending_rollouts must be >= 1")
        self._model = model
        self.lockstep = lockstep
        self.total_timesteps = total_timesteps
        self.on_update = on_update
        self.plant_id = plant_id
        self.max_pending_rollouts = max_pending_rollouts
        self.n_steps = int(n_steps if n_steps is not None else model.n_steps)
        if self.n_steps < 1:
            raise ValueError("n_steps must be >= 1")

        self._seed = model.seed if isinstance(model.seed, int) else None
        keep_versions = max_pending_rollouts + 2
        self._lock = threading.Lock()  # guards the collection state below
        self._rollout = self._new_rollout()
        self._fill = 0
        self._episode_start = True
        self.timesteps = 0
        self.updates = 0
        self.dropped_transitions = 0
        self.last_report: UpdateReport | None = None
        self.error: BaseException | None = None
        self._closed = False
        self._abandoned = False  # closed without waiting: later updates are ignored
        self._idle = threading.Condition()
        self._in_flight = 0
        self._acknowledged = False  # the learner process has closed this tuner's channel (or died)

        self._learner: _Learner | None = None
        self._process: LearnerProcess | None = None
        self._model_lock = threading.Lock()
        self._pending_state: dict[str, Any] | None = None
        self._archive: tuple[int, bytes] | None = None  # (weights version, SB3 archive) from the learner
        if lockstep:
            self._learner = _Learner(
                model, self.n_steps, total_timesteps=total_timesteps, exact=True, seed=self._seed,
                keep_versions=keep_versions, policy_id=policy_id,
            )
            self._behaviour = self._learner.behaviour
            return
        from service.reuse.learner_process import LearnerProcess

        _prepare_model(model, self.n_steps)
        self._behaviour = BehaviourPolicy(model.policy, 0, policy_id, exact=False, seed=self._seed)
        self._owns_process = learner is None
        self._process = learner if learner is not None else LearnerProcess(name=f"ftc-learner-{plant_id}")
        config = {
            "n_steps": self.n_steps,
            "total_timesteps": total_timesteps,
            "keep_versions": keep_versions,
            "seed": self._seed,
            "policy_id": policy_id,
            "plant_id": plant_id,
            "archive_every": archive_every,
            "archive_offset": archive_offset,
        }
        archive = serialization.model_to_bytes(model)  # weights and optimizer state
        self._channel = self._process.open(self._on_learner_message, archive, config)

    def _new_rollout(self) -> _Rollout:
        n = self.n_steps
        return _Rollout(
            levels=np.zeros((n, N_VALVES), dtype=np.float64),
            actions=np.zeros((n, N_VALVES), dtype=np.float32),
            rewards=np.zeros(n, dtype=np.float64),
            episode_starts=np.zeros(n, dtype=bool),
            values=np.zeros(n, dtype=np.float32),
            log_probs=np.zeros(n, dtype=np.float32),
            versions=np.zeros(n, dtype=np.int64),
        )

    # ------------------------------------------------------------------ control path
    @property
    def model(self) -> PPO:
        """The model being fine-tuned, as of the last update published (weights, optimizer, counters).

        Outside lockstep the training happens in the learner process; the state of each update is kept as
        it arrives and loaded into this model only when it is read (checkpoints, consolidation), so
        steps do not pay for it.
        """
        if self._learner is None:
            with self._model_lock:
                state, self._pending_state = self._pending_state, None
                if state is not None:
                    load_model_state(self._model, state)
        return self._model

    def model_bytes(self) -> bytes:
        """The SB3 archive of :attr:`model` (weights and optimizer state), for a checkpoint or consolidation.

        The learner process's own archive of the last update when it wrote one (``archive_every``),
        otherwise serialized here.
        """
        archive = self._archive
        if archive is not None and archive[0] == self.version:
            return archive[1]
        return serialization.model_to_bytes(self.model)

    @property
    def version(self) -> int:
        """The weights version answering steps now."""
        return self._behaviour.version

    @property
    def behaviour(self) -> BehaviourPolicy:
        """The published (frozen) copy answering steps now; replaced, never mutated, by each update."""
        return self._behaviour

    @property
    def learner_pid(self) -> int | None:
        """Process id of the learner process (None in lockstep)."""
        return self._process.pid if self._process is not None else None

    def act(
        self,
        levels: np.ndarray | list[float] | tuple[float, ...],
        deterministic: bool = False,
        *,
        score: bool = True,
    ) -> Decision:
        """Choose valves for one measurement with the behaviour copy (never waits for the learner).

        Sampled unless ``deterministic``: a transition that PPO learns from must carry a sampled action.
        ``score=False``: a command nothing learns from (see :meth:`BehaviourPolicy.act`).
        """
        return self._behaviour.act(levels, deterministic, score=score)

    def observe(
        self,
        levels: np.ndarray | list[float] | tuple[float, ...],
        decision: Decision,
        reward: float | np.floating[Any],
        next_levels: np.ndarray | list[float] | tuple[float, ...],
        terminated: bool,
        truncated: bool,
    ) -> UpdateReport | None:
        """Store one transition; when it completes a rollout, start (or, in lockstep, run) the update.

        :param levels: the measurement ``decision`` answered
        :param decision: what :meth:`act` returned for it
        :param reward: reward of the transition (simulator.reward, as the controller computes it)
        :param next_levels: the measurement after the action (the terminal one if the episode ended)
        :param terminated: the episode ended in a terminal state (no bootstrap)
        :param truncated: the episode was cut by its time limit (bootstrap from ``next_levels``)
        :return: the update's report in lockstep mode when this transition completed a rollout, else None
        :raises RuntimeError: when the learner failed (its error is the cause) or the tuner is closed
        """
        if self.error is not None:
            raise RuntimeError("the PPO learner failed") from self.error
        if self._closed:
            raise RuntimeError("OnlineFineTuner is closed")
        rewards = np.asarray([reward])
        if truncated and not terminated:
            # Time limit: bootstrap with the value of the terminal observation, as SB3 does (issue #633).
            terminal_value = self._behaviour.value(next_levels)
            rewards[0] += self._model.gamma * terminal_value
        done = bool(terminated or truncated)

        complete: _Rollout | None = None
        with self._lock:
            rollout, i = self._rollout, self._fill
            rollout.levels[i] = levels
            rollout.actions[i] = decision.action
            rollout.rewards[i] = rewards[0]
            rollout.episode_starts[i] = self._episode_start
            rollout.values[i] = decision.value
            rollout.log_probs[i] = decision.log_prob
            rollout.versions[i] = decision.version
            self._episode_start = done
            self._fill += 1
            self.timesteps += 1
            if self._fill == self.n_steps:
                rollout.last_levels = np.asarray(next_levels, dtype=np.float64).copy()
                rollout.last_done = done
                rollout.timesteps = self.timesteps
                complete = rollout
                self._rollout = self._new_rollout()
                self._fill = 0
        if complete is None:
            return None
        if self._learner is not None:
            report = self._learner.update(complete, reevaluate=False)
            self._publish(self._learner.behaviour, report)
            return report
        self._submit(complete)
        return None

    def _submit(self, rollout: _Rollout) -> None:
        """Hand a full rollout to the learner process, or drop it when the learner is too far behind."""
        assert self._process is not None
        with self._idle:
            if self._in_flight > self.max_pending_rollouts:
                self.dropped_transitions += self.n_steps
                metrics.DROPPED_TRANSITIONS.inc(self.n_steps)
                logger.warning(
                    "learner behind: dropped a rollout of %d transitions", self.n_steps,
                    extra={"plant_id": self.plant_id},
                )
                return
            self._in_flight += 1
        if not self._process.submit(self._channel, rollout):  # the process is gone: "died" says why
            with self._idle:
                self._in_flight = max(0, self._in_flight - 1)
                self._idle.notify_all()

    def _publish(self, behaviour: BehaviourPolicy, report: UpdateReport) -> None:
        """Make ``behaviour`` answer steps (one reference assignment: atomic), count and report the update."""
        self._behaviour = behaviour
        self.updates = report.updates
        metrics.PPO_UPDATES.inc()
        self.last_report = report
        logger.debug("PPO update %d -> weights version %d", report.updates, report.version)
        if self.on_update is not None:
            self.on_update(report)

    # ------------------------------------------------------------------ learner process
    def _on_learner_message(self, kind: str, payload: Any) -> None:
        """What the learner process sent for this tuner (called in its receiver thread)."""
        if kind == "update":
            try:
                if self._abandoned or self.error is not None:
                    return
                report, state = payload
                behaviour = self._behaviour.with_weights(state["policy"], report.version)
                archive = state.pop("archive", None)
                with self._model_lock:
                    self._pending_state = state
                    self._archive = (report.version, archive) if archive is not None else None
                self._publish(behaviour, report)
            except BaseException as exc:  # noqa: BLE001 - kept and re-raised in the control thread
                logger.exception("PPO update could not be published", extra={"plant_id": self.plant_id})
                self.error = exc
            finally:
                with self._idle:
                    self._in_flight = max(0, self._in_flight - 1)
                    self._idle.notify_all()
            return
        with self._idle:
            if kind == "error" and self.error is None and not self._abandoned:
                logger.error("PPO update failed in the learner process", extra={"plant_id": self.plant_id})
                self.error = payload
            elif kind == "closed":
                self._acknowledged = True
            elif kind == "died":
                if self.error is None and not self._closed:
                    logger.error("%s", payload, extra={"plant_id": self.plant_id})
                    self.error = payload
                self._acknowledged = True
            self._in_flight = 0 if kind != "closed" else self._in_flight
            self._idle.notify_all()

    # ------------------------------------------------------------------ lifecycle
    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until every submitted rollout has been trained on; True if idle (always, in lockstep).

        A learner that failed leaves nothing in flight: this returns, and :attr:`error` says why.
        """
        with self._idle:
            return self._idle.wait_for(lambda: self._in_flight == 0, timeout=timeout)

    def join(self, timeout: float | None = None) -> bool:
        """Wait until the learner process has let go of a closed tuner; True if it has (always, in lockstep).

        After ``close(wait=False)`` an update already running in the learner process still finishes there
        (and is ignored); the acknowledgement comes after it.
        """
        if self._process is None:
            return True
        with self._idle:
            return self._idle.wait_for(lambda: self._acknowledged, timeout=timeout)

    @property
    def pending_rollouts(self) -> int:
        """Rollouts submitted to the learner and not yet trained on."""
        return self._in_flight

    @property
    def rollout_fill(self) -> int:
        """Transitions in the rollout being collected."""
        return self._fill

    def close(self, wait: bool = True, timeout: float | None = None) -> None:
        """Stop learning; a partial rollout is discarded.

        :param wait: let the learner finish the rollouts already submitted (their updates are published
            and reported) and wait for it to let go of this tuner; ``False`` discards what is queued and
            returns at once: an update already running finishes in the learner process, but nothing more
            is published or reported
        :param timeout: longest wait, when ``wait``
        """
        if self._closed:
            return
        self._closed = True
        if self._process is None:
            return
        if not wait:
            self._abandoned = True
            with self._idle:
                self._in_flight = 0
                self._idle.notify_all()
        self._process.close_channel(self._channel, discard=not wait)
        if wait:
            self.join(timeout)
        if self._owns_process:
            self._process.stop(timeout=timeout if wait else 0.0)

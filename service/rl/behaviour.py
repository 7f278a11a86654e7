"""The behaviour copy: a frozen policy network that answers every control step.

:class:`BehaviourPolicy` samples the valves (or takes each valve's mode for the deterministic action)
and keeps the critic's value and the action's log-probability, as PPO needs them. In its exact mode it runs
SB3's torch operations (bit-identical to ``policy.forward``, for lockstep runs); otherwise a numpy copy of
the small MLP answers in a few tens of microseconds. A copy is never mutated: each PPO update makes a new
one with the next *weights version* (see :mod:`service.rl.online`).
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor
from torch import nn
from torch.nn import functional as F

from simulator.plant import N_VALVES

logger = logging.getLogger(__name__)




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



"""Scorers: rank library candidates on the buffer M collected after a fault (method.md, "Scorers").

Every scorer maps ``(candidates, buffer) -> ScoreResult(scores, diagnostics)``, one score per
candidate, higher is better. Scorers are registered by name in :data:`SCORERS`; adding one is a single
subclass of :class:`Scorer` decorated with :func:`register_scorer`. The ``twin`` scorer lives in
:mod:`service.reuse.twin_scorer` and is registered when :mod:`service.reuse` is imported (which any
import of this module does first), so :func:`get_scorer` always knows it.

Candidates are PPO policies or rules (:class:`Candidate` ``kind``); the paper's two scorers below need
action probabilities, so they raise ValueError for a rule.

All candidates are evaluated in one torch no-grad pass: :class:`PolicyStack` stacks the candidates'
actor and critic weights (``(C, out, in)`` tensors) and runs batched matrix products, so scoring
1,000 candidates on a 500-step buffer is a handful of ``bmm`` calls. Candidates whose networks do not
share one layout fall back to one forward pass each (same numbers, slower).

For the MultiBinary(6) valve action, SB3's policy head gives six Bernoulli logits; the probability of a
commanded valve pattern is the product of the six Bernoulli probabilities (the log-probability the sum
of their logs).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn
from torch.nn import functional as F

from service.reuse.buffer import TransitionBuffer
from service.rl import kernel
from service.rl.ppo import GAMMA

#: What a candidate is: a PPO policy (stored or the extant) or a rule (service/reuse/rules.py).
CANDIDATE_KINDS = ("policy", "rule")


@dataclass(frozen=True)
class Candidate:
    """A controller offered to the scorer.

    ``kind`` "policy": ``policy`` is an SB3 PPO model or ``ActorCriticPolicy``; ``policy_id`` is its
    library id, None for one not stored (e.g. the extant). ``kind`` "rule": ``policy`` is a rule with
    ``act(levels (N, 6)) -> valves (N, 6)`` (all valves closed, MPC on the twin); a rule is never a
    library policy, so its ``policy_id`` is None. Only scorers that roll controllers out (``twin``)
    score rules; the paper's scorers need action probabilities and refuse them.
    """

    policy_id: int | None
    policy: Any
    name: str
    kind: str = "policy"

    def __post_init__(self) -> None:
        if self.kind not in CANDIDATE_KINDS:
            raise ValueError(f"candidate kind must be one of {CANDIDATE_KINDS}, got {self.kind!r}")
        if self.kind == "rule":
            if self.policy_id is not None:
                raise ValueError(f"rule candidate {self.name!r} cannot have a policy id ({self.policy_id})")
            if not callable(getattr(self.policy, "act", None)):
                raise ValueError(f"rule candidate {self.name!r} has no act(levels) method")

    @property
    def is_rule(self) -> bool:
        """True for a rule (no network, no library id)."""
        return self.kind == "rule"


@dataclass
class ScoreResult:
    """One score per candidate (in the candidates' order) and what the scorer wants to show about it.

    ``intervals``, when the scorer gives them, holds one ``(low, high)`` per candidate around its
    score (the ``twin`` scorer: its confidence interval of the predicted return, the score being the
    lower end); None for scorers without one (the paper's). ``per_start``, when given (the ``twin``
    scorer), holds each candidate's predicted return from each of its roll-outs' start states (the mean
    over the posterior plants), the same starts for every candidate, so that two candidates can be
    compared start by start (the gate's paired evidence, :class:`~service.control.pipeline.GateStage`).
    """

    scores: list[float]
    diagnostics: dict[str, Any] = field(default_factory=dict)
    intervals: list[tuple[float, float]] | None = None
    per_start: list[list[float]] | None = None

    def best_index(self) -> int:
        """Index of the highest-scoring candidate (the first one on ties)."""
        return int(np.argmax(self.scores))


def as_policy(policy_or_model: Any) -> ActorCriticPolicy:
    """The ActorCriticPolicy of an SB3 PPO model, or the policy itself."""
    policy = getattr(policy_or_model, "policy", policy_or_model)
    if not isinstance(policy, ActorCriticPolicy):
        kind = type(policy_or_model).__name__
        raise TypeError(f"expected an SB3 ActorCriticPolicy or PPO model, got {kind}")
    if not isinstance(policy.action_space, spaces.MultiBinary):
        raise ValueError(f"policy action space must be MultiBinary (valves), got {policy.action_space}")
    return policy


def _layer_signature(net: nn.Module) -> tuple:
    """Module types and weight shapes of a Sequential (what must agree for weights to be stacked)."""
    modules = list(net) if isinstance(net, nn.Sequential) else [net]
    return tuple(
        (type(m).__name__, tuple(m.weight.shape) if isinstance(m, nn.Linear) else ()) for m in modules
    )


def _stackable(policy: ActorCriticPolicy) -> bool:
    extractor = policy.mlp_extractor
    return (
        isinstance(getattr(extractor, "policy_net", None), nn.Sequential)
        and isinstance(getattr(extractor, "value_net", None), nn.Sequential)
        and isinstance(policy.action_net, nn.Linear)
        and isinstance(policy.value_net, nn.Linear)
        and type(policy.features_extractor).__name__ == "FlattenExtractor"
        and all(
            isinstance(m, nn.Linear) or not list(m.parameters())
            for m in list(extractor.policy_net) + list(extractor.value_net)
        )
    )


class _StackedMLP:
    """Weights of C same-shaped Sequentials (Linear + parameter-free activations) stacked on axis 0,
    evaluated with the batched kernel (:func:`service.rl.kernel.linear`)."""

    def __init__(self, nets: Sequence[nn.Module]) -> None:
        self.steps: list[tuple[torch.Tensor, torch.Tensor] | nn.Module] = []
        first = list(nets[0]) if isinstance(nets[0], nn.Sequential) else [nets[0]]
        columns = [list(n) if isinstance(n, nn.Sequential) else [n] for n in nets]
        for k, module in enumerate(first):
            if isinstance(module, nn.Linear):
                weight = torch.stack([c[k].weight.detach() for c in columns])  # (C, out, in)
                bias = torch.stack([c[k].bias.detach() for c in columns])  # (C, out)
                self.steps.append((weight, bias))
            else:
                self.steps.append(module)

    def __call__(self, x: torch.Tensor, rows: slice = slice(None)) -> torch.Tensor:
        """``x`` (T, in) shared, or (C, T, in) per candidate -> (C, T, out) for the candidates ``rows``."""
        for step in self.steps:
            if isinstance(step, tuple):
                x = kernel.linear(x, step[0][rows], step[1][rows])
            elif isinstance(step, nn.Tanh):
                x = x.tanh_()  # in place: the activations are the largest tensors here
            elif isinstance(step, nn.ReLU):
                x = x.relu_()
            else:
                x = step(x)
        return x


class PolicyStack:
    """Batched evaluation of C policies' valve probabilities, action log-probabilities and values."""

    CHUNK = 32

    def __init__(self, policies: Sequence[Any]) -> None:
        if not policies:
            raise ValueError("no candidates to evaluate")
        self.policies = [as_policy(p) for p in policies]
        self.batched = all(_stackable(p) for p in self.policies) and (
            len(
                {
                    (
                        _layer_signature(p.mlp_extractor.policy_net),
                        _layer_signature(p.mlp_extractor.value_net),
                        _layer_signature(p.action_net),
                        _layer_signature(p.value_net),
                    )
                    for p in self.policies
                }
            )
            == 1
        )
        if self.batched:
            with torch.no_grad():
                self._actor = _StackedMLP([p.mlp_extractor.policy_net for p in self.policies])
                self._action = _StackedMLP([p.action_net for p in self.policies])
                self._critic = _StackedMLP([p.mlp_extractor.value_net for p in self.policies])
                self._value = _StackedMLP([p.value_net for p in self.policies])

    def __len__(self) -> int:
        return len(self.policies)

    def _chunks(self) -> list[slice]:
        # Candidates in groups of CHUNK keep the (group, T, 96) activations in cache.
        return [slice(i, i + self.CHUNK) for i in range(0, len(self.policies), self.CHUNK)]

    @staticmethod
    def _obs(levels: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(levels, dtype=np.float32).reshape(-1, 6))

    @torch.no_grad()
    def logits(self, levels: np.ndarray) -> torch.Tensor:
        """Bernoulli logits of opening each valve, (C, T, 6)."""
        obs = self._obs(levels)
        if self.batched:
            return torch.cat([self._action(self._actor(obs, rows), rows) for rows in self._chunks()])
        out = []
        for policy in self.policies:
            latent = policy.mlp_extractor.forward_actor(policy.extract_features(obs))
            out.append(policy.action_net(latent))
        return torch.stack(out)

    @torch.no_grad()
    def probabilities_each(self, levels: np.ndarray) -> torch.Tensor:
        """Probability each policy opens each valve in its own states: ``levels`` (C, T, 6), one block of
        states per policy (a roll-out of C policies side by side), -> (C, T, 6) float32, as SB3's
        ``get_distribution(obs).distribution.probs`` gives them one policy at a time."""
        obs = torch.as_tensor(np.asarray(levels, dtype=np.float32).reshape(len(self.policies), -1, 6))
        if self.batched:
            logits = torch.cat([self._action(self._actor(obs[rows], rows), rows) for rows in self._chunks()])
            return torch.sigmoid(logits)
        return torch.stack([policy.get_distribution(o).distribution.probs for policy, o in
                            zip(self.policies, obs, strict=True)])

    @torch.no_grad()
    def open_probabilities(self, levels: np.ndarray) -> np.ndarray:
        """Probability each policy opens each valve in each state, (C, T, 6)."""
        return torch.sigmoid(self.logits(levels)).double().numpy()

    @torch.no_grad()
    def action_log_probs(self, levels: np.ndarray, valves: np.ndarray) -> np.ndarray:
        """log pi_c(u_t | x_t) of the given valve patterns, (C, T): sum of six Bernoulli log-probs."""
        logits = self.logits(levels).double()
        actions = torch.as_tensor(np.asarray(valves, dtype=np.float64).reshape(-1, 6))
        per_valve = actions * F.logsigmoid(logits) + (1.0 - actions) * F.logsigmoid(-logits)
        return per_valve.sum(dim=-1).numpy()

    @torch.no_grad()
    def values(self, levels: np.ndarray) -> np.ndarray:
        """Each candidate's own critic V_c(x_t), (C, T)."""
        obs = self._obs(levels)
        if self.batched:
            values = [self._value(self._critic(obs, rows), rows) for rows in self._chunks()]
            return torch.cat(values).squeeze(-1).double().numpy()
        out = [policy.predict_values(obs).squeeze(-1) for policy in self.policies]
        return torch.stack(out).double().numpy()


class Scorer:
    """Base class: subclasses set ``name`` and implement :meth:`score`."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""

    def score(self, candidates: Sequence[Candidate], buffer: TransitionBuffer) -> ScoreResult:
        """One score per candidate on ``buffer`` (higher is better)."""
        raise NotImplementedError

    @staticmethod
    def _check(candidates: Sequence[Candidate], buffer: TransitionBuffer) -> None:
        if not candidates:
            raise ValueError("no candidates to score")
        if len(buffer) == 0:
            raise ValueError("the buffer is empty: nothing to score on")


SCORERS: dict[str, type[Scorer]] = {}


def register_scorer(cls: type[Scorer]) -> type[Scorer]:
    """Class decorator: make a scorer available by its ``name``."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} has no name")
    SCORERS[cls.name] = cls
    return cls


def get_scorer(name: str, **options: Any) -> Scorer:
    """An instance of the scorer registered as ``name``; ValueError naming the known ones otherwise."""
    try:
        cls = SCORERS[name]
    except KeyError:
        raise ValueError(f"unknown scorer {name!r}; known scorers: {', '.join(sorted(SCORERS))}") from None
    return cls(**options)


def refuse_rules(candidates: Sequence[Candidate], what: str) -> None:
    """ValueError naming the rule candidates, for a scorer (``what``) that can only score PPO policies."""
    rules = [c.name for c in candidates if c.is_rule]
    if rules:
        raise ValueError(
            f"{what} scores PPO policies only (it needs their action probabilities); rule candidate(s) "
            f"{', '.join(rules)} can be scored by the twin scorer"
        )


def _diagnostics(
    candidates: Sequence[Candidate], started: float, **per_candidate: np.ndarray
) -> dict[str, Any]:
    return {
        "candidates": [
            {"policy_id": c.policy_id, "name": c.name, **{k: float(v[i]) for k, v in per_candidate.items()}}
            for i, c in enumerate(candidates)
        ],
        "seconds": time.perf_counter() - started,
    }


def _stack_and_buffered_action_probs(
    candidates: Sequence[Candidate], buffer: TransitionBuffer
) -> tuple[PolicyStack, np.ndarray]:
    """The candidates' stacked networks and pi_l(u_t | x_t), shape (candidates, T): what every
    equation-3 scorer weighs."""
    stack = PolicyStack([c.policy for c in candidates])
    return stack, np.exp(stack.action_log_probs(buffer.levels, buffer.valves))


@register_scorer
class SeedCriticScorer(Scorer):
    """Equation 3 as the paper writes it: ``S_l = sum_t V_l(x_t) * pi_l(u_t | x_t)``.

    ``V_l`` is the candidate's own PPO critic, ``pi_l(u_t|x_t)`` the probability it gives the buffered
    valve pattern.
    """

    name = "seed-critic"
    description = "sum over the buffer of the candidate's value times its probability of the buffered valves"

    def score(self, candidates: Sequence[Candidate], buffer: TransitionBuffer) -> ScoreResult:
        self._check(candidates, buffer)
        refuse_rules(candidates, f"the {self.name} scorer")
        started = time.perf_counter()
        stack, probs = _stack_and_buffered_action_probs(candidates, buffer)
        values = stack.values(buffer.levels)
        scores = (values * probs).sum(axis=1)
        return ScoreResult(
            scores=[float(s) for s in scores],
            diagnostics=_diagnostics(
                candidates, started, mean_action_prob=probs.mean(axis=1), mean_value=values.mean(axis=1)
            ),
        )


@register_scorer
class SeedReturnScorer(Scorer):
    """Equation 3 as the authors' code computed it: ``S_l = sum_t pi_l(u_t | x_t) * G_{t+1}``.

    ``G`` is the buffer's own discounted Monte-Carlo return (gamma 0.99, reset at episode ends), the same
    for every candidate; only the candidates' probabilities of the buffered actions tell them apart.
    """

    name = "seed-return"
    description = "sum over the buffer of the candidate's probability of the buffered valves times the return"

    def __init__(self, gamma: float = GAMMA) -> None:
        self.gamma = gamma

    def score(self, candidates: Sequence[Candidate], buffer: TransitionBuffer) -> ScoreResult:
        self._check(candidates, buffer)
        refuse_rules(candidates, f"the {self.name} scorer")
        started = time.perf_counter()
        _, probs = _stack_and_buffered_action_probs(candidates, buffer)
        returns = buffer.discounted_returns(self.gamma)
        scores = probs @ returns
        diagnostics = _diagnostics(candidates, started, mean_action_prob=probs.mean(axis=1))
        diagnostics["mean_return"] = float(returns.mean())
        return ScoreResult(scores=[float(s) for s in scores], diagnostics=diagnostics)



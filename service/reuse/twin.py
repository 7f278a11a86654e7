"""The twin: the batched plant with identified (or known) parameters, for rolling out controllers.

A :class:`Twin` holds S plants (posterior samples of an identification, or one perfect plant of a known
fault) and rolls out C controllers from K start states on every plant at once: all C x S x K episodes
advance in one :func:`~simulator.plant.step_batch` call per time step, and the PPO actors are
evaluated together once per step, each on its own S x K rows (torch, no grad; the stacked weights of
:class:`~service.reuse.scorers.PolicyStack`, one batched product per layer instead of an SB3 forward pass
per policy, which was most of a ranking's cost). Episodes follow the environment's rules
(simulator/episode.py): the reward of simulator/reward.py with each plant's own parameters, termination
after a step that leaves a wing's summed level below 0.01 m, truncation at ``horizon`` steps.

Controllers are SB3 PPO models or their ``ActorCriticPolicy``, or rules with
``act(levels (N, 6)) -> valves (N, 6)`` (:mod:`service.reuse.rules`). A PPO policy flies its
deterministic action by default (each valve open when its Bernoulli probability exceeds 0.5, as
``predict(deterministic=True)``); with ``policy_actions="sampled"`` its valves are drawn from its
Bernoulli distribution (each open with probability sigmoid(logit), as SB3 samples a MultiBinary action
and as live fine-tuning flies it). A rule that also has ``probabilities(levels) -> (N, 6)`` (a policy in
another form, :class:`~service.control.rehearsal.StateDictActor`) is a policy too when sampled. The
draws are common random numbers: one seeded stream of uniforms (K, 6) per step, shared by every
candidate and every plant (valve open when its uniform is below its probability), so a sampled return is
a function of the seed, and candidates and plants are compared on the same draws.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from simulator.episode import MAX_EPISODE_STEPS, wings_empty
from simulator.faults import parse_fault
from simulator.plant import N_TANKS, BatchParams, PlantParams, step_batch
from simulator.reward import compute_reward

#: how a PPO policy's valves are chosen in a roll-out: its deterministic action, or drawn from it
POLICY_ACTIONS = ("deterministic", "sampled")
#: what a roll-out's score measures: the episode return, or the reward rate (per step, times the horizon)
OBJECTIVES = ("return", "rate")
#: the stream (beside the seed) of the sampled valves' uniforms
_ACTION_STREAM = 7_919

if TYPE_CHECKING:
    from service.reuse.identification import Identification


def start_levels(seeds: Sequence[int]) -> np.ndarray:
    """The reset levels (K, 6) of FuelTanks-v0 episodes seeded ``seeds`` (no sensor noise)."""
    from simulator.env import FuelTanksEnv

    env = FuelTanksEnv()
    return np.stack([np.asarray(env.reset(seed=int(s))[0], dtype=np.float64) for s in seeds])


def _actor(controller: Any) -> Any | None:
    """The ActorCriticPolicy of a PPO model or policy, or None for a rule."""
    policy = getattr(controller, "policy", controller)
    return policy if hasattr(policy, "get_distribution") else None


def _probabilities(policy: Any, levels: np.ndarray) -> Any:
    """The valve-open probabilities (torch, N x 6) of an ActorCriticPolicy for levels (N, 6)."""
    import torch

    with torch.no_grad():
        obs = torch.as_tensor(levels, dtype=torch.float32, device=policy.device)
        return policy.get_distribution(obs).distribution.probs


def _act(controller: Any, levels: np.ndarray, uniforms: np.ndarray | None = None) -> np.ndarray:
    """Valves (N, 6) of one controller for levels (N, 6): a policy's deterministic action, or, given
    ``uniforms`` (N, 6), each valve open where its uniform is below its probability (rules ignore them)."""
    policy = _actor(controller)
    if policy is None:
        sampler = getattr(controller, "probabilities", None)
        if uniforms is not None and callable(sampler):
            probs = np.asarray(sampler(levels), dtype=np.float64).reshape(-1, N_TANKS)
            return (uniforms < probs).astype(np.int8)
        return np.asarray(controller.act(levels), dtype=np.int8).reshape(-1, N_TANKS)
    probs = _probabilities(policy, levels)
    if uniforms is not None:
        sampled = uniforms < probs.cpu().numpy().astype(np.float64).reshape(-1, N_TANKS)
        return sampled.astype(np.int8)
    return (probs > 0.5).cpu().numpy().astype(np.int8).reshape(-1, N_TANKS)


def _policy_stack(controllers: Sequence[Any]) -> tuple[list[int], Any]:
    """The indices of the SB3 PPO policies among ``controllers`` and a
    :class:`~service.reuse.scorers.PolicyStack` of them that evaluates them all in one batched pass
    (([], None) when fewer than two, or when their networks do not share a layout: then each is
    evaluated on its own, with the same numbers)."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    from service.reuse.scorers import PolicyStack

    indices = [i for i, controller in enumerate(controllers)
               if isinstance(_actor(controller), ActorCriticPolicy)]
    if len(indices) < 2:
        return [], None
    try:
        stack = PolicyStack([_actor(controllers[i]) for i in indices])
    except (TypeError, ValueError):  # not a valve policy: the one-at-a-time path says why
        return [], None
    return (indices, stack) if stack.batched else ([], None)


class Twin:
    """S plants that roll out controllers together.

    :param params: the plants (posterior samples, or one known plant); all share g and dt
    """

    def __init__(self, params: Sequence[PlantParams]) -> None:
        if len(params) == 0:
            raise ValueError("a twin needs at least one plant")
        self.params = list(params)
        self._stacked = BatchParams.stack(self.params)

    @property
    def samples(self) -> int:
        """S, the number of plants."""
        return len(self.params)

    @classmethod
    def from_fault(cls, fault: object) -> Twin:
        """A perfect twin: the one plant of a known fault (anything ``parse_fault`` takes)."""
        return cls([parse_fault(fault).apply()])

    @classmethod
    def from_identification(cls, identification: Identification, samples: int = 16, seed: int = 0) -> Twin:
        """A twin of ``samples`` posterior draws of ``identification`` (``samples=0``: the point estimate)."""
        if samples == 0:
            return cls([identification.params])
        return cls(identification.posterior_params(samples, seed=seed))

    def returns(
        self, controllers: Sequence[Any], start_levels: np.ndarray, horizon: int = MAX_EPISODE_STEPS,
        *, policy_actions: str = "deterministic", seed: int = 0, objective: str = "return",
    ) -> np.ndarray:
        """Undiscounted episode returns (C, S, K) of each controller on each plant from each start.

        :param controllers: C PPO models / policies or rules
        :param start_levels: (K, 6) initial levels within [0, H]
        :param horizon: truncation (steps)
        :param policy_actions: ``"deterministic"`` or ``"sampled"`` (see the module docstring)
        :param seed: seeds the sampled valves' uniforms (unused when deterministic)
        :param objective: ``"return"``: the episode's return (no reward after it ends early); ``"rate"``:
            its reward per step over the steps it lasted, times ``horizon``. A live plant starts a new
            episode when one ends early, so over a long budget what a controller earns is its reward rate:
            of two controllers with the same episode return, the one whose episodes end sooner earns more
            (docs/results: MPC's episodes of a composite fault ended 30 steps before a library policy's,
            at the same return, and it earned 12 % more per live step)
        """
        if policy_actions not in POLICY_ACTIONS:
            known = ", ".join(POLICY_ACTIONS)
            raise ValueError(f"policy_actions must be one of {known}, got {policy_actions!r}")
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
        starts = np.asarray(start_levels, dtype=np.float64).reshape(-1, N_TANKS)
        c, s, k = len(controllers), self.samples, starts.shape[0]
        if c == 0:
            return np.zeros((0, s, k))
        per = s * k
        plant_of_row = np.tile(np.repeat(np.arange(s), k), c)
        params = self._stacked.take(plant_of_row)
        x = np.tile(starts, (c * s, 1))
        alive = np.ones(c * per, dtype=bool)
        total = np.zeros(c * per)
        lasted = np.zeros(c * per)
        valves = np.zeros((c * per, N_TANKS), dtype=np.int8)
        rng = np.random.default_rng([int(seed), _ACTION_STREAM]) if policy_actions == "sampled" else None
        uniforms = None
        stacked, stack = _policy_stack(controllers)
        in_stack = set(stacked)
        others = [i for i in range(c) if i not in in_stack]
        by_policy = valves.reshape(c, per, N_TANKS)  # a view: writes land in valves
        for _ in range(horizon):
            if rng is not None:  # one draw per start and valve, shared by every plant and candidate
                uniforms = np.tile(rng.random((k, N_TANKS)), (s, 1))
            if stack is not None:  # every PPO policy in one batched forward pass
                probs = stack.probabilities_each(x.reshape(c, per, N_TANKS)[stacked]).numpy()
                if uniforms is None:
                    by_policy[stacked] = probs > 0.5
                else:
                    by_policy[stacked] = uniforms[None] < probs.astype(np.float64)
            for i in others:
                rows = slice(i * per, (i + 1) * per)
                if alive[rows].any():  # a rule whose episodes all ended is not asked (MPC's plans are costly)
                    valves[rows] = _act(controllers[i], x[rows], uniforms)
            out = step_batch(x, valves, params)
            reward, _ = compute_reward(out.levels, valves, out.supplied, params)
            total += np.where(alive, reward, 0.0)
            lasted += alive
            x = np.where(alive[:, None], out.levels, x)
            alive &= ~wings_empty(x)
            if not alive.any():
                break
        if objective == "rate":
            total = total / np.maximum(lasted, 1.0) * horizon
        return total.reshape(c, s, k)

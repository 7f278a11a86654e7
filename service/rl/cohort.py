"""A cohort of independent PPO learners advanced in lockstep: many runs for the price of a few.

:class:`PPOCohort` runs R PPO learners at once (:class:`CohortRun`: a fault, a seed and optional starting
weights). Each run keeps its own weights, Adam moments, plants, random streams, rollout and minibatch
order; only the arithmetic is shared, as batched matrix products over a leading run axis, over one
:class:`~simulator.vector.PlantBatch` of ``R * n_envs`` plants. Library training and the experiments use
it by default (docs/training.md; throughput in docs/performance.md).

It is the one PPO configuration (:data:`service.rl.ppo.PPO_CONFIG`) and SB3's PPO algorithm, written
out once for a run axis; tests/rl/test_cohort.py checks one update against SB3's own ``PPO.train()``
on the same rollout and minibatch order. Per run, as in SB3's ``collect_rollouts`` and ``train``:

- actions are sampled from the actor's Bernoulli valves; a time-limit truncation adds
  ``gamma * V(terminal levels)`` to the reward (SB3 issue #633); rewards are scaled by ``reward_scale``;
- returns and advantages are SB3's ``compute_returns_and_advantage`` (GAE with ``gae_lambda``);
- ``n_epochs`` passes over a fresh permutation of the rollout (flattened plant-major, as SB3's
  ``swap_and_flatten``) in minibatches of ``batch_size``; advantages normalised per minibatch (unbiased
  std + 1e-8); clipped surrogate, unclipped value MSE, entropy bonus; the gradient norm clipped *per run*
  to ``max_grad_norm``; Adam (eps 1e-5), which is elementwise, so one optimiser over the stacked weights
  is R independent ones.

What differs from R separate SB3 runs is only where random numbers come from: each run draws its action
samples, minibatch orders and fresh initial weights from its own generators, seeded from the run's seed,
so a run's result does not depend on which other runs share its cohort (up to float rounding of the
batched products). A policy leaves the cohort as an ordinary SB3 ``PPO`` (:meth:`PPOCohort.to_sb3`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from service.rl import kernel
from service.rl.ppo import PPO_CONFIG, make_ppo
from simulator.episode import MAX_EPISODE_STEPS
from simulator.faults import Fault, parse_fault
from simulator.plant import N_VALVES, PlantParams
from simulator.vector import PlantBatch

#: SB3 state-dict names of the actor (``pi``) and critic (``vf``) layers, input to output.
ACTOR_LAYERS = ("mlp_extractor.policy_net.0", "mlp_extractor.policy_net.2", "action_net")
CRITIC_LAYERS = ("mlp_extractor.value_net.0", "mlp_extractor.value_net.2", "value_net")
#: Stream labels mixed into a run's seed, so its action samples, minibatch orders and initial weights
#: are independent streams.
_ACTIONS, _MINIBATCHES, _WEIGHTS = 1, 2, 3


@dataclass
class CohortRun:
    """One learner of a cohort: the fault its plants carry, its seed, and the weights it starts from.

    ``weights`` is an SB3 policy state dict (tensors or arrays); None starts from a fresh initialisation
    as SB3 builds it (orthogonal, gains sqrt(2) / 0.01 / 1, zero biases) with the "closed by default"
    prior of the configuration. Plant i of the run is seeded ``seed + i``, exactly as
    ``FuelTanksVecEnv(n_envs, faults=fault, seed=seed)``.

    ``plant_params`` (optional) gives each plant of the run its own parameters: one entry per plant (the
    cohort's ``n_envs``), a :class:`~simulator.plant.PlantParams` (a posterior draw of an
    identification, say) or anything :func:`~simulator.faults.parse_fault` takes. Plant i then runs with
    entry i for the whole of training, resets included, instead of ``fault``'s parameters; ``fault``
    stays the run's label (:meth:`PPOCohort.to_sb3`, and :meth:`PPOCohort.evaluate`'s default).
    """

    fault: Any
    seed: int
    weights: dict[str, Any] | None = None
    plant_params: Sequence[Any] | None = None
    fault_obj: Fault = field(init=False)

    def __post_init__(self) -> None:
        self.fault_obj = parse_fault(self.fault)
        if self.plant_params is not None:
            self.plant_params = [p if isinstance(p, PlantParams) else parse_fault(p).apply()
                                 for p in self.plant_params]


@dataclass
class CohortRollout:
    """One rollout of every run: arrays ``(R, n_steps, n_envs, ...)``, float32 like SB3's buffer."""

    levels: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    episode_starts: torch.Tensor
    values: torch.Tensor
    log_probs: torch.Tensor
    last_values: torch.Tensor
    last_dones: torch.Tensor
    returns: torch.Tensor | None = None
    advantages: torch.Tensor | None = None


def random_stream(seed: int, label: int) -> np.random.Generator:
    """An independent generator for stream ``label`` of the run seeded ``seed``."""
    return np.random.default_rng([int(seed) % (2**63), label])


def fresh_weights(
    seed: int, hidden: Sequence[int], open_probability: float | None
) -> dict[str, torch.Tensor]:
    """An SB3-shaped initial state dict: orthogonal weights (gain sqrt(2), 0.01 for the valves, 1 for the
    value), zero biases, the valves' bias at logit(``open_probability``) when given."""
    generator = torch.Generator().manual_seed(int(seed) % (2**63))
    sizes = [N_VALVES, *hidden]
    weights: dict[str, torch.Tensor] = {}
    for layers, out_size, head_gain in ((ACTOR_LAYERS, N_VALVES, 0.01), (CRITIC_LAYERS, 1, 1.0)):
        dims = [*sizes, out_size]
        for k, name in enumerate(layers):
            weight = torch.empty(dims[k + 1], dims[k])
            gain = head_gain if k == len(layers) - 1 else math.sqrt(2.0)
            torch.nn.init.orthogonal_(weight, gain=gain, generator=generator)
            weights[f"{name}.weight"] = weight
            weights[f"{name}.bias"] = torch.zeros(dims[k + 1])
    if open_probability is not None:
        if not 0.0 < open_probability < 1.0:
            raise ValueError(f"initial_open_probability must be in (0, 1), got {open_probability}")
        weights["action_net.bias"].fill_(math.log(open_probability / (1.0 - open_probability)))
    return weights


class PPOCohort:
    """R PPO learners on their own plants, stepped and updated together (see the module docstring).

    :param runs: the learners
    :param config: overrides of :data:`service.rl.ppo.PPO_CONFIG`
    :param n_envs: plants per run (default the configuration's ``n_envs``); a rollout is
        ``rollout_steps // n_envs`` steps of each
    :param max_episode_steps: the plants' time limit (the environment's 300)
    :param sensor_noise: standard deviation (m) of every plant's level sensors: the runs observe the
        readings, the plants reward the true levels (:class:`~simulator.vector.PlantBatch`)
    """

    def __init__(self, runs: Sequence[CohortRun], config: dict[str, Any] | None = None,
                 n_envs: int | None = None, max_episode_steps: int = MAX_EPISODE_STEPS,
                 sensor_noise: float = 0.0) -> None:
        if not runs:
            raise ValueError("a cohort needs at least one run")
        unknown = set(config or {}) - set(PPO_CONFIG)
        if unknown:
            raise ValueError(f"unknown PPO settings {sorted(unknown)}; known: {sorted(PPO_CONFIG)}")
        self.config = {**PPO_CONFIG, **(config or {})}
        if self.config["activation"] != "tanh":
            raise ValueError("the cohort implements the configuration's tanh networks only")
        if list(self.config["net_arch"]["pi"]) != list(self.config["net_arch"]["vf"]):
            raise ValueError("the cohort needs the same hidden sizes for actor and critic")
        self.runs = list(runs)
        self.n_runs = len(self.runs)
        self.n_envs = int(n_envs or self.config["n_envs"])
        self.n_steps = max(1, int(self.config["rollout_steps"]) // self.n_envs)
        self.batch_size = min(int(self.config["batch_size"]), self.n_steps * self.n_envs)
        self.gamma = float(self.config["gamma"])
        hidden = list(self.config["net_arch"]["pi"])
        states = []
        for run in self.runs:
            if run.weights is None:
                states.append(fresh_weights(run.seed + 7919 * _WEIGHTS, hidden,
                                            self.config["initial_open_probability"]))
            else:
                states.append({k: torch.as_tensor(np.asarray(v), dtype=torch.float32)
                               for k, v in run.weights.items()})
        self.names = [f"{layer}.{kind}" for layer in ACTOR_LAYERS + CRITIC_LAYERS
                      for kind in ("weight", "bias")]
        self.params: dict[str, torch.Tensor] = {
            name: torch.stack([state[name] for state in states]).contiguous().requires_grad_(True)
            for name in self.names
        }
        self.optimizer = torch.optim.Adam(list(self.params.values()), lr=float(self.config["learning_rate"]),
                                          eps=1e-5)
        self.action_rngs = [random_stream(run.seed, _ACTIONS) for run in self.runs]
        self.minibatch_rngs = [random_stream(run.seed, _MINIBATCHES) for run in self.runs]
        faults = [run.fault_obj for run in self.runs for _ in range(self.n_envs)]
        self.plants = PlantBatch(self.n_runs * self.n_envs, faults, max_episode_steps, sensor_noise)
        for r, run in enumerate(self.runs):
            if run.plant_params is None:
                continue
            if len(run.plant_params) != self.n_envs:
                raise ValueError(f"run {r}: plant_params must hold one entry per plant ({self.n_envs}), "
                                 f"got {len(run.plant_params)}")
            for i, params in enumerate(run.plant_params):  # kept across resets: no fault override
                self.plants.params.set_row(r * self.n_envs + i, params)
        self.num_timesteps = 0  # environment steps per run
        self.updates = 0
        self._last_levels: np.ndarray | None = None
        self._last_dones = np.ones(self.n_runs * self.n_envs, dtype=bool)
        #: runs that a fixed controller flies from now on (a live gate's rollback): ``fixed[r]`` maps the
        #: run's levels (n_envs, 6) to its valves (n_envs, 6). Their samples are still drawn, so their
        #: streams stay in step, and their weights still take updates, but those weights no longer fly.
        self.fixed: dict[int, Callable[[np.ndarray], np.ndarray]] = {}

    # ------------------------------------------------------------------ networks
    def _mlp(self, layers: Sequence[str], x: torch.Tensor) -> torch.Tensor:
        """``x`` (R, B, 6) through one of the two networks (the batched kernel; tanh between layers)."""
        return kernel.forward(kernel.layers_of(self.params, layers), x)

    def logits(self, levels: torch.Tensor) -> torch.Tensor:
        """Valve logits ``(R, B, 6)`` of each run's actor."""
        return self._mlp(ACTOR_LAYERS, levels)

    def values(self, levels: torch.Tensor) -> torch.Tensor:
        """Critic values ``(R, B)``."""
        return self._mlp(CRITIC_LAYERS, levels).squeeze(-1)

    def _by_run(self, levels: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(levels, dtype=np.float32).reshape(self.n_runs, -1, N_VALVES))

    # ------------------------------------------------------------------ environment
    def reset(self, state: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Seed and reset every plant (plant i of run r from ``seed_r + i``), or continue from ``state``
        = (levels, dones) that :meth:`state` returned after another phase on the same plants."""
        if state is not None:
            levels, dones = state
            self._last_levels = np.array(levels, dtype=np.float64)
            self._last_dones = np.array(dones, dtype=bool)
            return
        for r, run in enumerate(self.runs):
            for i in range(self.n_envs):
                self.plants.seed(r * self.n_envs + i, run.seed + i)
        self.plants.reset_rows(range(self.plants.n))
        self._last_levels = self.plants.measured.copy()  # the readings (the levels without noise)
        self._last_dones = np.ones(self.plants.n, dtype=bool)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current levels and episode-start flags of every plant."""
        assert self._last_levels is not None
        return self._last_levels.copy(), self._last_dones.copy()

    def sample(self, probabilities: np.ndarray) -> np.ndarray:
        """Valves drawn per run from its own action stream: ``probabilities`` (R, n_envs, 6)."""
        uniforms = np.stack([rng.random((self.n_envs, N_VALVES)) for rng in self.action_rngs])
        return (uniforms < probabilities).astype(np.float32)

    def step_plants(self, valves: np.ndarray) -> dict[str, Any]:
        """Step every plant with ``valves`` (R, n_envs, 6); keeps the levels and episode ends."""
        out = self.plants.step(valves.reshape(-1, N_VALVES))
        self._last_levels = out["obs"]
        self._last_dones = out["terminated"] | out["truncated"]
        return out

    # ------------------------------------------------------------------ PPO
    @torch.no_grad()
    def collect(self, on_step: Callable[[dict[str, Any]], None] | None = None) -> CohortRollout:
        """One rollout of ``n_steps`` steps of every plant under each run's current policy."""
        if self._last_levels is None:
            self.reset()
        R, T, E = self.n_runs, self.n_steps, self.n_envs
        shape = (R, T, E)
        levels = torch.zeros((*shape, N_VALVES))
        actions = torch.zeros((*shape, N_VALVES))
        rewards = torch.zeros(shape)
        starts = torch.zeros(shape)
        values = torch.zeros(shape)
        log_probs = torch.zeros(shape)
        scale = float(self.config["reward_scale"])
        for t in range(T):
            obs = self._by_run(self._last_levels)
            logits = self.logits(obs)
            value = self.values(obs)
            valves = self.sample(torch.sigmoid(logits).numpy())
            for r, controller in self.fixed.items():
                valves[r] = controller(np.asarray(self._last_levels).reshape(R, E, N_VALVES)[r])
            action = torch.from_numpy(valves)
            log_prob = -F.binary_cross_entropy_with_logits(logits, action, reduction="none").sum(-1)
            levels[:, t], actions[:, t], values[:, t], log_probs[:, t] = obs, action, value, log_prob
            starts[:, t] = torch.from_numpy(self._last_dones.reshape(R, E).astype(np.float32))
            out = self.step_plants(valves)
            reward = torch.from_numpy((out["reward"] * scale).astype(np.float32).reshape(R, E))
            done = out["done_rows"]
            timed_out = out["truncated"][done] & ~out["terminated"][done]
            if timed_out.any():  # bootstrap a time-limit end from the terminal levels' value
                rows = done[timed_out]
                terminal = self._last_levels.copy()
                terminal[rows] = out["final_levels"][timed_out]
                bootstrap = self.values(self._by_run(terminal)).reshape(-1)
                reward.reshape(-1)[rows] += self.gamma * bootstrap[rows]
            rewards[:, t] = reward
            self.num_timesteps += E
            if on_step is not None:
                on_step(out)
        last_values = self.values(self._by_run(self._last_levels))
        last_dones = torch.from_numpy(self._last_dones.reshape(R, E).astype(np.float32))
        rollout = CohortRollout(levels, actions, rewards, starts, values, log_probs, last_values, last_dones)
        self.compute_returns(rollout)
        return rollout

    def compute_returns(self, rollout: CohortRollout) -> None:
        """SB3's ``compute_returns_and_advantage``, per run and plant (float32)."""
        lam = float(self.config["gae_lambda"])
        T = rollout.rewards.shape[1]
        advantages = torch.zeros_like(rollout.rewards)
        last_gae = torch.zeros_like(rollout.last_values)
        for t in reversed(range(T)):
            if t == T - 1:
                next_non_terminal = 1.0 - rollout.last_dones
                next_values = rollout.last_values
            else:
                next_non_terminal = 1.0 - rollout.episode_starts[:, t + 1]
                next_values = rollout.values[:, t + 1]
            delta = (rollout.rewards[:, t] + self.gamma * next_values * next_non_terminal
                     - rollout.values[:, t])
            last_gae = delta + self.gamma * lam * next_non_terminal * last_gae
            advantages[:, t] = last_gae
        rollout.advantages = advantages
        rollout.returns = advantages + rollout.values

    def permutations(self, size: int) -> np.ndarray:
        """``(n_epochs, R, size)``: each run's minibatch orders from its own stream."""
        epochs = int(self.config["n_epochs"])
        return np.stack([np.stack([rng.permutation(size) for rng in self.minibatch_rngs])
                         for _ in range(epochs)])

    def update(self, rollout: CohortRollout, permutations: np.ndarray | None = None) -> dict[str, float]:
        """``n_epochs`` of minibatch PPO steps on ``rollout`` (SB3's ``train()``, per run).

        :param permutations: ``(n_epochs, R, n_steps * n_envs)`` minibatch orders over the rollout
            flattened plant-major (index ``plant * n_steps + step``, SB3's layout); drawn from each run's
            stream when None
        """
        assert rollout.returns is not None and rollout.advantages is not None
        R = self.n_runs

        def flat(x: torch.Tensor) -> torch.Tensor:  # (R, T, E, ...) -> (R, E*T, ...) plant-major
            return x.transpose(1, 2).reshape(R, -1, *x.shape[3:])

        levels, actions = flat(rollout.levels), flat(rollout.actions)
        old_log_probs = flat(rollout.log_probs)
        advantages, returns = flat(rollout.advantages), flat(rollout.returns)
        size = levels.shape[1]
        if permutations is None:
            permutations = self.permutations(size)
        clip = float(self.config["clip_range"])
        ent_coef, vf_coef = float(self.config["ent_coef"]), float(self.config["vf_coef"])
        max_norm = float(self.config["max_grad_norm"])
        params = list(self.params.values())
        losses: list[float] = []
        for epoch_order in permutations:
            order = torch.as_tensor(np.asarray(epoch_order), dtype=torch.long)
            for start in range(0, size, self.batch_size):
                index = order[:, start:start + self.batch_size]
                obs = torch.gather(levels, 1, index.unsqueeze(-1).expand(-1, -1, N_VALVES))
                act = torch.gather(actions, 1, index.unsqueeze(-1).expand(-1, -1, N_VALVES))
                adv = torch.gather(advantages, 1, index)
                if self.config["normalize_advantage"] and adv.shape[1] > 1:
                    adv = (adv - adv.mean(1, keepdim=True)) / (adv.std(1, keepdim=True) + 1e-8)
                logits = self.logits(obs)
                log_prob = -F.binary_cross_entropy_with_logits(logits, act, reduction="none").sum(-1)
                entropy = F.binary_cross_entropy_with_logits(logits, torch.sigmoid(logits),
                                                             reduction="none").sum(-1)
                ratio = torch.exp(log_prob - torch.gather(old_log_probs, 1, index))
                surrogate = torch.min(adv * ratio, adv * torch.clamp(ratio, 1 - clip, 1 + clip))
                policy_loss = -surrogate.mean(1)
                value_loss = ((torch.gather(returns, 1, index) - self.values(obs)) ** 2).mean(1)
                loss = policy_loss - ent_coef * entropy.mean(1) + vf_coef * value_loss
                self.optimizer.zero_grad(set_to_none=False)
                loss.sum().backward()
                with torch.no_grad():
                    norms = torch.sqrt(sum(p.grad.pow(2).reshape(R, -1).sum(1) for p in params))
                    coef = torch.clamp(max_norm / (norms + 1e-6), max=1.0)
                    for p in params:
                        p.grad.mul_(coef.view(R, *([1] * (p.dim() - 1))))
                self.optimizer.step()
                losses.append(float(loss.detach().mean()))
        self.updates += 1
        return {"loss": float(np.mean(losses)) if losses else float("nan")}

    def learn(self, steps: int, on_step: Callable[[dict[str, Any]], None] | None = None,
              on_update: Callable[[PPOCohort], None] | None = None) -> None:
        """Rollouts and updates until every run has taken at least ``steps`` environment steps more
        (SB3's ``learn(total_timesteps=steps)``: whole rollouts, so a multiple of ``rollout_steps``)."""
        target = self.num_timesteps + int(steps)
        while self.num_timesteps < target:
            rollout = self.collect(on_step)
            self.update(rollout)
            if on_update is not None:
                on_update(self)

    # ------------------------------------------------------------------ policies out
    def state_dict(self, run: int) -> dict[str, torch.Tensor]:
        """Run ``run``'s policy as an SB3 ``ActorCriticPolicy`` state dict (copies)."""
        return {name: tensor[run].detach().clone() for name, tensor in self.params.items()}

    def load_state(self, run: int, state: dict[str, torch.Tensor]) -> None:
        """Put weights back into run ``run`` (checkpoint selection); its Adam moments are kept."""
        with torch.no_grad():
            for name, tensor in self.params.items():
                tensor[run].copy_(torch.as_tensor(state[name]))

    def to_sb3(self, run: int, seed: int | None = None) -> Any:
        """Run ``run``'s policy as an SB3 PPO with the one configuration (savable, loadable, usable)."""
        from service.rl.vecenv import FuelTanksVecEnv

        # only the settings that differ from the one configuration (n_envs is the env's own)
        overrides = {k: v for k, v in self.config.items() if k != "n_envs" and v != PPO_CONFIG.get(k)}
        env = FuelTanksVecEnv(self.n_envs, faults=self.runs[run].fault_obj, seed=self.runs[run].seed)
        model = make_ppo(env, seed=self.runs[run].seed if seed is None else seed, **overrides)
        model.policy.load_state_dict(self.state_dict(run))
        model.num_timesteps = self.num_timesteps
        return model

    @torch.no_grad()
    def evaluate(self, episodes: int, seed: int, faults: Sequence[Fault] | None = None) -> np.ndarray:
        """Mean deterministic return of each run's policy over ``episodes`` episodes seeded ``seed + i``
        on its own fault (or ``faults[r]``), as :func:`service.rl.training.evaluate` computes it."""
        R = self.n_runs
        faults = list(faults) if faults is not None else [run.fault_obj for run in self.runs]
        plants = PlantBatch(R * episodes, [f for f in faults for _ in range(episodes)])
        for row in range(plants.n):
            plants.seed(row, seed + row % episodes)
        plants.reset_rows(range(plants.n))
        alive = np.ones(plants.n, dtype=bool)
        returns = np.zeros(plants.n)
        levels = plants.levels.copy()
        while alive.any():
            logits = self.logits(torch.as_tensor(levels.reshape(R, episodes, N_VALVES), dtype=torch.float32))
            valves = (logits > 0).numpy().reshape(-1, N_VALVES).astype(np.int8)
            out = plants.step(valves)
            returns[alive] += out["reward"][alive]
            ended = out["terminated"] | out["truncated"]
            alive &= ~ended
            levels = out["obs"]
        return returns.reshape(R, episodes).mean(1)

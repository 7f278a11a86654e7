"""Rehearsal on the twin (issue 13, stage 2): fine-tune a policy off the live plant, on the identified twin.

:func:`rehearse` takes a start policy (or a few, as separate learners), an
:class:`~service.reuse.identification.Identification` and :class:`RehearsalSettings`, and returns a
:class:`Rehearsal`: the rehearsed policy, what it cost, and its twin evaluation before and after.

1. **Plants.** One learner of the PPO cohort engine (:class:`~service.rl.cohort.PPOCohort`, the one PPO
   configuration) per start, each with ``plants`` plants whose parameters are posterior draws of the
   identification (:meth:`Twin.from_identification`, seeded ``seed``), so the policy is trained to be
   robust to what identification could not pin down (an unidentified parameter is drawn uniformly over
   its range). Every learner sees the same draws. With a buffer, the plants' first episodes start from
   its recent level rows (``plants`` rows spread over the last ``recent``; plant i from row i mod K);
   episodes after a plant's first start from the environment's reset distribution.
2. **Imitation (optional, ``imitation``).** Before PPO, ``imitation_steps`` steps of model-predictive
   control (:class:`~service.reuse.rules.ModelPredictive` on the identified fault, the point estimate)
   fly the same posterior plants from the same starts; the actors are then fitted to MPC's valves by
   ``imitation_epochs`` epochs of behaviour cloning (binary cross-entropy, Adam, minibatches of the
   configuration's ``batch_size``). Each of the further ``imitation_rounds - 1`` rounds (DAgger) flies
   every learner's clone (deterministic valves) on its own copy of those plants from the same starts for
   ``imitation_steps`` steps, has MPC label the states the clone reaches, and clones again on every
   state so far: a clone of MPC's own states drifts where its small errors lead, to states MPC never
   visited. The critics are left as they are. On by default, 4 rounds: on 7 faults
   (docs/performance.md, "Rehearsal on the twin") one round gained +20.5 true return over the extant
   policy and 4 rounds +28.8, within 0-2.2 % of MPC on every fault, for 12,000 twin steps instead of
   3,000 (about 5 s instead of 1 s at load 2).
3. **PPO.** Whole rollouts (``rollout_steps`` per learner) and updates until the next rollout would take
   the twin steps of all learners together past ``steps``, or, checked on the clock between rollouts,
   the time spent plus the last rollout's duration would pass ``wall_s`` (the first rollout always
   runs when any time is left). Imitation and evaluations count in the wall time.
4. **Evaluation and the checkpoint kept.** Every policy is evaluated by :meth:`Twin.returns` on an
   evaluation twin of ``samples`` posterior draws (seeded ``seed + 1``, independent of the training
   plants) from ``eval_starts`` start states (the buffer's recent rows, or seeded resets), each for
   ``eval_horizon`` steps, deterministic actions: per plant the mean return over the starts, then the
   mean and standard deviation over the plants, and the lower confidence bound ``mean - k * sd``. The
   starts are evaluated first, then every learner after imitation, every ``select_every`` steps of
   each learner and at the end. The policy returned is the checkpoint with the best bound, a start
   included: rehearsal never returns a policy its twin rates below the best start (``checkpoint`` says
   which was kept; the bound is then optimistic about the kept one by the selection, a small bias with
   few checkpoints).

How the pipeline calls it (off the serving thread, e.g. in the learner process)::

    rehearsal = rehearse(pick_model, identification, RehearsalSettings(), buffer=buffer)
    model = rehearsal.model              # an SB3 PPO of the one configuration, rehearsed
    record = rehearsal.to_dict()         # the adaptation's numbers (before / after / steps / wall_s)

The twin steps spent (``rehearsal.steps`` + ``rehearsal.imitation_steps``) are what the experiments
convert to interim live steps at their fixed rate.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from service.reuse.buffer import TransitionBuffer
from service.reuse.identification import Identification
from service.reuse.rules import ModelPredictive
from service.reuse.twin import Twin, start_levels
from service.reuse.twin_scorer import recent_states
from service.rl.cohort import ACTOR_LAYERS, CRITIC_LAYERS, CohortRun, PPOCohort
from simulator.episode import MAX_EPISODE_STEPS
from simulator.plant import N_VALVES, PlantParams
from simulator.vector import PlantBatch

logger = logging.getLogger(__name__)

#: Seed offsets of the evaluation twin's posterior draw and of its reset start states (when there is no
#: buffer), so that they are independent of the training plants' draw.
_EVAL_DRAW, _EVAL_RESETS = 1, 10_007


@dataclass(frozen=True)
class RehearsalSettings:
    """Knobs of :func:`rehearse`.

    :param steps: most PPO twin steps, all learners together (whole rollouts of ``rollout_steps`` each)
    :param wall_s: most wall seconds (checked between rollouts, see the module docstring)
    :param plants: plants per learner, each a posterior draw (the cohort's ``n_envs``)
    :param samples: posterior draws of the evaluation twin (0: the point estimate alone)
    :param seed: seeds the posterior draws, the plants' resets and the learners' random streams
    :param imitation: behaviour cloning of MPC on the twin before PPO
    :param imitation_steps: MPC steps per plant collected for the imitation
    :param imitation_epochs: passes of behaviour cloning over those states
    :param imitation_lr: Adam's learning rate for the imitation
    :param imitation_rounds: rounds of the imitation: the first clones the states MPC itself visits;
        each further round (DAgger) flies every learner's cloned policy (deterministic) on the same
        plants from the same starts, has MPC label the states it reaches, and clones again on all the
        states so far, so the policy learns what MPC would do where the policy's own mistakes lead
    :param mpc_horizon: the MPC teacher's look-ahead (steps)
    :param eval_horizon: steps of each evaluation episode
    :param eval_starts: start states of the evaluation
    :param recent: the buffer's last rows that start states are spread over (0: the whole buffer)
    :param k: width of the lower confidence bound, in posterior standard deviations
    :param select_every: steps of each learner between evaluations (0: only at the end)
    """

    steps: int = 20_000
    wall_s: float = 60.0
    plants: int = 10
    samples: int = 8
    seed: int = 0
    imitation: bool = True
    imitation_steps: int = 300
    imitation_epochs: int = 5
    imitation_lr: float = 1e-3
    imitation_rounds: int = 4
    mpc_horizon: int = 10
    eval_horizon: int = MAX_EPISODE_STEPS
    eval_starts: int = 4
    recent: int = 100
    k: float = 1.0
    select_every: int = 5_000

    def __post_init__(self) -> None:
        if self.steps < 0 or self.select_every < 0 or self.samples < 0 or self.recent < 0:
            raise ValueError("steps, select_every, samples and recent must be >= 0")
        if self.plants < 1 or self.eval_horizon < 1 or self.eval_starts < 1 or self.mpc_horizon < 1:
            raise ValueError("plants, eval_horizon, eval_starts and mpc_horizon must be >= 1")
        if self.imitation_steps < 1 or self.imitation_epochs < 0 or not self.imitation_lr > 0:
            raise ValueError("imitation_steps must be >= 1, imitation_epochs >= 0, imitation_lr > 0")
        if self.imitation_rounds < 1:
            raise ValueError(f"imitation_rounds must be >= 1, got {self.imitation_rounds}")
        if not np.isfinite(self.wall_s) or self.wall_s < 0:
            raise ValueError(f"wall_s must be a finite number >= 0, got {self.wall_s}")
        if not np.isfinite(self.k) or self.k < 0:
            raise ValueError(f"k must be a finite number >= 0, got {self.k}")


@dataclass(frozen=True)
class TwinEvaluation:
    """A policy's deterministic return on the evaluation twin: posterior ``mean``, ``spread`` (standard
    deviation over the plants; 0 with one plant), ``low`` = mean - k * spread, and ``per_plant`` (the
    mean over the starts on each plant)."""

    mean: float
    spread: float
    low: float
    per_plant: tuple[float, ...] = field(repr=False, default=())

    def to_dict(self) -> dict[str, float]:
        """JSON-ready, without the per-plant returns."""
        return {"mean": self.mean, "spread": self.spread, "low": self.low}


@dataclass
class Rehearsal:
    """What :func:`rehearse` did and what it returns.

    ``policy_state`` is the kept checkpoint as an SB3 ``ActorCriticPolicy`` state dict and ``model`` the
    same as an SB3 PPO of the one configuration; ``start_index`` the start it descends from;
    ``checkpoint`` the learner's PPO steps at the kept checkpoint (0: the start itself or, with
    ``imitated``, the imitation's result); ``before`` the best start's evaluation and ``after`` the kept
    one's; ``starts_before`` every start's. ``steps`` are PPO twin steps of all learners, ``imitation_steps``
    the MPC teacher's twin steps; ``stopped_by`` is "steps" or "wall"; ``history`` one entry per evaluation.
    """

    policy_state: dict[str, torch.Tensor]
    model: Any
    start_index: int
    checkpoint: int
    imitated: bool
    before: TwinEvaluation
    after: TwinEvaluation
    starts_before: list[TwinEvaluation]
    steps: int
    steps_per_learner: int
    updates: int
    imitation_steps: int
    wall_s: float
    imitation_s: float
    evaluation_s: float
    stopped_by: str
    learners: int
    plants: int
    settings: RehearsalSettings
    start_levels: np.ndarray = field(repr=False)
    history: list[dict[str, Any]] = field(default_factory=list, repr=False)

    @property
    def improved(self) -> bool:
        """Whether the kept policy is not a start (its bound beat every start's)."""
        return self.after.low > self.before.low

    def to_dict(self) -> dict[str, Any]:
        """The numbers an adaptation records (JSON-ready)."""
        return {
            "before": self.before.to_dict(),
            "after": self.after.to_dict(),
            "starts_before": [e.to_dict() for e in self.starts_before],
            "improved": self.improved,
            "start_index": self.start_index,
            "checkpoint": self.checkpoint,
            "imitated": self.imitated,
            "steps": self.steps,
            "steps_per_learner": self.steps_per_learner,
            "updates": self.updates,
            "imitation_steps": self.imitation_steps,
            "wall_s": self.wall_s,
            "imitation_s": self.imitation_s,
            "evaluation_s": self.evaluation_s,
            "stopped_by": self.stopped_by,
            "learners": self.learners,
            "plants": self.plants,
            "settings": asdict(self.settings),
            "history": self.history,
        }


class StateDictActor:
    """The deterministic valves of an SB3 policy state dict (each valve open where its logit is > 0, as
    ``predict(deterministic=True)``), as a rule :meth:`Twin.returns` can fly; :meth:`probabilities`
    lets ``Twin.returns(..., policy_actions="sampled")`` draw its valves instead."""

    name = "policy"

    def __init__(self, state: dict[str, Any]) -> None:
        self.layers = [
            (torch.as_tensor(state[f"{layer}.weight"], dtype=torch.float32),
             torch.as_tensor(state[f"{layer}.bias"], dtype=torch.float32))
            for layer in ACTOR_LAYERS
        ]

    @torch.no_grad()
    def logits(self, levels: np.ndarray) -> torch.Tensor:
        """The valves' logits (N, 6) for levels (N, 6)."""
        x = torch.as_tensor(np.asarray(levels, dtype=np.float32).reshape(-1, N_VALVES))
        for k, (weight, bias) in enumerate(self.layers):
            x = F.linear(x, weight, bias)
            if k < len(self.layers) - 1:
                x = torch.tanh(x)
        return x

    def act(self, levels: np.ndarray) -> np.ndarray:
        return (self.logits(levels) > 0).numpy().astype(np.int8)

    def probabilities(self, levels: np.ndarray) -> np.ndarray:
        """Each valve's open probability sigmoid(logit) (N, 6), as SB3's Bernoulli distribution has it."""
        return torch.sigmoid(self.logits(levels)).numpy().astype(np.float64)


def policy_state(start: Any) -> dict[str, torch.Tensor] | None:
    """The SB3 policy state dict of a start: an SB3 PPO, an ``ActorCriticPolicy``, a state dict, or None
    (a fresh initialisation of the one configuration)."""
    if start is None:
        return None
    if isinstance(start, dict):
        return {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in start.items()}
    policy = getattr(start, "policy", start)
    if hasattr(policy, "state_dict"):
        return {k: v.detach().clone().float() for k, v in policy.state_dict().items()}
    raise TypeError(f"cannot take a policy from {type(start).__name__}")


def evaluate_on_twin(actors: Sequence[Any], twin: Twin, starts: np.ndarray, horizon: int,
                     k: float) -> list[TwinEvaluation]:
    """Each controller's :class:`TwinEvaluation` on ``twin`` from ``starts`` (one batched roll-out)."""
    returns = twin.returns(list(actors), starts, horizon).mean(axis=2)  # (C, S)
    out = []
    for per_plant in returns:
        mean = float(per_plant.mean())
        spread = float(per_plant.std(ddof=1)) if len(per_plant) > 1 else 0.0
        out.append(TwinEvaluation(mean, spread, mean - k * spread, tuple(float(v) for v in per_plant)))
    return out


def _teacher_plants(plant_params: Sequence[PlantParams], copies: int, starts: np.ndarray | None,
                    seed: int) -> PlantBatch:
    """``copies`` blocks of the given plants (row ``c * P + i`` is plant i), reset as the teacher's:
    plant i seeded ``seed + i``, its first episode from ``starts[i mod K]`` when given."""
    count = len(plant_params)
    plants = PlantBatch(count * copies)
    for row in range(plants.n):
        plants.params.set_row(row, plant_params[row % count])
        plants.seed(row, seed + row % count)
    options = None if starts is None else [
        {"levels": starts[(row % count) % len(starts)]} for row in range(plants.n)
    ]
    plants.reset_rows(range(plants.n), options)
    return plants


def teacher_states(identification: Identification, plant_params: Sequence[PlantParams],
                   starts: np.ndarray | None, settings: RehearsalSettings,
                   student: PPOCohort | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Levels (N, 6) and MPC's valves (N, 6) of ``imitation_steps`` steps on the given plants (resets
    seeded ``seed + i``; first episodes from ``starts`` when given), MPC on the identified fault labelling
    every state. MPC flies them itself, or, given a ``student`` cohort, each learner's actor flies its own
    copy of the plants (its deterministic valves) and MPC only labels the states they reach (DAgger)."""
    mpc = ModelPredictive(identification.fault, horizon=settings.mpc_horizon)
    copies = 1 if student is None else student.n_runs
    plants = _teacher_plants(plant_params, copies, starts, settings.seed)
    levels, valves = [], []
    observed = plants.measured.copy()
    for _ in range(settings.imitation_steps):
        label = mpc.act(observed)
        levels.append(observed)
        valves.append(label)
        if student is None:
            action = label
        else:
            with torch.no_grad():
                obs = torch.as_tensor(observed.reshape(copies, -1, N_VALVES), dtype=torch.float32)
                action = (torch.sigmoid(student.logits(obs)) > 0.5).numpy().reshape(-1, N_VALVES)
        observed = plants.step(action.astype(np.int8))["obs"]
    return np.concatenate(levels), np.concatenate(valves).astype(np.float32)


def imitate(cohort: PPOCohort, levels: np.ndarray, valves: np.ndarray, settings: RehearsalSettings) -> float:
    """Behaviour cloning of every learner's actor on (levels, valves); returns the last epoch's mean loss."""
    actor = [cohort.params[f"{layer}.{kind}"] for layer in ACTOR_LAYERS for kind in ("weight", "bias")]
    optimizer = torch.optim.Adam(actor, lr=settings.imitation_lr, eps=1e-5)
    rng = np.random.default_rng([settings.seed, 4])
    x = torch.as_tensor(levels, dtype=torch.float32)
    y = torch.as_tensor(valves, dtype=torch.float32)
    batch = int(cohort.config["batch_size"])
    loss_value = float("nan")
    for _ in range(settings.imitation_epochs):
        order = torch.as_tensor(rng.permutation(len(x)))
        losses = []
        for start in range(0, len(x), batch):
            index = order[start:start + batch]
            obs = x[index].unsqueeze(0).expand(cohort.n_runs, -1, -1)
            target = y[index].unsqueeze(0).expand(cohort.n_runs, -1, -1)
            loss = F.binary_cross_entropy_with_logits(cohort.logits(obs), target, reduction="none")
            loss = loss.mean(dim=(1, 2)).sum()  # one independent loss per learner
            optimizer.zero_grad(set_to_none=False)
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()) / cohort.n_runs)
        loss_value = float(np.mean(losses))
    for p in cohort.params.values():  # PPO's own optimiser must not see the cloning's gradients
        p.grad = None
    return loss_value


def rehearse(
    start: Any,
    identification: Identification,
    settings: RehearsalSettings | None = None,
    *,
    buffer: TransitionBuffer | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> Rehearsal:
    """Fine-tune ``start`` on the twin of ``identification`` (see the module docstring).

    :param start: the start policy (an SB3 PPO, an ``ActorCriticPolicy``, a state dict, or None for a fresh
        one), or a list or tuple of them: one learner per start, in one cohort
    :param identification: the twin's posterior (:meth:`Identification.posterior_params`) and, for the
        imitation, the identified fault MPC plans with
    :param settings: the knobs (None: the defaults)
    :param buffer: the adaptation's buffer: start states from its recent rows (None: seeded resets)
    :param clock: seconds (a test may pass a fake one); the wall bound is measured on it
    :return: the :class:`Rehearsal`
    """
    settings = settings or RehearsalSettings()
    began = clock()
    starts_given = list(start) if isinstance(start, list | tuple) else [start]
    if not starts_given:
        raise ValueError("rehearse needs at least one start")
    states = [policy_state(s) for s in starts_given]
    names = [f"{layer}.{kind}" for layer in ACTOR_LAYERS + CRITIC_LAYERS for kind in ("weight", "bias")]
    missing = [name for name in names if any(s is not None and name not in s for s in states)]
    if missing:
        raise ValueError(f"a start is not a policy of the one configuration: missing {missing}")
    draw = Twin.from_identification(identification, samples=settings.plants, seed=settings.seed)
    plant_params = draw.params
    fault = identification.fault
    runs = [CohortRun(fault, settings.seed + 1009 * j, state, plant_params=plant_params)
            for j, state in enumerate(states)]
    cohort = PPOCohort(runs, n_envs=settings.plants)

    if buffer is not None and len(buffer):
        train_starts: np.ndarray | None = recent_states(buffer, settings.plants, settings.recent)
        eval_starts = recent_states(buffer, settings.eval_starts, settings.recent)
    else:
        train_starts = None
        eval_starts = start_levels(range(settings.seed + _EVAL_RESETS,
                                         settings.seed + _EVAL_RESETS + settings.eval_starts))
    eval_twin = Twin.from_identification(identification, samples=settings.samples,
                                         seed=settings.seed + _EVAL_DRAW)
    evaluation_s = 0.0
    history: list[dict[str, Any]] = []
    best: dict[str, Any] = {}

    def evaluate(stage: str) -> list[TwinEvaluation]:
        nonlocal evaluation_s
        t0 = clock()
        snapshots = [cohort.state_dict(r) for r in range(cohort.n_runs)]
        evaluations = evaluate_on_twin([StateDictActor(s) for s in snapshots], eval_twin, eval_starts,
                                       settings.eval_horizon, settings.k)
        for r, evaluation in enumerate(evaluations):
            history.append({"stage": stage, "learner": r, "steps": cohort.num_timesteps,
                            **evaluation.to_dict()})
            if not best or evaluation.low > best["evaluation"].low:
                best.update(evaluation=evaluation, state=snapshots[r], run=r, steps=cohort.num_timesteps,
                            imitated=stage != "start" and settings.imitation)
        evaluation_s += clock() - t0
        return evaluations

    starts_before = evaluate("start")
    before = max(starts_before, key=lambda e: e.low)

    imitation_steps, imitation_s = 0, 0.0
    if settings.imitation:
        t0 = clock()
        levels, valves = teacher_states(identification, plant_params, train_starts, settings)
        loss = imitate(cohort, levels, valves, settings)
        for _ in range(settings.imitation_rounds - 1):  # DAgger: MPC labels where the clones go
            more_levels, more_valves = teacher_states(identification, plant_params, train_starts, settings,
                                                      student=cohort)
            levels, valves = np.concatenate([levels, more_levels]), np.concatenate([valves, more_valves])
            loss = imitate(cohort, levels, valves, settings)
        imitation_steps = len(levels)
        imitation_s = clock() - t0
        logger.debug("rehearsal: imitation of MPC on %d twin states (%d rounds), loss %.4f",
                     imitation_steps, settings.imitation_rounds, loss)
        evaluate("imitation")

    cohort.reset()
    if train_starts is not None:  # first episodes from the buffer's recent states
        rows = range(cohort.plants.n)
        cohort.plants.reset_rows(rows, [{"levels": train_starts[i % len(train_starts)]} for i in rows])
        cohort.reset(state=(cohort.plants.measured.copy(), np.ones(cohort.plants.n, dtype=bool)))
    per_rollout = cohort.n_steps * cohort.n_envs  # each learner's steps per rollout
    stopped_by = "steps"
    last_iteration = 0.0
    next_selection = settings.select_every
    while (cohort.num_timesteps + per_rollout) * cohort.n_runs <= settings.steps:
        if clock() - began + last_iteration > settings.wall_s:
            stopped_by = "wall"
            break
        t0 = clock()
        cohort.update(cohort.collect())
        if settings.select_every and cohort.num_timesteps >= next_selection:
            evaluate("ppo")
            next_selection += settings.select_every
        last_iteration = clock() - t0
    if cohort.updates and (not history or history[-1]["steps"] != cohort.num_timesteps):
        evaluate("ppo")

    run = int(best["run"])
    cohort.load_state(run, best["state"])
    model = cohort.to_sb3(run, seed=settings.seed)
    wall = clock() - began
    rehearsal = Rehearsal(
        policy_state=best["state"], model=model, start_index=run,
        checkpoint=int(best["steps"]), imitated=bool(best["imitated"]), before=before,
        after=best["evaluation"], starts_before=starts_before, steps=cohort.num_timesteps * cohort.n_runs,
        steps_per_learner=cohort.num_timesteps, updates=cohort.updates, imitation_steps=imitation_steps,
        wall_s=wall, imitation_s=imitation_s, evaluation_s=evaluation_s, stopped_by=stopped_by,
        learners=cohort.n_runs, plants=settings.plants, settings=settings, start_levels=eval_starts,
        history=history,
    )
    logger.info(
        "rehearsal on the twin of %s: %d steps (%d learners x %d plants), %.1f s (%s); twin bound %.1f -> "
        "%.1f (checkpoint at %d steps)", fault.key, rehearsal.steps, rehearsal.learners, settings.plants,
        wall, stopped_by, before.low, rehearsal.after.low, rehearsal.checkpoint,
    )
    return rehearsal

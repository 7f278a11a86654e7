"""F-matrix runs computed as PPO cohorts: the default engine of the experiments.

:func:`service.experiments.fmatrix.execute_run` computes one run with SB3's ``learn()``. Here the
learning runs (``buffer``, ``finetune``, ``vanilla``, ``scratch``) of one kind are computed many at a
time by one :class:`~service.rl.cohort.PPOCohort`, which runs SB3's algorithm with a run axis, so
the full protocol fits one machine. Each run's result has exactly the fields and layout of
``execute_run``'s (per-step curves in environment-step order, the buffer's transitions), and each
run's randomness comes from its own seed only, so a result does not depend on which runs shared its
cohort (up to float rounding of batched products) and the cache stays valid across cohort sizes.

Per run (target fault f, seed s), the stages of :mod:`service.control.pipeline` on one plant:

- the plant has f, seeded s (as ``FuelTanksVecEnv``), its level sensors reading with the configuration's
  ``sensor_noise`` (the policies and the buffer see the readings, the rewards are the true levels');
- ``buffer`` / ``finetune`` / ``vanilla``: first the extant policy controls the plant for the buffer's
  steps, valves sampled from the run's own buffer stream (seeded by s alone), its actor evaluated run by
  run so the buffer is the same bits in the ``buffer`` run and in every learning run of (f, s); then the
  candidate's weights (the extant policy's, for ``vanilla``) learn, with a fresh optimiser, from the
  plant state the buffer left, for the budget;
- ``scratch``: a fresh policy (the configuration's initialisation, valves closed by default) learns
  from the fault event for the span (buffer + budget).

What differs from the ``sb3`` engine (the controller itself): the random streams (per-run numpy streams
here, the global torch generator there), and the reward PPO learns from (the plant's true reward here;
the controller's, with the identified fault's parameters once identification explains the data).
"""

from __future__ import annotations

import io
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from service.experiments.protocol import EXTANT
from service.experiments.runs import COMPONENTS, ExperimentConfig, Run
from service.rl import kernel
from service.rl.cohort import ACTOR_LAYERS, N_VALVES, CohortRun, PPOCohort, random_stream

#: Learning run kinds this engine computes as PPO cohorts.
LEARNING_KINDS = ("buffer", "finetune", "vanilla", "scratch")
#: Run kinds this engine computes many at a time: the learning runs, and the rule runs (one rule's runs
#: on all their plants at once: MPC plans every plant in one batched call). Zero-shot runs go one by one.
COHORT_KINDS = (*LEARNING_KINDS, "rule")
#: Label of the buffer phase's random stream (distinct from the cohort's own streams).
_BUFFER_STREAM = 17


def _state_dict(zip_bytes: bytes) -> dict[str, torch.Tensor]:
    from stable_baselines3 import PPO

    return PPO.load(io.BytesIO(zip_bytes), device="cpu").policy.state_dict()


def _actor_logits(weights: Mapping[str, torch.Tensor], levels: torch.Tensor) -> torch.Tensor:
    return kernel.forward(kernel.layers_of(weights, ACTOR_LAYERS), levels)


class _Recorder:
    """Per-step raw reward, components and episode ends of every plant of the cohort."""

    def __init__(self) -> None:
        self.reward: list[np.ndarray] = []
        self.components: dict[str, list[np.ndarray]] = {name: [] for name in COMPONENTS}
        self.episode_end: list[np.ndarray] = []

    def __call__(self, out: dict[str, Any]) -> None:
        self.reward.append(np.asarray(out["reward"], dtype=np.float32))
        for name in COMPONENTS:
            self.components[name].append(np.asarray(out["components"][name], dtype=np.float32))
        self.episode_end.append(np.asarray(out["terminated"] | out["truncated"], dtype=bool))

    def arrays(self, run: int, n_envs: int, length: int) -> dict[str, np.ndarray]:
        """Run ``run``'s curves: entry k is plant ``k % n_envs`` at vector step ``k // n_envs``."""
        rows = slice(run * n_envs, (run + 1) * n_envs)

        def curve(steps: list[np.ndarray]) -> np.ndarray:
            return np.stack([step[rows] for step in steps]).reshape(-1)[:length]

        out = {"reward": curve(self.reward)}
        for name in COMPONENTS:
            out[name] = curve(self.components[name])
        out["episode_end"] = curve(self.episode_end)
        out["n_envs"] = np.array(n_envs)
        if out["reward"].size != length:
            raise RuntimeError(f"run produced {out['reward'].size} steps, expected {length}")
        return out


def _buffer_phase(cohort: PPOCohort, extant: Mapping[str, torch.Tensor], steps: int, recorder: _Recorder
                  ) -> list[dict[str, np.ndarray]]:
    """The extant policy samples the valves of every run's plant for ``steps`` steps.

    Before them, the plant takes one step under the extant policy's deterministic action, unrecorded (the
    controller answers a plant's first step before any fault event can name it:
    :mod:`service.experiments.live`).

    Returns each run's transitions in step order, with the plant's own episode ends only (no forced end
    at the buffer's last row, as the controller buffers them) and the fuel supplied over each step.
    """
    R, E = cohort.n_runs, cohort.n_envs
    streams = [random_stream(run.seed, _BUFFER_STREAM) for run in cohort.runs]
    cohort.reset()
    with torch.no_grad():  # the plant's first step, before the event: the extant's deterministic action
        levels, _ = cohort.state()
        by_run = torch.as_tensor(levels.reshape(R, E, N_VALVES), dtype=torch.float32)
        logits = torch.stack([_actor_logits(extant, by_run[r]) for r in range(R)])
        cohort.step_plants((logits > 0).numpy().astype(np.float32))
    keys = ("levels", "valves", "rewards", "next_levels", "dones", "log_probs", "supplied")
    rows: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    with torch.no_grad():
        for _ in range(steps // E):
            levels, _ = cohort.state()
            by_run = torch.as_tensor(levels.reshape(R, E, N_VALVES), dtype=torch.float32)
            logits = torch.stack([_actor_logits(extant, by_run[r]) for r in range(R)])
            probabilities = torch.sigmoid(logits).numpy()
            valves = np.stack([(stream.random((E, N_VALVES)) < probabilities[r]) for r, stream in
                               enumerate(streams)]).astype(np.float32)
            log_prob = -F.binary_cross_entropy_with_logits(logits, torch.from_numpy(valves),
                                                           reduction="none").sum(-1).numpy()
            out = cohort.step_plants(valves)
            recorder(out)
            after = out["obs"].copy()
            after[out["done_rows"]] = out["final_levels"]
            rows["levels"].append(levels)
            rows["valves"].append(valves.reshape(R * E, N_VALVES).astype(np.float64))
            rows["rewards"].append(np.asarray(out["reward"], dtype=np.float64))
            rows["next_levels"].append(after)
            rows["dones"].append((out["terminated"] | out["truncated"]).astype(np.float64))
            rows["log_probs"].append(log_prob.reshape(R * E).astype(np.float64))
            rows["supplied"].append(np.asarray(out["supplied"], dtype=np.float64))
    stacked = {k: np.stack(v, axis=1) for k, v in rows.items()}  # (R*E, T, ...)
    buffers = []
    for r in range(R):
        plants = slice(r * E, (r + 1) * E)
        buffers.append({f"buffer_{k}": v[plants].reshape(E * v.shape[1], *v.shape[2:]).astype(np.float64)
                        for k, v in stacked.items()})
    return buffers


def execute_cohort(runs: Sequence[Run], config: ExperimentConfig, policies: Mapping[str, bytes]
                   ) -> list[dict[str, np.ndarray]]:
    """Results of ``runs`` (all of one kind), computed as one cohort, in the order given."""
    torch.set_num_threads(1)
    kinds = {run.kind for run in runs}
    if len(kinds) != 1 or not kinds <= set(COHORT_KINDS):
        raise ValueError(f"a cohort computes runs of one kind of {COHORT_KINDS}, got {sorted(kinds)}")
    kind = kinds.pop()
    if kind == "rule":
        return execute_rules(runs, config)
    started = time.perf_counter()
    extant = _state_dict(policies[EXTANT])
    starts: dict[str, dict[str, torch.Tensor]] = {}
    members = []
    for run in runs:
        if kind == "finetune":
            weights = starts.setdefault(run.start, _state_dict(policies[run.start]))
        elif kind == "vanilla":
            weights = extant
        else:
            weights = None
        members.append(CohortRun(run.target, run.seed, weights))
    cohort = PPOCohort(members, n_envs=config.plants, sensor_noise=config.sensor_noise)
    recorder = _Recorder()
    results: list[dict[str, np.ndarray]] = [{} for _ in runs]
    length = config.span
    if kind in ("buffer", "finetune", "vanilla"):
        buffers = _buffer_phase(cohort, extant, config.buffer_steps, recorder)
        if kind == "buffer":
            length = config.buffer_steps
            for result, buffer in zip(results, buffers, strict=True):
                result.update(buffer)
        else:
            cohort.reset(cohort.state())
            cohort.learn(config.budget, on_step=recorder)
    else:
        cohort.reset()
        cohort.learn(length, on_step=recorder)
    seconds = (time.perf_counter() - started) / len(runs)
    for r, result in enumerate(results):
        result.update(recorder.arrays(r, cohort.n_envs, length))
        result["seconds"] = np.array(seconds)
        result["cohort_size"] = np.array(len(runs))
    return results


def execute_rules(runs: Sequence[Run], config: ExperimentConfig) -> list[dict[str, np.ndarray]]:
    """Rule runs of one rule, all plants stepped together (each as ``execute_run`` flies it: the plant
    with the run's target fault seeded by the run's seed, the rule from the reset for the span; the rule
    acts on the level readings, with the configuration's sensor noise)."""
    from service.reuse.rules import ModelPredictive, make_rule
    from simulator.vector import PlantBatch

    rules = {run.start for run in runs}
    if len(rules) != 1:
        raise ValueError(f"a rule cohort flies one rule, got {sorted(rules)}")
    rule = rules.pop()
    started = time.perf_counter()
    plants = PlantBatch(len(runs), [CohortRun(run.target, run.seed).fault_obj for run in runs],
                        sensor_noise=config.sensor_noise)
    for row, run in enumerate(runs):
        plants.seed(row, run.seed)
    plants.reset_rows(range(len(runs)))
    if rule == "mpc":
        planner = ModelPredictive(horizon=config.mpc_horizon, plants=[run.target for run in runs])

        def act(levels: np.ndarray) -> np.ndarray:
            return planner.act(levels)
    else:
        controllers = [make_rule(rule, run.target, seed=run.seed) for run in runs]

        def act(levels: np.ndarray) -> np.ndarray:
            return np.vstack([c.act(levels[i:i + 1]) for i, c in enumerate(controllers)])
    recorder = _Recorder()
    levels = plants.measured.copy()  # the sensors' first readings (the levels without noise)
    for _ in range(config.span):
        out = plants.step(np.asarray(act(levels), dtype=np.float32).reshape(len(runs), N_VALVES))
        recorder(out)
        levels = out["obs"]
    seconds = (time.perf_counter() - started) / len(runs)
    results = []
    for r in range(len(runs)):
        result = recorder.arrays(r, 1, config.span)
        result["seconds"] = np.array(seconds)
        result["cohort_size"] = np.array(len(runs))
        results.append(result)
    return results


def plan_cohorts(runs: Sequence[Run], size: int) -> list[list[Run]]:
    """The cohort-engine runs grouped by kind (rules also by rule) into cohorts of at most ``size``."""
    if size < 1:
        raise ValueError(f"the cohort size must be >= 1, got {size}")
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        if run.kind in COHORT_KINDS:
            key = (run.kind, run.start if run.kind == "rule" else "")
            groups.setdefault(key, []).append(run)
    cohorts = []
    for kind in COHORT_KINDS:
        for (group_kind, _), group in sorted(groups.items()):
            if group_kind != kind:
                continue
            for start in range(0, len(group), size):
                cohorts.append(group[start:start + size])
    return cohorts

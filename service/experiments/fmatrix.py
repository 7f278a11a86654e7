"""The F-matrix: every run the tables need, run once, cached on disk, looked up after.

A *run* is one :class:`Run` (what starts, on which target fault, with which seed); its result is a set
of per-step curves over :attr:`ExperimentConfig.span` steps from the fault event (total reward, each
reward component, and the episode ends), or, for zero-shot runs, the episode returns. Every learning
run is the adaptation pipeline of the service (:mod:`service.control.pipeline`) on one plant:

- ``buffer``: the extant policy, sampled, for the buffer's N steps; the transitions the scorers rank on.
- ``finetune``: the same N steps, then candidate ``start`` fine-tuned online for the budget from the
  plant state the buffer left: what the controller does when its ranking picks ``start``.
- ``vanilla``: the same with the extant policy picked (the paper's Vanilla: no reuse).
- ``scratch``: a randomly initialised policy trained from the fault event for the span.
- ``rule``: a non-learning controller (``closed``, ``random``, ``mpc``) for the span.
- ``zero-shot``: a candidate, deterministic, unchanged, for a few episodes: J0[l, f].

Engines: ``sb3`` computes ``buffer``, ``finetune`` and ``vanilla`` with the lockstep controller itself
(:mod:`service.experiments.live`) and ``scratch`` with SB3's ``learn()``; ``cohort`` computes the
learning runs many at a time (:mod:`service.experiments.cohort_runs`). Pairing: a seed fixes the plant's
resets and the learning's random streams, so every method meets the same initial levels in the same
order. With ``ExperimentConfig.sensor_noise`` > 0 every run's plants read their levels with that noise
(the policies, rules and buffers see the readings; the rewards are the true levels'), each plant's noise
drawn from a generator derived from its seed, so a noisy run is as reproducible as a noise-free one.

Cache: one ``.npz`` per run under ``<out>/cache/``, named by the run and a hash of everything that
determines its result (budget, buffer size, PPO configuration, the sha256 of the starting and the
extant policy, ...). A rerun with more seeds, targets or candidates computes only what is missing; a
changed configuration or a retrained policy gets new entries. Files are written atomically.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.experiments.protocol import EXTANT
from service.experiments.runs import (  # noqa: F401 - re-exported for their users
    ADAPT_FIELDS,
    ADAPT_METHODS,
    CACHE_SCHEMA,
    COMPONENTS,
    DEFAULT_COHORT_SIZE,
    ENGINES,
    LIVE_LEARNING,
    NOT_IN_FINGERPRINT,
    REHEARSED_METHODS,
    RULES,
    RUN_KINDS,
    ZERO_SHOT_SEED,
    ExperimentConfig,
    Run,
    _jsonable,
    monitor_fingerprint,
    rehearsal_fingerprint,
    untrusted_fingerprint,
)

logger = logging.getLogger(__name__)

@dataclass
class PolicySet:
    """The policies an experiment may start from: SB3 zip bytes by fault name (``nominal`` = extant)."""

    zips: dict[str, bytes]
    ids: dict[str, int | None] = field(default_factory=dict)

    def sha256(self, name: str) -> str:
        """Content hash of a policy (part of the cache key of every run that uses it)."""
        return hashlib.sha256(self.zips[name]).hexdigest()

    def names(self) -> list[str]:
        """Names of the policies held."""
        return list(self.zips)


def run_hash(run: Run, config: ExperimentConfig, policies: PolicySet) -> str:
    """Hash of everything that determines ``run``'s result."""
    used: dict[str, str] = {}
    if run.kind in ("buffer", "finetune", "vanilla"):
        used[EXTANT] = policies.sha256(EXTANT)
    if run.kind in ("finetune", "zero-shot"):
        used[run.start] = policies.sha256(run.start)
    if run.kind == "adapt":  # the extant policy, then every candidate it may rank
        for name in (EXTANT, *run.library):
            used[name] = policies.sha256(name)
    fingerprint = config.fingerprint()
    if run.kind != "adapt":
        fingerprint = {k: v for k, v in fingerprint.items() if k not in ADAPT_FIELDS}
    elif run.start == "mpc-twin":  # no gate: its runs keep the keys they had before the gate's evidence
        fingerprint = {k: v for k, v in fingerprint.items() if k != "gate_evidence"}
    payload = {"config": fingerprint, "run": run.identity(), "policies": used}
    if run.kind == "adapt" and run.start in REHEARSED_METHODS:
        payload["rehearsal"] = rehearsal_fingerprint()
    if run.kind == "adapt" and run.start != "mpc-twin":  # the pipelines that fall back when untrusted
        payload["untrusted"] = untrusted_fingerprint()
        if config.live_monitor:  # the live monitor of a trusted twin (off: the keys from before it)
            payload["monitor"] = monitor_fingerprint()
    if run.kind == "adapt" and run.start in LIVE_LEARNING and config.finetune_check_every:
        # (off: the keys from before it; "burden": the rule must prove its lead, pipeline.check_keeps)
        payload["finetune_check"] = {"every": config.finetune_check_every, "burden": "rule"}
    if run.kind in ("buffer", "rule", "zero-shot"):  # no PPO involved
        payload["config"] = {k: v for k, v in payload["config"].items() if k != "ppo"}
    blob = json.dumps(payload, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


class RunCache:
    """Per-run ``.npz`` files under one directory, written atomically."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, run: Run, digest: str) -> Path:
        """Where the result of ``run`` (with cache hash ``digest``) lives."""
        return self.root / run.target / f"{run.label()}__{digest}.npz"

    def has(self, run: Run, digest: str) -> bool:
        """Whether the run's result is cached."""
        return self.path(run, digest).exists()

    def save(self, run: Run, digest: str, arrays: Mapping[str, np.ndarray]) -> Path:
        """Store a result (temporary file + rename, so a killed run leaves nothing half-written)."""
        path = self.path(run, digest)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
        np.savez_compressed(tmp, **dict(arrays))  # type: ignore[arg-type]
        os.replace(tmp, path)
        return path

    def load(self, run: Run, digest: str) -> dict[str, np.ndarray]:
        """A cached result (KeyError naming the run when it is missing)."""
        path = self.path(run, digest)
        if not path.exists():
            raise KeyError(f"no cached result for {run.label()}")
        with np.load(path) as data:
            return {key: data[key] for key in data.files}


# --------------------------------------------------------------------------------------------------
# Executing one run (in a worker process or in-process)
# --------------------------------------------------------------------------------------------------


def _make_env(target: str, seed: int, n_envs: int, sensor_noise: float = 0.0) -> Any:
    """``n_envs`` plants with the target fault, seeded (plant i's first reset draws from seed + i), their
    level sensors reading with ``sensor_noise`` (m)."""
    from service.rl.vecenv import FuelTanksVecEnv

    return FuelTanksVecEnv(n_envs, faults=target, seed=seed, sensor_noise=sensor_noise)


def load_model(zip_bytes: bytes) -> Any:
    """An SB3 PPO from its zip bytes (CPU)."""
    from stable_baselines3 import PPO

    return PPO.load(io.BytesIO(zip_bytes), device="cpu")


class _Curves:
    """Per-step raw reward, components and episode ends of the plants, in environment-step order.

    Each vector step adds one row per plant; :meth:`arrays` flattens them row-major, so entry k of a
    curve is the k-th environment step of the budget (plant ``k % n_envs`` at vector step
    ``k // n_envs``). Rewards are the plant's own (unscaled) equation 4, from the raw environment.
    """

    def __init__(self, raw_env: Any) -> None:
        self.raw_env = raw_env
        self.reward: list[np.ndarray] = []
        self.components: dict[str, list[np.ndarray]] = {name: [] for name in COMPONENTS}
        self.episode_end: list[np.ndarray] = []

    def record(self, dones: np.ndarray) -> None:
        """Store the step the raw environment has just taken."""
        from simulator.reward import total_reward

        components = {k: np.asarray(v, dtype=np.float64) for k, v in self.raw_env.last_components.items()}
        self.reward.append(np.asarray(total_reward(components), dtype=np.float64))
        for name in COMPONENTS:
            self.components[name].append(components[name])
        self.episode_end.append(np.asarray(dones, dtype=bool))

    def arrays(self, length: int, n_envs: int) -> dict[str, np.ndarray]:
        out = {"reward": np.concatenate(self.reward).astype(np.float32)[:length]}
        for name in COMPONENTS:
            out[name] = np.concatenate(self.components[name]).astype(np.float32)[:length]
        out["episode_end"] = np.concatenate(self.episode_end)[:length]
        out["n_envs"] = np.array(n_envs)
        if out["reward"].size != length:
            raise RuntimeError(f"run produced {out['reward'].size} steps, expected {length}")
        return out


def _recorder(curves: _Curves) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class CurveRecorder(BaseCallback):
        """Records every vector step PPO takes during learn()."""

        def _on_step(self) -> bool:
            curves.record(self.locals["dones"])
            return True

    return CurveRecorder()


def _scratch_model(env: Any, seed: int) -> Any:
    """A PPO of the one configuration, freshly initialised, on ``env``."""
    from service.rl.training import make_ppo

    return make_ppo(env, seed=seed)


def _rule(rule: str, target: str, config: ExperimentConfig, seed: int) -> Any:
    """The rule baselines of :mod:`service.reuse.rules` (the MPC with the configured horizon)."""
    from service.reuse.rules import ModelPredictive, make_rule

    if rule == "mpc":
        return ModelPredictive(target, horizon=config.mpc_horizon)
    return make_rule(rule, target, seed=seed)


def execute_run(run: Run, config: ExperimentConfig, policies: Mapping[str, bytes]) -> dict[str, np.ndarray]:
    """Compute one run's result (what a worker does). Pure function of its arguments."""
    import torch

    torch.set_num_threads(1)
    started = time.perf_counter()
    out: dict[str, np.ndarray] = {}
    if run.kind == "zero-shot":
        from service.rl.training import evaluate

        evaluation = evaluate(load_model(policies[run.start]), run.target,
                              episodes=config.zero_shot_episodes, seed=ZERO_SHOT_SEED,
                              sensor_noise=config.sensor_noise)
        out["returns"] = np.asarray(evaluation["returns"], dtype=np.float64)
        out["seconds"] = np.array(time.perf_counter() - started)
        return out
    if run.kind in ("buffer", "finetune", "vanilla"):
        from service.experiments.live import execute_live

        out.update(execute_live(run, config, policies))
        out["seconds"] = np.array(time.perf_counter() - started)
        return out
    n_envs = config.plants
    env = _make_env(run.target, run.seed, n_envs, config.sensor_noise)
    curves = _Curves(env)
    length = config.span
    if run.kind == "scratch":
        model = _scratch_model(env, run.seed)
        model.learn(total_timesteps=length, callback=_recorder(curves))
    else:  # rule
        controller = _rule(run.start, run.target, config, run.seed)
        obs = env.reset()
        for _ in range(length // n_envs):
            valves = np.asarray(controller.act(np.asarray(obs, dtype=np.float64)), dtype=np.int8)
            obs, _, dones, _ = env.step(valves.reshape(n_envs, 6))
            curves.record(dones)
    env.close()
    out.update(curves.arrays(length, n_envs))
    out["seconds"] = np.array(time.perf_counter() - started)
    return out


# --------------------------------------------------------------------------------------------------
# Executing many runs: in-process, local worker processes, or Ray
# --------------------------------------------------------------------------------------------------


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _progress(total: int, initial: int, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(
        total=total,
        initial=initial,
        unit="step",
        unit_scale=True,
        desc="F-matrix",
        disable=not enabled,
        smoothing=0.05,
        dynamic_ncols=True,
    )


def _tasks(pending: Sequence[Run], config: ExperimentConfig, cohort_size: int) -> list[list[Run]]:
    """What the workers compute: cohorts of learning runs (cohort engine) and single runs, longest first
    so that the workers finish together."""
    adapt = [r for r in pending if r.kind == "adapt"]
    pending = [r for r in pending if r.kind != "adapt"]
    if config.engine == "cohort":
        from service.experiments.cohort_runs import COHORT_KINDS, plan_cohorts

        tasks = plan_cohorts(pending, cohort_size) + [[r] for r in pending if r.kind not in COHORT_KINDS]
    else:
        tasks = [[r] for r in pending]
    tasks += adapt_tasks(adapt)
    return sorted(tasks, key=lambda task: -sum(r.steps(config) for r in task))


#: Buffers (target, seed) per adapt task: each is identified, ranked and rehearsed for every library
#: in turn, then all their runs fly together (MPC planned for all their plants at once).
ADAPT_TASK_BUFFERS = 10


def adapt_tasks(runs: Sequence[Run], buffers: int = ADAPT_TASK_BUFFERS) -> list[list[Run]]:
    """``adapt`` runs in tasks of at most ``buffers`` buffers, every run of a buffer in one task (they
    share its identification, and equal flights are flown once)."""
    groups: dict[tuple[str, int], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.target, run.seed), []).append(run)
    keys = list(groups)
    return [[run for key in keys[i:i + buffers] for run in groups[key]] for i in range(0, len(keys), buffers)]


def execute_task(task: Sequence[Run], config: ExperimentConfig, policies: Mapping[str, bytes]
                 ) -> list[tuple[Run, dict[str, np.ndarray]]]:
    """One worker's job: a cohort of runs (cohort engine), a task of adapt runs, or a single run."""
    from service.experiments.cohort_runs import COHORT_KINDS, execute_cohort

    if task[0].kind == "adapt":
        from service.experiments.twin_runs import execute_adapt

        return list(zip(task, execute_adapt(task, config, policies), strict=True))

    if config.engine == "cohort" and task[0].kind in COHORT_KINDS:
        return list(zip(task, execute_cohort(task, config, policies), strict=True))
    return [(run, execute_run(run, config, policies)) for run in task]


def compute_runs(
    runs: Sequence[Run],
    config: ExperimentConfig,
    policies: PolicySet,
    cache: RunCache,
    workers: int = 2,
    ray_address: str | None = None,
    progress: bool = True,
    cohort_size: int = DEFAULT_COHORT_SIZE,
) -> dict[str, float]:
    """Compute every run whose result is not cached yet; returns timing figures.

    The progress bar counts environment steps, so its remaining-time estimate is steps left over the
    measured step rate. With the cohort engine, learning runs of one kind are computed ``cohort_size``
    at a time; each run's result is cached as soon as its task ends.
    """
    digests = {run: run_hash(run, config, policies) for run in runs}
    pending = [r for r in runs if not cache.has(r, digests[r])]
    tasks = _tasks(pending, config, cohort_size)
    total_steps = sum(r.steps(config) for r in runs)
    pending_steps = sum(r.steps(config) for r in pending)
    logger.info("F-matrix: %d runs, %d cached, %d to compute (%d steps) in %d tasks",
                len(runs), len(runs) - len(pending), len(pending), pending_steps, len(tasks))
    started = time.perf_counter()
    bar = _progress(total_steps, total_steps - pending_steps, progress)
    bar.set_postfix_str(f"{len(pending)} runs left")
    zips = dict(policies.zips)
    done_runs = 0

    def finish(run: Run, result: dict[str, np.ndarray]) -> None:
        nonlocal done_runs
        cache.save(run, digests[run], result)
        done_runs += 1
        bar.update(run.steps(config))
        bar.set_postfix_str(f"{len(pending) - done_runs} runs left")

    try:
        if not tasks:
            pass
        elif ray_address is not None:
            _compute_with_ray(tasks, config, zips, ray_address, workers, finish)
        elif workers <= 1:
            _init_worker()
            for task in tasks:
                for run, result in execute_task(task, config, zips):
                    finish(run, result)
        else:
            _compute_with_processes(tasks, config, zips, workers, finish)
    finally:
        bar.close()
    seconds = time.perf_counter() - started
    return {
        "runs": float(len(runs)),
        "computed": float(len(pending)),
        "computed_steps": float(pending_steps),
        "seconds": seconds,
        "steps_per_second": pending_steps / seconds if pending and seconds > 0 else float("nan"),
    }


def _compute_with_processes(
    tasks: Sequence[Sequence[Run]],
    config: ExperimentConfig,
    zips: dict[str, bytes],
    workers: int,
    finish: Callable[[Run, dict[str, np.ndarray]], None],
) -> None:
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker) as pool:
        queue = list(tasks)
        running: dict[Future, Sequence[Run]] = {}
        # Keep a bounded number in flight so that a Ctrl-C loses little and memory stays flat.
        while queue or running:
            while queue and len(running) < 2 * workers:
                task = queue.pop(0)
                running[pool.submit(execute_task, task, config, zips)] = task
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for future in finished:
                running.pop(future)
                for run, result in future.result():
                    finish(run, result)


def _compute_with_ray(
    tasks: Sequence[Sequence[Run]],
    config: ExperimentConfig,
    zips: dict[str, bytes],
    address: str,
    workers: int,
    finish: Callable[[Run, dict[str, np.ndarray]], None],
) -> None:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is an optional extra
        raise RuntimeError("--ray-address needs Ray: pip install 'ftc[ray]'") from exc
    started_here = not ray.is_initialized()
    if address == "local":  # a fresh single-machine instance, gone when the run ends
        ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(execute_task)
        zips_ref = ray.put(zips)
        refs = {remote.remote(task, config, zips_ref): task for task in tasks}  # type: ignore[arg-type]
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                refs.pop(ref)
                for run, result in ray.get(ref):
                    finish(run, result)
    finally:
        if started_here:
            ray.shutdown()


def load_results(
    runs: Iterable[Run], config: ExperimentConfig, policies: PolicySet, cache: RunCache
) -> dict[Run, dict[str, np.ndarray]]:
    """Every run's cached result (after :func:`compute_runs`)."""
    return {run: cache.load(run, run_hash(run, config, policies)) for run in runs}

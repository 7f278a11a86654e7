"""Library training and evaluation with the one PPO configuration (method.md, "PPO settings").

Everything that learns a policy -- the library (``ftc train``), online fine-tuning after a fault, the
experiments -- builds its PPO with :func:`make_ppo` from :data:`PPO_CONFIG` (both defined in
:mod:`service.rl.ppo` and re-exported here), so there is exactly one configuration: the paper's
6-96-96 tanh actor and critic, Adam, gamma 0.99, clip 0.2, entropy 0.01, Monte-Carlo returns, 500
steps per update and 10 epochs, plus what the paper leaves open (reward scale 0.01, 10 plants x 50
steps per rollout, lr 1e-3, 200,000 steps, closed-by-default valves, checkpoint selection, 2
restarts). docs/training.md describes the settings; docs/tuning.md records why each has its value.

- :func:`train_policy` trains one policy with SB3's ``learn()``; :func:`train_cohort` trains several
  (fault, seed) runs at once as one :class:`~service.rl.cohort.PPOCohort`. Both keep the weights of
  the best checkpoint on ``select_episodes`` validation episodes (seeds from :data:`VALIDATION_SEED`,
  disjoint from the evaluation's :data:`EVAL_SEED`); with ``restarts`` > 1 each result is the best of
  that many runs (seeds :func:`restart_seed`) on the same episodes. Results are ``(PPO, summary)``.
- :func:`train_many` runs :class:`TrainJob` s (``engine="cohort"``, the default, or ``"sb3"``) on local
  worker processes (spawn start method, one torch thread each) or, with a Ray address, one Ray task per
  cohort. Workers return SB3 zip bytes; only the caller writes to the library, one
  transaction per policy, so an interrupted run leaves no half-written policy.
- The two engines give different, equally distributed runs for the same seed (the cohort draws from its
  own per-run streams); the configuration hash tells them apart.
- :func:`evaluate` is deterministic (a valve is open when its Bernoulli probability exceeds 1/2, as
  SB3's ``deterministic=True``) over seeded episodes shared by every controller compared, learned
  policies and the rules of :mod:`service.reuse.rules` alike.

Size: evaluation, the two training paths and the job planner for workers or Ray stay together, as a
training job's summary carries the evaluation's figures; evaluation would be the first part to leave.
"""

from __future__ import annotations

import copy
import logging
import multiprocessing
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from service.rl.cohort import CohortRun, PPOCohort
from service.rl.ppo import (  # noqa: F401 - the one configuration, re-exported for its users
    _PPO_KEYS,
    PPO_CONFIG,
    REWARD_SCALE,
    ROLLOUT_STEPS,
    ScaledReward,
    _has_monitor,
    closed_by_default,
    config_hash,
    make_ppo,
    scale_reward,
)
from service.vocabulary import Engine

logger = logging.getLogger(__name__)

#: Seeds of the evaluation episodes: episode i is reset with seed EVAL_SEED + i.
EVAL_SEED = 10_000
EVAL_EPISODES = 10
#: Seeds of the validation episodes that pick a training checkpoint (disjoint from the EVAL_SEED ones).
VALIDATION_SEED = 20_000
#: How library runs are computed: ``cohort`` trains many runs in lockstep (service/rl/cohort.py, the
#: default: several times the throughput), ``sb3`` one Stable-Baselines3 ``learn()`` per run.
ENGINES = tuple(Engine)


def _act_batch(controller: Any, levels: np.ndarray, deterministic: bool) -> np.ndarray:
    if hasattr(controller, "predict"):
        actions, _ = controller.predict(levels, deterministic=deterministic)
        return np.asarray(actions, dtype=np.int8).reshape(-1, 6)
    return np.asarray(controller.act(levels), dtype=np.int8).reshape(-1, 6)


def evaluate(
    policy_or_rule: Any,
    fault: Any = None,
    episodes: int = EVAL_EPISODES,
    seed: int = EVAL_SEED,
    deterministic: bool = True,
    sensor_noise: float = 0.0,
) -> dict[str, Any]:
    """Mean return of a PPO model (or a rule from :mod:`service.reuse.rules`) on ``fault``.

    Episode i starts from ``env.reset(seed=seed + i)`` on FuelTanks-v0 with ``fault`` and runs until it
    terminates or truncates; all episodes advance together (one batched policy call per step). Returns
    ``mean_return``, ``std_return``, ``returns``, ``lengths``, ``components`` (per-episode sums of each
    reward component, averaged over episodes), ``episodes``, ``seed``, ``deterministic``.
    ``sensor_noise`` (m): the policy or rule acts on noisy level readings; the returns are the plant's.
    """
    from simulator.env import FuelTanksEnv

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    envs = [FuelTanksEnv(sensor_noise=sensor_noise) for _ in range(episodes)]  # it acts on the readings
    options = {"fault": fault} if fault is not None else None
    levels = np.stack([env.reset(seed=seed + i, options=options)[0] for i, env in enumerate(envs)])
    alive = np.ones(episodes, dtype=bool)
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=int)
    components: dict[str, np.ndarray] = {}
    while alive.any():
        valves = _act_batch(policy_or_rule, levels, deterministic)
        for i in np.flatnonzero(alive):
            next_levels, reward, terminated, truncated, info = envs[i].step(valves[i])
            returns[i] += reward
            lengths[i] += 1
            for name, value in info.get("components", {}).items():
                components.setdefault(name, np.zeros(episodes))[i] += value
            levels[i] = next_levels
            if terminated or truncated:
                alive[i] = False
    return {
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "returns": returns.tolist(),
        "lengths": lengths.tolist(),
        "components": {name: float(v.mean()) for name, v in components.items()},
        "episodes": episodes,
        "seed": seed,
        "deterministic": deterministic,
    }


# ----------------------------------------------------------------------------------------- training
class _Progress(BaseCallback):
    """Records the training curve (mean raw episode return per update) and reports steps done."""

    def __init__(self, report: Callable[[int], None] | None) -> None:
        super().__init__()
        self.report = report
        self.curve: list[tuple[int, float]] = []
        self._episode_returns: list[float] = []

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            episode = info.get("episode")
            if episode is not None:
                self._episode_returns.append(float(episode["r"]))
        return True

    def _on_rollout_end(self) -> None:
        if self._episode_returns:
            self.curve.append((int(self.num_timesteps), float(np.mean(self._episode_returns[-20:]))))
        if self.report is not None:
            self.report(int(self.num_timesteps))


class _BestCheckpoint(BaseCallback):
    """Keeps the policy weights with the best deterministic return on the validation episodes.

    Every ``every`` environment steps (and once more after the last update, :meth:`finish`) the policy
    is evaluated on ``episodes`` episodes seeded from :data:`VALIDATION_SEED`; the best weights so far
    are kept. The untrained policy is not a candidate: what is selected has learned.
    """

    def __init__(self, fault: Any, every: int, episodes: int) -> None:
        super().__init__()
        self.fault = fault
        self.every = int(every)
        self.episodes = int(episodes)
        self.next_at = self.every
        self.best_return = -np.inf
        self.best_step = 0
        self.best_state: dict[str, Any] | None = None
        self.history: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.num_timesteps >= self.next_at:
            self._consider()
            while self.next_at <= self.num_timesteps:
                self.next_at += self.every

    def _consider(self) -> None:
        value = evaluate(self.model, self.fault, episodes=self.episodes, seed=VALIDATION_SEED)["mean_return"]
        self.history.append((int(self.model.num_timesteps), float(value)))
        if value > self.best_return:
            self.best_return = float(value)
            self.best_step = int(self.model.num_timesteps)
            self.best_state = copy.deepcopy(self.model.policy.state_dict())

    def finish(self) -> None:
        """Evaluate the final weights too, then load the best weights into the model."""
        if not self.history or self.history[-1][0] != self.model.num_timesteps:
            self._consider()
        if self.best_state is not None:
            self.model.policy.load_state_dict(self.best_state)


def _fault_object(fault: Any) -> Any:
    from simulator.faults import CATALOGUE, parse_fault

    return CATALOGUE[0] if fault is None else parse_fault(fault)


def train_policy(
    fault: Any = None,
    steps: int | None = None,
    seed: int = 0,
    *,
    config: dict[str, Any] | None = None,
    progress: Callable[[int], None] | None = None,
    evaluate_episodes: int = EVAL_EPISODES,
) -> tuple[PPO, dict[str, Any]]:
    """Learn a policy for ``fault`` (None = nominal) from scratch with the one PPO configuration.

    :param steps: environment-step budget (default ``PPO_CONFIG["total_steps"]``)
    :param seed: fixes the environments' resets and PPO's randomness
    :param config: overrides of :data:`PPO_CONFIG` (the tuning sweep uses this; the library does not)
    :param progress: called with the steps done after every update
    :return: the model and a JSON-ready summary (fault, seed, steps, config hash, wall time, env-steps/s,
        training curve, deterministic evaluation)
    """
    from service.rl.vecenv import FuelTanksVecEnv

    overrides = dict(config or {})
    full_config = {**PPO_CONFIG, **overrides}
    budget = int(steps if steps is not None else full_config["total_steps"])
    if budget < 1:
        raise ValueError(f"steps must be >= 1, got {budget}")
    restarts = int(full_config.get("restarts") or 1)
    if restarts > 1:  # K runs, keep the best on the validation episodes (as train_cohort does)
        single = {**overrides, "restarts": 1}
        tried = [train_policy(fault, budget, restart_seed(seed, k), config=single, progress=progress,
                              evaluate_episodes=evaluate_episodes) for k in range(restarts)]
        best = max(range(restarts), key=lambda k: (tried[k][1].get("selection", {}).get("validation_return",
                                                                                         0.0), -k))
        model, summary = tried[best]
        summary.update(seed=int(seed), config_hash=config_hash(full_config, budget), restarts=[
            {"run_seed": restart_seed(seed, k), "validation_return": t[1].get("selection", {}).get(
                "validation_return"), "chosen": k == best} for k, t in enumerate(tried)])
        return model, summary
    fault_obj = _fault_object(fault)
    env = FuelTanksVecEnv(int(full_config["n_envs"]), faults=fault_obj, seed=seed)
    model = make_ppo(env, seed=seed, **{k: v for k, v in overrides.items() if k != "n_envs"})
    callback = _Progress(progress)
    callbacks: list[BaseCallback] = [callback]
    selector = None
    if full_config["select_every"]:
        selector = _BestCheckpoint(fault_obj, int(full_config["select_every"]),
                                   int(full_config["select_episodes"]))
        callbacks.append(selector)
    started = time.perf_counter()
    model.learn(total_timesteps=budget, callback=CallbackList(callbacks), progress_bar=False)
    if selector is not None:
        selector.finish()
    wall = time.perf_counter() - started
    summary = _summary(model, fault_obj, seed, budget, config_hash(full_config, budget), wall,
                       model.num_timesteps / wall, callback.curve, evaluate_episodes)
    if selector is not None:
        summary["selection"] = {"step": selector.best_step, "validation_return": selector.best_return,
                                "validation_seed": VALIDATION_SEED, "history": selector.history}
    env.close()
    return model, summary


def _summary(model: PPO, fault_obj: Any, seed: int, budget: int, digest: str, wall: float, rate: float,
             curve: list[tuple[int, float]], evaluate_episodes: int) -> dict[str, Any]:
    """The training summary the library stores, with the deterministic evaluation of ``model``."""
    evaluation = evaluate(model, fault_obj, episodes=evaluate_episodes)
    return {
        "fault": fault_obj.name,
        "fault_key": fault_obj.key,
        "seed": int(seed),
        "steps": int(model.num_timesteps),
        "budget": budget,
        "config_hash": digest,
        "wall_s": round(wall, 3),
        "env_steps_per_s": round(rate, 1),
        "curve": curve,
        "final_train_return": curve[-1][1] if curve else None,
        "mean_return": evaluation["mean_return"],
        "evaluation": {k: evaluation[k] for k in ("mean_return", "std_return", "episodes", "seed")},
    }


def restart_seed(seed: int, restart: int) -> int:
    """Seed of restart ``restart`` of a job seeded ``seed`` (restart 0 is the job's own seed)."""
    return int(seed) + 1_000_003 * int(restart)


def train_cohort(
    runs: Sequence[tuple[Any, int]],
    steps: int | None = None,
    *,
    config: dict[str, Any] | None = None,
    progress: Callable[[int, int], None] | None = None,
    evaluate_episodes: int = EVAL_EPISODES,
) -> list[tuple[PPO, dict[str, Any]]]:
    """:func:`train_policy` for several (fault, seed) runs at once, as one cohort
    (:class:`~service.rl.cohort.PPOCohort`).

    Same configuration, budget, checkpoint selection (every ``select_every`` steps, on the validation
    episodes, the best weights of each run kept) and final evaluation (:func:`evaluate` of the SB3
    model) as :func:`train_policy`; the summaries have the same fields plus ``engine`` and
    ``cohort_size`` (``env_steps_per_s`` counts the whole cohort). With ``restarts`` = K > 1 in the
    configuration each job is K runs (seeds :func:`restart_seed`) and keeps the one whose selected
    checkpoint did best on the validation episodes (``restarts`` in the summary lists them all).
    ``progress(member index, steps done)`` is called after every update for every cohort member.
    """

    overrides = dict(config or {})
    full_config = {**PPO_CONFIG, **overrides}
    budget = int(steps if steps is not None else full_config["total_steps"])
    if budget < 1:
        raise ValueError(f"steps must be >= 1, got {budget}")
    faults = [_fault_object(fault) for fault, _ in runs]
    restarts = int(full_config.get("restarts") or 1)
    if restarts < 1:
        raise ValueError(f"restarts must be >= 1, got {restarts}")
    members = [CohortRun(fault, restart_seed(int(seed), k))
               for fault, (_, seed) in zip(faults, runs, strict=True) for k in range(restarts)]
    cohort = PPOCohort(members, config={k: v for k, v in overrides.items() if k != "restarts"})
    R, E = cohort.n_runs, cohort.n_envs
    running = np.zeros(R * E)
    episodes: list[list[float]] = [[] for _ in range(R)]
    curves: list[list[tuple[int, float]]] = [[] for _ in range(R)]

    def on_step(out: dict[str, Any]) -> None:
        running[:] += out["reward"]
        for row in out["done_rows"].tolist():
            episodes[row // E].append(float(running[row]))
            running[row] = 0.0

    select_every = int(full_config["select_every"] or 0)
    best_return = np.full(R, -np.inf)
    best_step = np.zeros(R, dtype=int)
    best_state: list[dict[str, torch.Tensor] | None] = [None] * R
    history: list[list[tuple[int, float]]] = [[] for _ in range(R)]
    next_at = [select_every]

    def consider() -> None:
        values = cohort.evaluate(int(full_config["select_episodes"]), VALIDATION_SEED)
        for r, value in enumerate(values.tolist()):
            history[r].append((int(cohort.num_timesteps), float(value)))
            if value > best_return[r]:
                best_return[r], best_step[r] = value, cohort.num_timesteps
                best_state[r] = cohort.state_dict(r)

    def on_update(_: Any) -> None:
        for r in range(R):
            if episodes[r]:
                curves[r].append((int(cohort.num_timesteps), float(np.mean(episodes[r][-20:]))))
            if progress is not None:
                progress(r, int(cohort.num_timesteps))
        if select_every and cohort.num_timesteps >= next_at[0]:
            consider()
            while next_at[0] <= cohort.num_timesteps:
                next_at[0] += select_every

    started = time.perf_counter()
    cohort.learn(budget, on_step=on_step, on_update=on_update)
    if select_every:
        if not history[0] or history[0][-1][0] != cohort.num_timesteps:
            consider()
        for r, state in enumerate(best_state):
            if state is not None:
                cohort.load_state(r, state)
    wall = time.perf_counter() - started
    results = []
    for job, (fault_obj, (_, seed)) in enumerate(zip(faults, runs, strict=True)):
        group = range(job * restarts, (job + 1) * restarts)
        r = max(group, key=lambda k: (best_return[k] if select_every else k == group[0], -k))
        model = cohort.to_sb3(r, seed=int(seed))
        summary = _summary(model, fault_obj, seed, budget, config_hash({**full_config, "engine": "cohort"},
                                                                       budget),
                           wall, R * cohort.num_timesteps / wall, curves[r], evaluate_episodes)
        summary.update(engine="cohort", cohort_size=R)
        if select_every:
            summary["selection"] = {"step": int(best_step[r]), "validation_return": float(best_return[r]),
                                    "validation_seed": VALIDATION_SEED, "history": history[r]}
        if restarts > 1:
            summary["restarts"] = [{"run_seed": members[k].seed, "validation_return": float(best_return[k]),
                                    "step": int(best_step[k]), "chosen": k == r} for k in group]
        results.append((model, summary))
    return results


# ---------------------------------------------------------------------------------- many policies
@dataclass(frozen=True)
class TrainJob:
    """One library policy to learn: a fault (catalogue index, name or spec), a seed and a budget."""

    fault: Any
    seed: int
    steps: int
    config: dict[str, Any] = field(default_factory=dict)
    engine: str = "cohort"

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")

    @property
    def name(self) -> str:
        """Library name of the policy: the fault's name."""
        return str(_fault_object(self.fault).name)

    @property
    def fault_key(self) -> str:
        return str(_fault_object(self.fault).key)

    @property
    def config_hash(self) -> str:
        """Identity of the configuration, budget and engine (SB3 runs keep the hash they always had)."""
        body = {**PPO_CONFIG, **self.config}
        if self.engine != "sb3":
            body["engine"] = self.engine
        return config_hash(body, self.steps)

    def hyperparameters(self) -> dict[str, Any]:
        """What the library records as the policy's hyperparameters."""
        return {**PPO_CONFIG, **self.config, "total_steps": self.steps, "engine": self.engine,
                "config_hash": self.config_hash}


@dataclass
class TrainedPolicy:
    """A finished job: the policy as SB3 zip bytes and the training summary."""

    job: TrainJob
    artifact: bytes
    summary: dict[str, Any]


def _worker_init() -> None:
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)


def run_job(job: TrainJob, index: int = 0, progress_queue: Any = None) -> TrainedPolicy:
    """Train one job in this process with SB3 (what each worker runs); reports ``(index, steps)``."""
    from library_store.serialization import model_to_bytes

    torch.set_num_threads(1)

    def report(steps: int) -> None:
        if progress_queue is not None:
            progress_queue.put((index, steps))

    model, summary = train_policy(job.fault, job.steps, job.seed, config=job.config, progress=report)
    return TrainedPolicy(job=job, artifact=model_to_bytes(model), summary=summary)


def run_cohort_jobs(jobs: Sequence[TrainJob], indices: Sequence[int], progress_queue: Any = None
                    ) -> list[TrainedPolicy]:
    """Train ``jobs`` (same configuration and budget) as one cohort in this process; reports
    ``(indices[k], steps)`` for each job after every update."""
    from library_store.serialization import model_to_bytes

    torch.set_num_threads(1)
    last = [0]

    def report(run: int, steps: int) -> None:
        # one message per update for the whole cohort (the steps are the same for every run)
        if progress_queue is not None and run == 0 and steps != last[0]:
            last[0] = steps
            for index in indices:
                progress_queue.put((index, steps))

    first = jobs[0]
    trained = train_cohort([(job.fault, job.seed) for job in jobs], first.steps, config=first.config,
                           progress=report)
    return [TrainedPolicy(job=job, artifact=model_to_bytes(model), summary=summary)
            for job, (model, summary) in zip(jobs, trained, strict=True)]


@dataclass(frozen=True)
class _Task:
    """What one worker computes: one SB3 job, or several cohort jobs together."""

    indices: tuple[int, ...]
    jobs: tuple[TrainJob, ...]

    def run(self, progress_queue: Any = None) -> list[tuple[int, TrainedPolicy]]:
        if self.jobs[0].engine == "sb3":
            return [(self.indices[0], run_job(self.jobs[0], self.indices[0], progress_queue))]
        return list(zip(self.indices, run_cohort_jobs(self.jobs, self.indices, progress_queue), strict=True))


def _run_task(task: _Task, progress_queue: Any = None) -> list[tuple[int, TrainedPolicy]]:
    return task.run(progress_queue)


def plan_tasks(jobs: Sequence[TrainJob], workers: int) -> list[_Task]:
    """SB3 jobs one per task; cohort jobs grouped by configuration and budget, each group split into
    ``workers`` cohorts of near-equal size (so the workers finish together)."""
    tasks: list[_Task] = []
    groups: dict[str, list[int]] = {}
    for index, job in enumerate(jobs):
        if job.engine == "sb3":
            tasks.append(_Task((index,), (job,)))
        else:
            groups.setdefault(job.config_hash, []).append(index)
    for indices in groups.values():
        parts = min(max(1, workers), len(indices))
        for k in range(parts):
            chunk = indices[k::parts]
            tasks.append(_Task(tuple(chunk), tuple(jobs[i] for i in chunk)))
    return tasks


def _drain(progress_queue: Any, on_progress: Callable[[int, int], None], stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            index, steps = progress_queue.get(timeout=0.2)
        except queue.Empty:
            continue
        except (EOFError, OSError):
            return
        on_progress(index, steps)


def train_many(
    jobs: Sequence[TrainJob],
    workers: int = 2,
    ray_address: str | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> Iterator[tuple[int, TrainedPolicy]]:
    """Train ``jobs`` in parallel and yield ``(job index, result)`` as each finishes.

    Jobs are grouped into tasks (:func:`plan_tasks`: a cohort of jobs per worker, or one SB3 job per
    task). Local worker processes (spawn) by default; with ``ray_address`` (``auto``, ``local`` for a
    fresh local instance, or ``ray://host:port`` / ``host:port``) one Ray task per task.
    ``on_progress(index, steps)`` is called in the parent as local workers finish updates (Ray jobs
    report on completion). Interrupting the generator cancels the tasks not started and stops the pool.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    tasks = plan_tasks(jobs, workers)
    if ray_address:
        yield from _train_many_ray(tasks, ray_address, on_progress)
        return
    context = multiprocessing.get_context("spawn")
    manager = context.Manager() if on_progress is not None else None
    progress_queue = manager.Queue() if manager is not None else None
    stop = threading.Event()
    drainer = None
    if progress_queue is not None and on_progress is not None:
        drainer = threading.Thread(target=_drain, args=(progress_queue, on_progress, stop), daemon=True)
        drainer.start()
    pool = ProcessPoolExecutor(max_workers=min(workers, max(1, len(tasks))), mp_context=context,
                               initializer=_worker_init)
    try:
        pending = {pool.submit(_run_task, task, progress_queue): task for task in tasks}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                pending.pop(future)
                yield from future.result()
    finally:
        for future in list(locals().get("pending", {})):
            future.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        stop.set()
        if drainer is not None:
            drainer.join(timeout=2)
        if manager is not None:
            manager.shutdown()


def _train_many_ray(
    tasks: Sequence[_Task], address: str, on_progress: Callable[[int, int], None] | None
) -> Iterator[tuple[int, TrainedPolicy]]:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        raise RuntimeError("Ray is not installed: pip install 'ftc[ray]'") from exc
    started_here = not ray.is_initialized()
    if started_here:
        if address == "local":
            ray.init(include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    remote_task = ray.remote(num_cpus=1)(_run_task)
    try:
        refs = {remote_task.remote(task, None): task for task in tasks}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                refs.pop(ref)
                for index, result in ray.get(ref):
                    if on_progress is not None:
                        on_progress(index, int(result.summary["steps"]))
                    yield index, result
    finally:
        for ref in list(locals().get("refs", {})):
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()


def library_faults(spec: str) -> list[Any]:
    """Faults named on the command line: ``all``, a category (``valves50``), indices/names ``0,5,9``.

    The nominal fault is always included (first), because every library starts from it.

    :raises ValueError: naming the accepted forms
    """
    from simulator.faults import CATALOGUE, CATEGORIES, FaultSpecError, parse_fault

    spec = spec.strip()
    if spec == "all":
        selected = list(CATALOGUE)
    else:
        selected = []
        for part in (p.strip() for p in spec.split(",") if p.strip()):
            if part in CATEGORIES:
                selected.extend(CATALOGUE[i] for i in CATEGORIES[part])
                continue
            try:
                selected.append(parse_fault(int(part) if part.isdigit() else part))
            except FaultSpecError as exc:
                raise ValueError(
                    f"--faults: {part!r} is not 'all', a category ({', '.join(CATEGORIES)}), "
                    f"a catalogue index 0-{len(CATALOGUE) - 1} or a catalogue name ({exc})"
                ) from None
        if not selected:
            raise ValueError("--faults: give 'all', a category or a comma-separated list of faults")
    faults = [CATALOGUE[0]] + [f for f in selected if not f.is_nominal]
    unique: dict[str, Any] = {}
    for fault in faults:
        unique.setdefault(fault.key, fault)
    return list(unique.values())

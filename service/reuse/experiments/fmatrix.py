"""The F-matrix: every fine-tuning run the tables need, run once, cached on disk, looked up after.

A *run* is one :class:`Run` (what starts, on which target fault, with which seed); its result is a set
of per-step curves over the whole budget from fault onset (total reward, each reward component, and
the episode ends), or, for zero-shot runs, the episode returns. Kinds of run:

- ``buffer``: the extant policy on the faulty plant for N steps; the transitions the scorers rank on.
- ``finetune``: the buffer's N steps (the same steps, replayed from the same seed), then candidate
  ``start`` fine-tuned with PPO for the rest of the budget from the plant state the buffer left. This
  is what the controller does after picking ``start``: the buffer's steps count in the budget.
- ``vanilla``: the extant policy fine-tuned from fault onset for the whole budget (no buffer, no
  choice: the paper's Vanilla).
- ``scratch``: a randomly initialised policy trained from fault onset for the whole budget.
- ``rule``: a non-learning controller (``closed``, ``random``, ``mpc``) for the whole budget.
- ``zero-shot``: a candidate, deterministic, unchanged, for a few episodes: J0[l, f].

Pairing: a seed fixes the plant's resets (the environment is seeded with it) and the PPO randomness
(``make_ppo(env, seed)``), so every method meets the same initial levels in the same order.

Every fine-tuning uses :data:`service.reuse.training.PPO_CONFIG` through ``make_ppo``; a candidate's
weights are copied into a fresh model, so the optimiser state starts fresh for every candidate.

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
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.reuse.experiments.protocol import EXTANT

logger = logging.getLogger(__name__)

CACHE_SCHEMA = 1
RULES = ("closed", "random", "mpc")
RUN_KINDS = ("buffer", "finetune", "vanilla", "scratch", "rule", "zero-shot")
COMPONENTS = ("centre", "activity", "spread", "level", "deficit")
#: Seed of the zero-shot evaluation episodes (independent of the fine-tuning seeds).
ZERO_SHOT_SEED = 10_000


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that determines a run's result besides the run itself and the policies."""

    budget: int = 40_000
    buffer_steps: int = 500
    zero_shot_episodes: int = 3
    mpc_horizon: int = 5

    def __post_init__(self) -> None:
        if self.budget <= self.buffer_steps:
            raise ValueError(f"budget ({self.budget}) must exceed the buffer ({self.buffer_steps} steps)")
        if self.buffer_steps < 1:
            raise ValueError("buffer_steps must be >= 1")

    def fingerprint(self) -> dict[str, Any]:
        """What goes into every run's cache hash (includes the PPO configuration)."""
        from service.reuse.training import PPO_CONFIG

        return {"schema": CACHE_SCHEMA, **asdict(self), "ppo": _jsonable(PPO_CONFIG)}


@dataclass(frozen=True)
class Run:
    """One entry of the F-matrix (or of its reference rows)."""

    kind: str
    start: str
    target: str
    seed: int

    def __post_init__(self) -> None:
        if self.kind not in RUN_KINDS:
            raise ValueError(f"unknown run kind {self.kind!r}")

    def steps(self, config: ExperimentConfig) -> int:
        """Environment steps the run takes (for progress and time estimates)."""
        if self.kind == "buffer":
            return config.buffer_steps
        if self.kind == "zero-shot":
            return 300 * config.zero_shot_episodes
        return config.budget

    def label(self) -> str:
        """File-name-safe description."""
        return f"{self.kind}__{self.start}__{self.target}__s{self.seed}"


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


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, int | float | str | bool) or value is None:
        return value
    return repr(value)


def run_hash(run: Run, config: ExperimentConfig, policies: PolicySet) -> str:
    """Hash of everything that determines ``run``'s result."""
    used: dict[str, str] = {}
    if run.kind in ("buffer", "finetune", "vanilla"):
        used[EXTANT] = policies.sha256(EXTANT)
    if run.kind in ("finetune", "zero-shot"):
        used[run.start] = policies.sha256(run.start)
    payload = {"config": config.fingerprint(), "run": asdict(run), "policies": used}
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
        np.savez_compressed(tmp, **arrays)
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


def _make_env(target: str, seed: int) -> Any:
    """A one-plant SB3 VecEnv on the target fault, seeded (the next reset draws from ``seed``)."""
    from simulator.env import FuelTanksVecEnv

    env = FuelTanksVecEnv(1, faults=target, seed=seed)
    env.seed(seed)
    return env


def load_model(zip_bytes: bytes) -> Any:
    """An SB3 PPO from its zip bytes (CPU)."""
    from stable_baselines3 import PPO

    return PPO.load(io.BytesIO(zip_bytes), device="cpu")


class _Curves:
    """Accumulates per-step reward, components and episode ends of a one-plant VecEnv."""

    def __init__(self) -> None:
        self.reward: list[float] = []
        self.components: dict[str, list[float]] = {name: [] for name in COMPONENTS}
        self.episode_end: list[bool] = []

    def add(self, reward: float, info: Mapping[str, Any], done: bool) -> None:
        self.reward.append(float(reward))
        components = info.get("components", {})
        for name in COMPONENTS:
            self.components[name].append(float(components.get(name, np.nan)))
        self.episode_end.append(bool(done))

    def extend(self, other: _Curves) -> None:
        self.reward += other.reward
        for name in COMPONENTS:
            self.components[name] += other.components[name]
        self.episode_end += other.episode_end

    def arrays(self, length: int) -> dict[str, np.ndarray]:
        out = {"reward": np.asarray(self.reward[:length], dtype=np.float32)}
        for name in COMPONENTS:
            out[name] = np.asarray(self.components[name][:length], dtype=np.float32)
        out["episode_end"] = np.asarray(self.episode_end[:length], dtype=bool)
        if out["reward"].size != length:
            raise RuntimeError(f"run produced {out['reward'].size} steps, expected {length}")
        return out


def _recorder(curves: _Curves) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class CurveRecorder(BaseCallback):
        """Records every environment step PPO takes during learn()."""

        def _on_step(self) -> bool:
            rewards = self.locals["rewards"]
            infos = self.locals["infos"]
            dones = self.locals["dones"]
            curves.add(float(rewards[0]), infos[0], bool(dones[0]))
            return True

    return CurveRecorder()


def _buffer_phase(env: Any, extant: Any, steps: int, seed: int) -> tuple[_Curves, dict[str, np.ndarray], Any]:
    """The extant policy controls the faulty plant for ``steps`` steps (sampled actions, seeded)."""
    import torch

    torch.manual_seed(seed)
    policy = extant.policy
    curves = _Curves()
    keys = ("levels", "valves", "rewards", "next_levels", "dones", "log_probs")
    rows: dict[str, list] = {k: [] for k in keys}
    obs = env.reset()
    done = np.ones(1, dtype=bool)
    for _ in range(steps):
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        with torch.no_grad():
            dist = policy.get_distribution(obs_t)
            action = dist.sample()
            log_prob = dist.log_prob(action)
        valves = action.cpu().numpy().astype(np.int8)
        next_obs, rewards, dones, infos = env.step(valves)
        done = np.asarray(dones, dtype=bool)
        after = infos[0].get("terminal_observation", next_obs[0]) if done[0] else next_obs[0]
        rows["levels"].append(np.asarray(obs[0], dtype=np.float64))
        rows["valves"].append(valves[0].astype(np.float64))
        rows["rewards"].append(float(rewards[0]))
        rows["next_levels"].append(np.asarray(after, dtype=np.float64))
        rows["dones"].append(float(done[0]))
        rows["log_probs"].append(float(np.asarray(log_prob).reshape(-1)[0]))
        curves.add(float(rewards[0]), infos[0], bool(done[0]))
        obs = next_obs
    buffer = {f"buffer_{k}": np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    return curves, buffer, (obs, done)


def _finetune(model: Any, steps: int, curves: _Curves, continue_from: Any = None) -> None:
    """PPO learn() for ``steps`` steps, continuing from a given plant state when one is given."""
    if continue_from is not None:
        obs, done = continue_from
        model._last_obs = obs
        model._last_episode_starts = np.asarray(done, dtype=bool)
        model.num_timesteps = 0
        model.learn(total_timesteps=steps, callback=_recorder(curves), reset_num_timesteps=False)
    else:
        model.learn(total_timesteps=steps, callback=_recorder(curves))


def _fresh_model(env: Any, seed: int, weights_from: bytes | None) -> Any:
    from service.reuse.training import make_ppo

    model = make_ppo(env, seed=seed)
    if weights_from is not None:
        model.policy.load_state_dict(load_model(weights_from).policy.state_dict())
    return model


def _rule_action(rule: str, target: str, config: ExperimentConfig, seed: int) -> Callable[[np.ndarray], Any]:
    if rule == "closed":
        return lambda levels: np.zeros(6, dtype=np.int8)
    if rule == "random":
        rng = np.random.default_rng(seed)
        return lambda levels: rng.integers(0, 2, size=6).astype(np.int8)
    if rule == "mpc":
        from simulator.faults import parse_fault

        from service.reuse.experiments.mpc import MpcController

        controller = MpcController(parse_fault(target).apply(), horizon=config.mpc_horizon)
        return controller.act
    raise ValueError(f"unknown rule {rule!r}; choose one of {', '.join(RULES)}")


def _zero_shot(zip_bytes: bytes, target: str, episodes: int) -> np.ndarray:
    from simulator.env import FuelTanksEnv

    model = load_model(zip_bytes)
    env = FuelTanksEnv()
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=ZERO_SHOT_SEED + episode, options={"fault": target})
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = bool(terminated or truncated)
        returns.append(total)
    return np.asarray(returns, dtype=np.float64)


def execute_run(run: Run, config: ExperimentConfig, policies: Mapping[str, bytes]) -> dict[str, np.ndarray]:
    """Compute one run's result (what a worker does). Pure function of its arguments."""
    import torch

    torch.set_num_threads(1)
    started = time.perf_counter()
    if run.kind == "zero-shot":
        out = {"returns": _zero_shot(policies[run.start], run.target, config.zero_shot_episodes)}
        out["seconds"] = np.array(time.perf_counter() - started)
        return out
    env = _make_env(run.target, run.seed)
    curves = _Curves()
    out: dict[str, np.ndarray] = {}
    if run.kind == "buffer":
        head, buffer, _ = _buffer_phase(env, load_model(policies[EXTANT]), config.buffer_steps, run.seed)
        curves.extend(head)
        out.update(buffer)
        length = config.buffer_steps
    elif run.kind == "finetune":
        head, _, state = _buffer_phase(env, load_model(policies[EXTANT]), config.buffer_steps, run.seed)
        curves.extend(head)
        model = _fresh_model(env, run.seed, policies[run.start])
        _finetune(model, config.budget - config.buffer_steps, curves, continue_from=state)
        length = config.budget
    elif run.kind in ("vanilla", "scratch"):
        weights = policies[EXTANT] if run.kind == "vanilla" else None
        model = _fresh_model(env, run.seed, weights)
        _finetune(model, config.budget, curves)
        length = config.budget
    else:  # rule
        act = _rule_action(run.start, run.target, config, run.seed)
        obs = env.reset()
        for _ in range(config.budget):
            valves = np.asarray(act(np.asarray(obs[0], dtype=np.float64)), dtype=np.int8).reshape(1, 6)
            obs, rewards, dones, infos = env.step(valves)
            curves.add(float(rewards[0]), infos[0], bool(dones[0]))
        length = config.budget
    env.close()
    out.update(curves.arrays(length))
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


def compute_runs(
    runs: Sequence[Run],
    config: ExperimentConfig,
    policies: PolicySet,
    cache: RunCache,
    workers: int = 2,
    ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, float]:
    """Compute every run whose result is not cached yet; returns timing figures.

    The progress bar counts environment steps, so its remaining-time estimate is steps left over the
    measured step rate. Longest runs go first so that workers finish together.
    """
    digests = {run: run_hash(run, config, policies) for run in runs}
    pending = sorted((r for r in runs if not cache.has(r, digests[r])), key=lambda r: -r.steps(config))
    total_steps = sum(r.steps(config) for r in runs)
    pending_steps = sum(r.steps(config) for r in pending)
    logger.info("F-matrix: %d runs, %d cached, %d to compute (%d steps)",
                len(runs), len(runs) - len(pending), len(pending), pending_steps)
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
        if not pending:
            pass
        elif ray_address is not None:
            _compute_with_ray(pending, config, zips, ray_address, finish)
        elif workers <= 1:
            _init_worker()
            for run in pending:
                finish(run, execute_run(run, config, zips))
        else:
            _compute_with_processes(pending, config, zips, workers, finish)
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
    pending: Sequence[Run],
    config: ExperimentConfig,
    zips: dict[str, bytes],
    workers: int,
    finish: Callable[[Run, dict[str, np.ndarray]], None],
) -> None:
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker) as pool:
        queue = list(pending)
        running: dict[Future, Run] = {}
        # Keep a bounded number in flight so that a Ctrl-C loses little and memory stays flat.
        while queue or running:
            while queue and len(running) < 2 * workers:
                run = queue.pop(0)
                running[pool.submit(execute_run, run, config, zips)] = run
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for future in finished:
                run = running.pop(future)
                finish(run, future.result())


def _compute_with_ray(
    pending: Sequence[Run],
    config: ExperimentConfig,
    zips: dict[str, bytes],
    address: str,
    finish: Callable[[Run, dict[str, np.ndarray]], None],
) -> None:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is an optional extra
        raise RuntimeError("--ray-address needs Ray: pip install 'ftc[ray]'") from exc
    ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(execute_run)
    zips_ref = ray.put(zips)
    refs = {remote.remote(run, config, zips_ref): run for run in pending}
    while refs:
        ready, _ = ray.wait(list(refs), num_returns=1)
        for ref in ready:
            finish(refs.pop(ref), ray.get(ref))


def load_results(
    runs: Iterable[Run], config: ExperimentConfig, policies: PolicySet, cache: RunCache
) -> dict[Run, dict[str, np.ndarray]]:
    """Every run's cached result (after :func:`compute_runs`)."""
    return {run: cache.load(run, run_hash(run, config, policies)) for run in runs}

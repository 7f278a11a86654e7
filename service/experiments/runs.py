"""What identifies an F-matrix run: the experiment's configuration and the run itself.

A leaf shared by the F-matrix (:mod:`service.experiments.fmatrix`), the cohort executor
(:mod:`service.experiments.cohort_runs`) and the evaluation, so that none of them imports another to
reach these definitions.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from service.rl.ppo import PPO_CONFIG
from service.settings import BUFFER_STEPS, FINETUNE_BUDGET
from service.vocabulary import Engine
from simulator.episode import MAX_EPISODE_STEPS
from simulator.reward import COMPONENTS  # noqa: F401 - the reward components the runs record

CACHE_SCHEMA = 1
ENGINES = tuple(Engine)
RULES = ("closed", "random", "mpc")
RUN_KINDS = ("buffer", "finetune", "vanilla", "scratch", "rule", "zero-shot")
#: PPO_CONFIG keys that do not affect any run of the F-matrix (library training only; it never calls
#: train_policy).
NOT_IN_FINGERPRINT = frozenset({"total_steps", "select_every", "select_episodes"})
#: Seed of the zero-shot evaluation episodes (independent of the fine-tuning seeds).
ZERO_SHOT_SEED = 10_000


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that determines a run's result besides the run itself and the policies.

    ``plants`` is how many plants learn in parallel (the rollout layout of the one PPO configuration,
    ``PPO_CONFIG["n_envs"]``, when 0); the budget and the buffer are environment steps over all of
    them together, so both must be multiples of it. ``plants=1`` is one plant, as online.
    ``engine`` says how learning runs are computed: ``cohort`` (many runs at once,
    :mod:`service.experiments.cohort_runs`) or ``sb3`` (one SB3 ``learn()`` per run, in
    :func:`execute_run`); the two draw their random numbers differently, so each has its own cache.
    """

    budget: int = FINETUNE_BUDGET
    buffer_steps: int = BUFFER_STEPS
    zero_shot_episodes: int = 3
    mpc_horizon: int = 10
    plants: int = 0
    engine: str = "cohort"

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.plants == 0:
            object.__setattr__(self, "plants", int(PPO_CONFIG["n_envs"]))
        if self.plants < 1:
            raise ValueError(f"plants must be >= 1, got {self.plants}")
        if self.buffer_steps < 1:
            raise ValueError("buffer_steps must be >= 1")
        if self.budget <= self.buffer_steps:
            raise ValueError(f"budget ({self.budget}) must exceed the buffer ({self.buffer_steps} steps)")
        for name in ("budget", "buffer_steps"):
            value = getattr(self, name)
            if value % self.plants:
                raise ValueError(f"{name} ({value}) must be a multiple of plants ({self.plants})")

    def fingerprint(self) -> dict[str, Any]:
        """What goes into every run's cache hash: this configuration and the PPO configuration.

        ``total_steps`` is left out of the PPO part: it is the library's training budget, which no
        run here uses (a run's budget is :attr:`budget`), so changing it must not void the cache.
        """
        ppo = {k: v for k, v in PPO_CONFIG.items() if k not in NOT_IN_FINGERPRINT}
        return {"schema": CACHE_SCHEMA, **asdict(self), "ppo": _jsonable(ppo)}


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
            return MAX_EPISODE_STEPS * config.zero_shot_episodes
        return config.budget

    def label(self) -> str:
        """File-name-safe description."""
        return f"{self.kind}__{self.start}__{self.target}__s{self.seed}"


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, int | float | str | bool) or value is None:
        return value
    return repr(value)

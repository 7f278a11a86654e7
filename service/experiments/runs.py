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
from service.vocabulary import DEFAULT_COHORT_SIZE, Engine  # noqa: F401 - re-exported
from simulator.episode import MAX_EPISODE_STEPS
from simulator.reward import COMPONENTS  # noqa: F401 - the reward components the runs record

CACHE_SCHEMA = 2  # 2: one plant per run, the buffer before the budget (the service's pipeline)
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

    A learning run is what the service does after a fault event (:mod:`service.control.pipeline`): one
    plant, ``buffer_steps`` steps of the extant policy, then ``budget`` steps of fine-tuning, so its
    curves span :attr:`span` steps from the event; every other method (rules, Scratch) is measured over
    the same span. ``plants`` is kept for the command line's old form: 0 or 1, both one plant (runs of
    ten plants learning together, the old layout, are gone: the service flies one stream).
    ``engine`` says how learning runs are computed: ``cohort`` (many runs at once,
    :mod:`service.experiments.cohort_runs`) or ``sb3`` (the lockstep controller itself,
    :mod:`service.experiments.live`); the two draw their random numbers differently, so each has its
    own cache.
    """

    budget: int = FINETUNE_BUDGET
    buffer_steps: int = BUFFER_STEPS
    zero_shot_episodes: int = 3
    mpc_horizon: int = 10
    plants: int = 1
    engine: str = "cohort"

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.plants not in (0, 1):
            raise ValueError(f"a learning run flies one plant, as the service does: plants must be 1, got "
                             f"{self.plants}")
        object.__setattr__(self, "plants", 1)
        if self.buffer_steps < 1:
            raise ValueError("buffer_steps must be >= 1")
        if self.budget < 1:
            raise ValueError(f"the fine-tuning budget must be >= 1 step, got {self.budget}")

    @property
    def span(self) -> int:
        """Steps from the fault event that every method's curve covers: the buffer, then the budget."""
        return self.buffer_steps + self.budget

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
        return config.span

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

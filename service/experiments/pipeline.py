"""One experiment end to end: trials -> F-matrix runs (cached) -> scorer picks -> unit outcomes.

:func:`run_experiment` is what ``ftc experiment`` calls; the report is written separately by
:func:`service.experiments.report.write_report` from the :class:`ExperimentResult`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.experiments.evaluation import UnitOutcome, evaluate_unit, runs_for
from service.experiments.fmatrix import (
    ExperimentConfig,
    PolicySet,
    Run,
    RunCache,
    compute_runs,
    load_model,
    load_results,
)
from service.experiments.protocol import DEFAULT_CATEGORIES, EXTANT, Trial, make_trials
from service.experiments.runs import DEFAULT_COHORT_SIZE
from service.settings import FINETUNE_BUDGET

logger = logging.getLogger(__name__)

DEFAULT_SCORERS = ("seed-critic", "seed-return")


@dataclass(frozen=True)
class ExperimentPlan:
    """What to run: splits, seeds, scorers, categories (and optionally a subset of targets)."""

    splits: tuple[str, ...] = ("single-mode", "novel")
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    scorers: tuple[str, ...] = DEFAULT_SCORERS
    categories: tuple[str, ...] = DEFAULT_CATEGORIES
    targets: tuple[str, ...] | None = None
    config: ExperimentConfig = field(default_factory=ExperimentConfig)
    #: issue 13's adaptation pipelines flown as rows (:data:`~service.experiments.runs.ADAPT_METHODS`)
    methods: tuple[str, ...] = ()
    #: the composite split's targets (default: :func:`~service.experiments.protocol.composite_targets`)
    composite: tuple[str, ...] | None = None
    #: the custom split's targets (``ftc experiment custom --targets-file``)
    custom: tuple[str, ...] | None = None
    #: the seeds the twin pipelines are flown on (None: every seed; a reduced run flies fewer)
    method_seeds: tuple[int, ...] | None = None

    @property
    def seeds_with_methods(self) -> tuple[int, ...]:
        """The seeds whose units have the twin pipelines' rows."""
        if self.method_seeds is None:
            return self.seeds
        return tuple(s for s in self.seeds if s in self.method_seeds)

    def __post_init__(self) -> None:
        from service.experiments.runs import ADAPT_METHODS

        unknown = [m for m in self.methods if m not in ADAPT_METHODS]
        if unknown:
            raise ValueError(f"unknown methods {unknown}; known: {', '.join(ADAPT_METHODS)}")
        if self.method_seeds is not None and not set(self.method_seeds) <= set(self.seeds):
            raise ValueError(f"method seeds {self.method_seeds} must be among the seeds {self.seeds}")

    def trials(self, faults_by_category: Mapping[str, Sequence[str]] | None = None) -> list[Trial]:
        """Every trial of every split in the plan."""
        out: list[Trial] = []
        for split in self.splits:
            extra = self.composite if split == "composite" else self.custom if split == "custom" else None
            out += make_trials(split, self.categories, faults_by_category, self.targets, extra)
        return out


@dataclass
class ExperimentResult:
    """Everything the report needs."""

    plan: ExperimentPlan
    trials: list[Trial]
    units: list[UnitOutcome]
    timing: dict[str, float]
    run_seconds: dict[str, list[float]]
    buffers: dict[tuple[str, int], Any]
    policies: PolicySet
    wall_seconds: float
    workers: int
    command: str = ""


def policies_from_store(store: Any, names: Sequence[str]) -> PolicySet:
    """The active library policy of each named catalogue fault (``nominal`` = the extant policy).

    :raises LookupError: naming the faults the library has no policy for, and how to train them.
    """
    from simulator.faults import parse_fault

    zips: dict[str, bytes] = {}
    ids: dict[str, int | None] = {}
    missing: list[str] = []
    for name in names:
        record = store.find_policy_for_fault(parse_fault(name).key)
        if record is None:
            missing.append(name)
            continue
        zips[name] = store.load_artifact(record.id)
        ids[name] = record.id
    if missing:
        raise LookupError(
            f"the library has no policy for {', '.join(missing)}; train them first (ftc train)"
        )
    return PolicySet(zips=zips, ids=ids)


def needed_policies(trials: Sequence[Trial]) -> list[str]:
    """Names of every policy the trials start from (the extant first)."""
    names: dict[str, None] = {EXTANT: None}
    for trial in trials:
        for name in trial.library:
            names[name] = None
    return list(names)


def true_returns(target: str, candidates: Sequence[Any], diagnostics: Mapping[str, Any]) -> list[float]:
    """Each candidate's return on the true faulty plant from the start states, over the horizon and flown
    and scored as a twin ranking did (PPO valves sampled with its seed, or deterministic; return or
    rate): what its scores predict (for the rank correlation of the twin's scores)."""
    from service.reuse.twin import Twin

    settings = diagnostics["settings"]
    starts = np.asarray(diagnostics["start_levels"], dtype=np.float64)
    returns = Twin.from_fault(target).returns(
        [c.policy for c in candidates], starts, int(settings["horizon"]),
        policy_actions=settings.get("policy_actions", "deterministic"), seed=int(settings.get("seed", 0)),
        objective=settings.get("objective", "return"))
    return [float(v) for v in returns.mean(axis=(1, 2))]


def run_experiment(
    plan: ExperimentPlan,
    policies: PolicySet,
    out: Path,
    workers: int = 2,
    ray_address: str | None = None,
    progress: bool = True,
    faults_by_category: Mapping[str, Sequence[str]] | None = None,
    command: str = "",
    cohort_size: int = DEFAULT_COHORT_SIZE,
) -> ExperimentResult:
    """Compute what is missing of the F-matrix, then every unit's outcome.

    :raises ValueError: when the plan has no trials or names an unknown scorer.
    :raises LookupError: when ``policies`` lacks a policy the trials start from.
    """
    from service.control.pipeline import RankStage, StageInput
    from service.experiments.twin_runs import buffer_of, identify_buffer
    from service.reuse.scorers import Candidate, get_scorer

    started = time.perf_counter()
    trials = plan.trials(faults_by_category)
    if not trials:
        raise ValueError("the plan has no trials (check --categories and --targets)")
    scorers = {name: get_scorer(name) for name in plan.scorers}
    missing = [name for name in needed_policies(trials) if name not in policies.zips]
    if missing:
        raise LookupError(f"no policy for {', '.join(missing)}; train them first (ftc train)")

    runs = runs_for(trials, plan.seeds, plan.methods, plan.method_seeds)
    cache = RunCache(Path(out) / "cache")
    timing = compute_runs(runs, plan.config, policies, cache, workers, ray_address, progress, cohort_size)
    results = load_results(runs, plan.config, policies, cache)

    loaded = {name: load_model(policies.zips[name]).policy for name in needed_policies(trials)}
    buffers = {(r.target, r.seed): buffer_of(res) for r, res in results.items() if r.kind == "buffer"}
    units: list[UnitOutcome] = []
    # one identification per buffer (and kinds), for the twin scorer
    identified: dict[tuple[str, int, tuple[str, ...]], Any] = {}
    for trial in trials:
        candidates = [Candidate(policies.ids.get(n), loaded[n], n) for n in trial.candidates]
        for seed in plan.seeds:
            buffer = buffers[(trial.target, seed)]
            picks = {}
            for name, scorer in scorers.items():
                identification = None
                if hasattr(scorer, "identification_for"):  # identifies the fault from the buffer alone
                    kinds = trial.identify_kinds if trial.mismatched else ()
                    key = (trial.target, seed, kinds)
                    if key not in identified:  # the adapt runs' identification of the same buffer
                        identified[key] = identify_buffer(buffer, kinds, plan.config.sensor_noise)
                    identification = identified[key]
                # the controller's rank stage, so a pick here is the service's pick on this buffer
                ranking = RankStage(name).run(StageInput(buffer, identification=identification), candidates)
                index = next(i for i, c in enumerate(candidates) if c is ranking.chosen)
                truth = None
                if ranking.result is not None and "start_levels" in ranking.result.diagnostics:
                    truth = true_returns(trial.target, candidates, ranking.result.diagnostics)
                picks[name] = (index, [record["score"] for record in ranking.records], truth)
            methods = plan.methods if seed in plan.seeds_with_methods else ()
            units.append(evaluate_unit(trial, seed, results, picks, plan.config.budget, methods))

    run_seconds: dict[str, list[float]] = {}
    for run, res in results.items():
        if "seconds" in res:
            run_seconds.setdefault(run.kind, []).append(float(res["seconds"]) / run.steps(plan.config))
    return ExperimentResult(
        plan=plan,
        trials=trials,
        units=units,
        timing=timing,
        run_seconds=run_seconds,
        buffers=buffers,
        policies=policies,
        wall_seconds=time.perf_counter() - started,
        workers=workers,
        command=command,
    )


def full_protocol_runs(seeds: int = 5, budget: int = FINETUNE_BUDGET, methods: Sequence[str] = ()
                       ) -> tuple[list[Run], ExperimentConfig]:
    """The runs of the full protocol (both splits, all four categories, the ``adapt`` runs of
    ``methods``) for a time estimate."""
    plan = ExperimentPlan(seeds=tuple(range(seeds)), config=ExperimentConfig(budget=budget),
                          methods=tuple(methods))
    return runs_for(plan.trials(), plan.seeds, plan.methods), plan.config


def estimate_seconds(
    runs: Sequence[Run], config: ExperimentConfig, seconds_per_step: Mapping[str, float], workers: int
) -> float:
    """Wall time of ``runs`` on ``workers`` parallel workers at measured seconds per step per kind."""
    fallback = max(seconds_per_step.values()) if seconds_per_step else float("nan")
    total = sum(r.steps(config) * seconds_per_step.get(r.kind, fallback) for r in runs)
    return total / max(1, workers)

"""The paper's evaluation (tables 2 and 3, figures 4 and 5) with seeds, intervals and extra baselines.

What ``ftc experiment`` runs; docs/experiments.md says how to run it, docs/results/ holds the committed
report. Modules: :mod:`.protocol` (splits and trials), :mod:`.runs` (the experiment configuration and
what identifies a run), :mod:`.fmatrix` (the cached fine-tuning runs and their execution on local
processes or Ray), :mod:`.cohort_runs` (the same runs computed as PPO cohorts, the default engine),
:mod:`.metrics` (pure functions on per-step curves), :mod:`.evaluation` (methods from the F-matrix and
the scorers), :mod:`.pipeline` (one experiment end to end) and :mod:`.report` (markdown, figures, JSON).
"""

from service.experiments.fmatrix import ExperimentConfig, PolicySet, Run, RunCache
from service.experiments.pipeline import (
    ExperimentPlan,
    ExperimentResult,
    policies_from_store,
    run_experiment,
)
from service.experiments.protocol import Trial, make_trials
from service.experiments.report import write_report

__all__ = [
    "ExperimentConfig",
    "ExperimentPlan",
    "ExperimentResult",
    "PolicySet",
    "Run",
    "RunCache",
    "Trial",
    "make_trials",
    "policies_from_store",
    "run_experiment",
    "write_report",
]

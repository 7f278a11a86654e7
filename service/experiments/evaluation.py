"""From F-matrix curves and scorer picks to per-unit method outcomes (one unit = a trial and a seed).

Methods (method.md, Experiments), all on the same target, seed and step budget:

- ``Vanilla``: the extant policy fine-tuned from fault onset.
- ``Ours (<scorer>)``: the buffer's N steps, then the scorer's pick fine-tuned (a lookup in F).
- ``Average``: the mean curve over picking each library policy (the extant left out), i.e. the
  expected outcome of a uniformly random library pick.
- ``Oracle``: the candidate (extant included) whose fine-tuning gave the largest total-reward AuC on
  this unit, in hindsight: the upper bound of any selector that ranks the same candidates.
- ``Scratch``: a random initialisation trained from fault onset.
- ``Closed``, ``Random``, ``MPC``: all valves closed, random valves, the model-predictive reference.

Metrics per method and unit: AuC (sum over the budget) of the total reward and of every component,
the paper's per-episode trapezoid AuC, jump-start, asymptote, learning speed (against this unit's
Vanilla final level, see :func:`learning_speed_window`), the normalised score against Closed and
MPC, and the difference to Vanilla (absolute and in percent). ``Average``'s learning speed is
computed on its mean curve.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import service.experiments.metrics as metrics
from service.experiments.fmatrix import COMPONENTS, Run
from service.experiments.protocol import EXTANT, Trial

RULE_METHODS = {"closed": "Closed", "random": "Random", "mpc": "MPC"}


def ours(scorer: str) -> str:
    """The method name of a scorer's pick: the paper's scorers are "Ours (name)"; the twin scorer's pick,
    fine-tuned live as the others, is issue 13's "Twin-rank"."""
    return "Twin-rank" if scorer == "twin" else f"Ours ({scorer})"


@dataclass
class UnitOutcome:
    """Every method's metrics on one (trial, seed), with the selection diagnostics per scorer."""

    trial: Trial
    seed: int
    methods: dict[str, dict[str, float]]
    selection: dict[str, dict[str, Any]]
    zero_shot: dict[str, float]
    candidate_auc: dict[str, float]
    curves: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    #: per adapt method row: what flew, whether it learned, the interim, the decision's record
    adapted: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (binned curves left out; the report stores those separately)."""
        return {
            "split": self.trial.split,
            "category": self.trial.category,
            "target": self.trial.target,
            "library": list(self.trial.library),
            "seed": self.seed,
            "methods": self.methods,
            "selection": self.selection,
            "zero_shot": self.zero_shot,
            "candidate_auc": self.candidate_auc,
            "adapted": self.adapted,
        }


def curve_metrics(
    result: Mapping[str, np.ndarray], jump_window: int, asymptote_window: int
) -> dict[str, float]:
    """Metrics of one run's curves that do not need a reference."""
    reward = np.asarray(result["reward"], dtype=np.float64)
    out = {
        "auc": metrics.auc_sum(reward),
        "auc_trapezoid": metrics.auc_episode_trapezoid_streams(
            reward, result["episode_end"], int(result.get("n_envs", 1))
        ),
        "jump_start": metrics.jump_start(reward, jump_window),
        "asymptote": metrics.asymptote(reward, asymptote_window),
    }
    for name in COMPONENTS:
        out[f"auc_{name}"] = metrics.auc_sum(result[name])
    return out


def _mean_result(results: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Pointwise mean of several runs' curves (episode ends of the first, for the trapezoid form)."""
    out = {key: np.mean([np.asarray(r[key], dtype=np.float64) for r in results], axis=0)
           for key in ("reward", *COMPONENTS)}
    out["episode_end"] = results[0]["episode_end"]
    out["n_envs"] = results[0].get("n_envs", np.array(1))
    return out


def learning_speed_window(budget: int, plants: int) -> int:
    """Moving-average window of the learning speed: the jump-start window, or longer.

    The window covers at least one whole episode of every plant (300 steps each), so the reward's
    fall within an episode (the level term drops as fuel burns) averages out. Otherwise every curve
    "reaches" its final level on its first fresh episode. Vanilla's final level is its moving average
    over the same window at the end of the budget.
    """
    from simulator.episode import MAX_EPISODE_STEPS

    jump_window, _ = metrics.windows_for_budget(budget)
    return int(min(budget, max(jump_window, MAX_EPISODE_STEPS * plants)))


def evaluate_unit(
    trial: Trial,
    seed: int,
    results: Mapping[Run, Mapping[str, np.ndarray]],
    picks: Mapping[str, tuple[Any, ...]],
    budget: int,
    methods: Sequence[str] = (),
) -> UnitOutcome:
    """Method outcomes of one unit from the cached runs and the scorers' (pick, scores).

    :param picks: scorer name -> (index into ``trial.candidates``, the scores in that order[, the
        candidates' true returns from the states and over the horizon a twin ranking predicted]).
    :param methods: the ``adapt`` methods flown on the unit (rows named by ``METHOD_NAMES``)
    """
    from service.experiments.twin_runs import METHOD_NAMES

    jump_window, asymptote_window = metrics.windows_for_budget(budget)
    target = trial.target
    candidate_runs = {name: results[Run("finetune", name, target, seed)] for name in trial.candidates}
    candidate_auc = {name: metrics.auc_sum(run["reward"]) for name, run in candidate_runs.items()}
    names = list(trial.candidates)
    aucs = [candidate_auc[n] for n in names]
    oracle_index = int(np.argmax(aucs))

    vanilla_run = candidate_runs[EXTANT]  # the pipeline with the extant policy picked: no reuse
    chosen: dict[str, Mapping[str, np.ndarray]] = {"Vanilla": vanilla_run}
    for scorer, (index, *_) in picks.items():
        chosen[ours(scorer)] = candidate_runs[names[index]]
    if trial.library:
        chosen["Average"] = _mean_result([candidate_runs[n] for n in trial.library])
    chosen["Oracle"] = candidate_runs[names[oracle_index]]
    chosen["Scratch"] = results[Run("scratch", "random-init", target, seed)]
    for rule, label in RULE_METHODS.items():
        chosen[label] = results[Run("rule", rule, target, seed)]
    adapted: dict[str, dict[str, Any]] = {}
    for method in methods:
        run = results[adapt_run(trial, seed, method)]
        chosen[METHOD_NAMES[method]] = run
        adapted[METHOD_NAMES[method]] = {
            "flies": str(run["flies"]), "learns": bool(run["learns"]),
            "interim_steps": int(run["interim_steps"]), "decide_seconds": float(run["decide_seconds"]),
            "decision": json.loads(str(run["decision"])),
            "live_gate": json.loads(str(run["live_gate"])) if "live_gate" in run else None,
            "finetune_check": json.loads(str(run["finetune_check"])) if "finetune_check" in run else None,
        }

    rows = {name: curve_metrics(run, jump_window, asymptote_window) for name, run in chosen.items()}
    vanilla = rows["Vanilla"]
    closed, mpc = rows["Closed"]["auc"], rows["MPC"]["auc"]
    speed_window = learning_speed_window(budget, int(vanilla_run.get("n_envs", 1)))
    vanilla_final = float(metrics.moving_average(vanilla_run["reward"], speed_window)[-1])
    for name, run in chosen.items():
        row = rows[name]
        row["learning_speed"] = metrics.learning_speed(
            np.asarray(run["reward"], dtype=np.float64), vanilla_final, window=speed_window
        )
        row["normalised"] = metrics.normalised_score(row["auc"], closed, mpc)
        row["diff_auc"] = row["auc"] - vanilla["auc"]
        row["diff_auc_pct"] = metrics.relative_difference(row["auc"], vanilla["auc"])
        row["diff_auc_trapezoid_pct"] = metrics.relative_difference(
            row["auc_trapezoid"], vanilla["auc_trapezoid"]
        )
        row["diff_jump_start"] = row["jump_start"] - vanilla["jump_start"]
        row["diff_asymptote"] = row["asymptote"] - vanilla["asymptote"]

    selection: dict[str, dict[str, Any]] = {}
    spread = max(aucs) - min(aucs)
    for scorer, (index, scores, *rest) in picks.items():
        truth = rest[0] if rest else None
        selection[scorer] = {
            "pick": names[index],
            "oracle": names[oracle_index],
            "scores": dict(zip(names, map(float, scores), strict=True)),
            "regret": metrics.selection_regret(aucs, index),
            "regret_pct": metrics.selection_regret(aucs, index) / abs(max(aucs)) * 100.0,
            # issue 13's selection target: (oracle - pick) / (oracle - worst candidate)
            "regret_normalised": metrics.selection_regret(aucs, index) / spread if spread > 0 else 0.0,
            "top1": metrics.top1_hit(aucs, index),
            "spearman": metrics.rank_correlation(scores, aucs),
        }
        if truth is not None:  # the scores against the true returns they predict (same states, horizon)
            selection[scorer]["spearman_true"] = metrics.rank_correlation(scores[:len(truth)], truth)
    zero_shot = {
        name: float(np.mean(results[Run("zero-shot", name, target, 0)]["returns"])) for name in names
    }
    curves = {name: np.asarray(run["reward"], dtype=np.float64) for name, run in chosen.items()}
    return UnitOutcome(trial, seed, rows, selection, zero_shot, candidate_auc, curves, adapted)


def adapt_run(trial: Trial, seed: int, method: str) -> Run:
    """The ``adapt`` run of ``method`` on a unit: the trial's library, and its identification kinds in
    the mismatch split."""
    library = () if method == "mpc-twin" else tuple(trial.library)  # MPC on the twin ranks nothing
    return Run("adapt", method, trial.target, seed, library,
               tuple(trial.identify_kinds) if trial.mismatched else ())


def runs_for(trials: Sequence[Trial], seeds: Sequence[int], methods: Sequence[str] = (),
             method_seeds: Sequence[int] | None = None) -> list[Run]:
    """Every run the trials need (deduplicated: trials that share a target share its runs), with the
    ``adapt`` runs of ``methods`` (on ``method_seeds`` only, when given)."""
    wanted: dict[Run, None] = {}
    for trial in trials:
        for seed in seeds:
            t = trial.target
            if method_seeds is None or seed in method_seeds:
                for method in methods:
                    wanted[adapt_run(trial, seed, method)] = None
            wanted[Run("buffer", "nominal", t, seed)] = None
            wanted[Run("scratch", "random-init", t, seed)] = None
            for rule in RULE_METHODS:
                wanted[Run("rule", rule, t, seed)] = None
            for name in trial.candidates:
                wanted[Run("finetune", name, t, seed)] = None
        for name in trial.candidates:
            wanted[Run("zero-shot", name, trial.target, 0)] = None
    return list(wanted)

"""The experiment report: markdown tables shaped like the paper's tables 2 and 3, figures, raw JSON.

Written into one directory:

- ``report.md``: configuration and timing; the paper-shaped table (total-reward AuC, Ours vs Vanilla
  in percent, with 95 % bootstrap confidence intervals over seeds and targets, and the paper's own
  number beside ours); every method with normalised score, jump-start, asymptote and learning speed;
  AuC per reward component; selection quality per scorer (regret against the oracle, top-1 accuracy,
  rank correlation); the estimate of what the full protocol costs on this machine.
- ``figures/curves_<split>_<category>.png``: learning curves (mean and 95 % band), Vanilla vs Ours vs
  Oracle, with the MPC and all-closed levels for scale.
- ``figures/fig4_distances.png`` and ``figures/fig5_mds.png``: policy distances on the buffers.
- ``results.json``: every unit's metrics, the aggregates and the binned curves.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

import service.experiments.metrics as metrics
from service.control.pipeline import GateStage
from service.experiments.evaluation import RULE_METHODS, UnitOutcome, learning_speed_window, ours
from service.experiments.fmatrix import COMPONENTS
from service.experiments.pipeline import ExperimentResult, estimate_seconds, full_protocol_runs
from service.experiments.protocol import EXTANT
from service.experiments.runs import untrusted_fingerprint
from service.experiments.twin_runs import METHOD_NAMES, json_default
from simulator.plotting import pyplot

logger = logging.getLogger(__name__)

#: The paper's total-reward AuC differences, Ours vs Vanilla, in percent (one seed, no intervals).
PAPER_DIFF_PCT: dict[tuple[str, str], float] = {
    ("single-mode", "valves50"): 0.67,
    ("single-mode", "leaks"): 0.41,
    ("single-mode", "pumps"): -1.25,
    ("novel", "valves50"): 0.54,
    ("novel", "leaks"): -1.56,
    ("novel", "pumps"): -0.93,
}


def method_order(scorers: Sequence[str], methods: Sequence[str] = ()) -> list[str]:
    """Methods in the order the tables show them (issue 13's pipelines last)."""
    return ["Vanilla", *[ours(s) for s in scorers], "Average", "Oracle", "Scratch", *RULE_METHODS.values(),
            *[METHOD_NAMES[m] for m in methods]]


#: What issue 13's targets compare each twin pipeline with, paired per unit (in % of Vanilla's AuC).
TWIN_REFERENCES = ("Closed", "Average", "Oracle", "MPC")


def _paired(units: Sequence[UnitOutcome], method: str, reference: str) -> dict[str, float]:
    """Mean and bootstrap CI of (method - reference) AuC in % of Vanilla's AuC, over the units with both."""
    values = [(u.methods[method]["auc"] - u.methods[reference]["auc"]) / abs(u.methods["Vanilla"]["auc"])
              * 100.0 for u in units if method in u.methods and reference in u.methods]
    return _ci(np.array(values, dtype=np.float64))


def held_back_by_evidence(gate: dict[str, Any]) -> bool:
    """Whether a gate record chose a rule over a PPO policy whose lead was within the margin, so that only
    the paired evidence (``GateStage``: the lead less ``evidence`` paired standard errors) decided it."""
    best_policy, best_rule = gate.get("best_policy"), gate.get("best_rule")
    if gate.get("kind") != "rule" or not best_policy or not best_rule:
        return False
    if not gate.get("evidence") or gate.get("paired_se") is None:
        return False
    lead = best_policy["score"] - best_rule["score"]
    return GateStage.within_margin(lead, best_rule["score"], float(gate.get("margin") or 0.0))


def rolled_back(live_gate: Mapping[str, Any] | None) -> bool:
    """Whether a run's live gate (untrusted twin) or live monitor (trusted twin) changed what flies: a
    monitor whose gate had no fallback records its rollback and changes nothing."""
    event = (live_gate or {}).get("rollback")
    if not event:
        return False
    return (live_gate or {}).get("basis") != "twin" or event.get("to") is not None


def _monitor_text(cfg: Any) -> str:
    """How the runs modelled the live monitor of a trusted twin (the controller's)."""
    if not cfg.live_monitor:
        return " (the controller's live monitor of a trusted twin not modelled)"
    episodes, tolerance = untrusted_fingerprint()["live_gate"]
    return (f"; what flies unchanged on a trusted twin (a rule; a policy without live exploration) is "
            f"watched by the controller's live monitor: after {episodes} whole episodes in a row more than "
            f"{tolerance:.0%} below the twin's pessimistic prediction of their return, the gate's fallback "
            "(its best other controller) flies the rest of the budget (the prediction is not refitted: "
            "the controller's re-identification from live data is not modelled)")


def _check_text(cfg: Any) -> str:
    """How the runs modelled the fine-tuning check of a policy fine-tuned live on a trusted twin."""
    every = getattr(cfg, "finetune_check_every", 0)
    if not every:
        return " (the controller's fine-tuning check not modelled)"
    return (f"; a policy fine-tuned live on a trusted twin is put to its gate again every {every:,} live "
            "steps (the controller's fine-tuning check), as PPO has moved it, and when a rule's lead over "
            "it, less the gate's paired standard errors, is now beyond the margin that rule flies the rest "
            "of the budget")


def _twin_rows(units: Sequence[UnitOutcome], methods: Sequence[str]) -> dict[str, Any]:
    """Per twin pipeline: paired differences to the references, what flew, the decision's costs."""
    out: dict[str, Any] = {}
    mpc_margin = [(u.methods["MPC"]["auc"] - u.methods["Closed"]["auc"]) / abs(u.methods["Closed"]["auc"])
                  * 100.0 for u in units]
    for method in methods:
        name = METHOD_NAMES[method]
        flown = [u for u in units if name in u.adapted]
        adapted = [u.adapted[name] for u in flown]
        if not adapted:
            continue
        flies: dict[str, int] = {}
        for a in adapted:
            kind = a["flies"] if a["flies"] in ("mpc", "closed") else "policy"
            flies[kind] = flies.get(kind, 0) + 1
        fallback = sum(1 for a in adapted if a["decision"].get("fallback"))
        rollbacks = sum(1 for a in adapted if rolled_back(a.get("live_gate")))
        checked = [a["finetune_check"] for a in adapted if a.get("finetune_check")]
        switched = [c["switch"]["after_steps"] for c in checked if c.get("switch")]
        held_back = sum(1 for a in adapted if held_back_by_evidence(a["decision"].get("gate") or {}))
        # how far the gate's best PPO policy is behind MPC on the twin (% of MPC's pessimistic return)
        gaps = []
        for a in adapted:
            gate = a["decision"].get("gate") or {}
            scores, best = gate.get("scores", {}), gate.get("best_policy")
            if best and "mpc" in scores and scores["mpc"]:
                gaps.append((scores["mpc"] - best["score"]) / abs(scores["mpc"]) * 100.0)
        value, low, high = metrics.normalised_of_means_ci(
            *([u.methods[m]["auc"] for u in flown] for m in (name, "Closed", "MPC"))
        )
        out[name] = {
            "units": len(adapted),
            "vs": {ref: _paired(units, name, ref) for ref in TWIN_REFERENCES},
            "normalised_of_means": {"mean": value, "low": low, "high": high, "n": len(flown)},
            "flies": flies,
            "learns": float(np.mean([a["learns"] for a in adapted])),
            "rehearsed_flies": float(np.mean([a["flies"].startswith("rehearsed") for a in adapted])),
            "fallback": fallback,
            "rollbacks": rollbacks,
            "checked": len(checked),
            "switched": len(switched),
            "switched_after_steps": float(np.median(switched)) if switched else float("nan"),
            "held_back": held_back,
            "policy_gap_pct": float(np.median(gaps)) if gaps else float("nan"),
            "interim_steps": float(np.median([a["interim_steps"] for a in adapted])),
            "decide_seconds": float(np.median([a["decide_seconds"] for a in adapted])),
        }
    out["mpc_margin_pct"] = float(np.mean(mpc_margin)) if mpc_margin else float("nan")
    return out


def _groups(units: Sequence[UnitOutcome]) -> dict[tuple[str, str], list[UnitOutcome]]:
    groups: dict[tuple[str, str], list[UnitOutcome]] = {}
    for unit in units:
        groups.setdefault((unit.trial.split, unit.trial.category), []).append(unit)
    return groups


def _values(units: Sequence[UnitOutcome], method: str, key: str) -> np.ndarray:
    return np.array([u.methods[method][key] for u in units if method in u.methods], dtype=np.float64)


def _ci(values: np.ndarray) -> dict[str, float]:
    mean, low, high = metrics.bootstrap_ci(values)
    return {"mean": mean, "low": low, "high": high, "n": int(np.sum(~np.isnan(values)))}


def _fmt(stat: dict[str, float], digits: int = 2, signed: bool = True) -> str:
    if stat is None or math.isnan(stat["mean"]):
        return "n/a"
    sign = "+" if signed else ""
    if stat["low"] == stat["high"]:
        return f"{stat['mean']:{sign}.{digits}f}"
    spec = f"{sign}.{digits}f"
    return f"{stat['mean']:{spec}} [{stat['low']:{spec}}, {stat['high']:{spec}}]"


def _verdict(stat: dict[str, float]) -> str:
    if math.isnan(stat["mean"]) or stat["n"] < 2:
        return "n/a"
    if stat["high"] < 0:
        return "loss"
    if stat["low"] > 0:
        return "gain"
    return "no detectable difference"


def aggregate(result: ExperimentResult) -> dict[str, Any]:
    """Per (split, category, method): means and bootstrap CIs of the metrics; per scorer: selection."""
    out: dict[str, Any] = {}
    for (split, category), units in _groups(result.units).items():
        group: dict[str, Any] = {"units": len(units), "targets": sorted({u.trial.target for u in units}),
                                 "methods": {}, "selection": {}}
        for method in method_order(result.plan.scorers, result.plan.methods):
            if not any(method in u.methods for u in units):
                continue
            row: dict[str, Any] = {}
            for key in ("auc", "auc_trapezoid", "diff_auc_pct", "diff_auc_trapezoid_pct", "normalised",
                        "jump_start", "asymptote", "diff_jump_start", "diff_asymptote",
                        *[f"auc_{c}" for c in COMPONENTS]):
                row[key] = _ci(_values(units, method, key))
            speeds = _values(units, method, "learning_speed")
            reached = speeds[~np.isnan(speeds)]
            row["learning_speed_median"] = float(np.median(reached)) if reached.size else float("nan")
            row["learning_speed_reached"] = float(reached.size / max(1, speeds.size))
            group["methods"][method] = row
        for scorer in result.plan.scorers:
            picks = [u.selection[scorer] for u in units]
            counts: dict[str, int] = {}
            for p in picks:
                counts[p["pick"]] = counts.get(p["pick"], 0) + 1
            group["selection"][scorer] = {
                "regret_pct": _ci(np.array([p["regret_pct"] for p in picks])),
                "regret_normalised": _ci(np.array([p.get("regret_normalised", np.nan) for p in picks])),
                "spearman_true": _ci(np.array([p.get("spearman_true", np.nan) for p in picks])),
                "top1": float(np.mean([p["top1"] for p in picks])),
                "spearman": _ci(np.array([p["spearman"] for p in picks])),
                "picked_extant": float(np.mean([p["pick"] == EXTANT for p in picks])),
                "picks": counts,
            }
        group["selection"]["zero-shot J0 (hindsight)"] = _zero_shot_selection(units)
        oracle_picks: dict[str, int] = {}
        for u in units:
            name = next(iter(u.selection.values()))["oracle"] if u.selection else ""
            oracle_picks[name] = oracle_picks.get(name, 0) + 1
        group["oracle_picks"] = oracle_picks
        if result.plan.methods:
            group["twin"] = _twin_rows(units, result.plan.methods)
        out[f"{split}/{category}"] = group
    return out


def _zero_shot_selection(units: Sequence[UnitOutcome]) -> dict[str, Any]:
    """How well the candidates' zero-shot returns J0 would select (a reference, not a scorer).

    Picking the candidate with the best unchanged return on the target needs episodes on the faulty
    plant (far more than the buffer), so this row shows whether J0 even predicts the fine-tuned AuC.
    """
    regrets: list[float] = []
    hits: list[bool] = []
    correlations: list[float] = []
    counts: dict[str, int] = {}
    for unit in units:
        names = list(unit.trial.candidates)
        aucs = [unit.candidate_auc[n] for n in names]
        j0 = [unit.zero_shot[n] for n in names]
        pick = int(np.argmax(j0))
        regrets.append(metrics.selection_regret(aucs, pick) / abs(max(aucs)) * 100.0)
        hits.append(metrics.top1_hit(aucs, pick))
        correlations.append(metrics.rank_correlation(j0, aucs))
        counts[names[pick]] = counts.get(names[pick], 0) + 1
    return {
        "regret_pct": _ci(np.array(regrets)),
        "top1": float(np.mean(hits)),
        "spearman": _ci(np.array(correlations)),
        "picked_extant": float(counts.get(EXTANT, 0) / max(1, len(units))),
        "picks": counts,
    }


def _binned_curves(units: Sequence[UnitOutcome], method: str, bins: int) -> np.ndarray:
    return np.stack([metrics.binned(u.curves[method], bins) for u in units if method in u.curves])


def plot_learning_curves(result: ExperimentResult, directory: Path) -> dict[str, Any]:
    """One PNG per (split, category): mean and 95 % band of the per-step reward over the span."""
    plt = pyplot()

    span = result.plan.config.span
    bins = max(10, min(80, span // 250))
    x = (np.arange(bins) + 0.5) * span / bins
    shown = ["Vanilla", *[ours(s) for s in result.plan.scorers], "Oracle"]
    stored: dict[str, Any] = {}
    directory.mkdir(parents=True, exist_ok=True)
    for (split, category), units in _groups(result.units).items():
        fig, (ax, diff_ax) = plt.subplots(2, 1, figsize=(7, 6.4), sharex=True,
                                          gridspec_kw={"height_ratios": [3, 2]})
        vanilla = _binned_curves(units, "Vanilla", bins)
        for method in shown:
            binned_curves = _binned_curves(units, method, bins)
            mean, low, high = metrics.bootstrap_band(binned_curves)
            (line,) = ax.plot(x, mean, label=method, lw=1.6)
            ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, lw=0)
            d_mean, d_low, d_high = metrics.bootstrap_band(binned_curves - vanilla)
            diff_ax.plot(x, d_mean, color=line.get_color(), lw=1.4)
            diff_ax.fill_between(x, d_low, d_high, color=line.get_color(), alpha=0.2, lw=0)
            stored[f"{split}/{category}/{method}"] = {"x": x.tolist(), "mean": mean.tolist(),
                                                      "low": low.tolist(), "high": high.tolist(),
                                                      "diff_to_vanilla": d_mean.tolist()}
        for method, style in (("MPC", ":"), ("Closed", "--")):
            level = float(np.mean([u.methods[method]["auc"] for u in units])) / span
            ax.axhline(level, color="grey", ls=style, lw=1, label=f"{method} (mean)")
        for axis in (ax, diff_ax):
            axis.axvline(result.plan.config.buffer_steps, color="black", lw=0.6, alpha=0.5)
        diff_ax.axhline(0.0, color="black", lw=0.6)
        diff_ax.set_xlabel("environment steps since the fault (buffer included)")
        diff_ax.set_ylabel("minus Vanilla")
        ax.set_ylabel("reward per step")
        ax.set_title(f"{split}, {category}: {len(units)} target x seed units, 95 % bootstrap band")
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        fig.savefig(directory / f"curves_{split}_{category}.png", dpi=80)
        plt.close(fig)
    return stored


def plot_distances(result: ExperimentResult, directory: Path) -> list[str]:
    """Figures 4 and 5: JSD distances between the run's policies on its buffers, and their MDS."""
    from service.experiments.fmatrix import load_model
    from service.reuse.buffer import TransitionBuffer
    from service.reuse.distances import distance_matrix, mds_embedding, normalise, plot_heatmap, plot_mds

    seed = result.plan.seeds[0]
    pieces = [b for (target, s), b in sorted(result.buffers.items()) if s == seed]
    if not pieces:
        return []
    buffer = TransitionBuffer(
        **{k: np.concatenate([getattr(b, k) for b in pieces])
           for k in ("levels", "valves", "rewards", "next_levels", "dones", "log_probs")}
    )
    names = list(result.policies.zips)
    category_of: dict[str, str | None] = {EXTANT: None}
    for trial in result.trials:
        category_of[trial.target] = trial.category
        for name in trial.library:
            category_of.setdefault(name, None)
    for trial in result.trials:  # library faults not themselves targets: category from the name
        for name in trial.library:
            if category_of.get(name) is None:
                category_of[name] = name.rsplit("-", 1)[0]
    categories = [category_of.get(n) for n in names]
    policies = [load_model(result.policies.zips[n]).policy for n in names]
    matrix = normalise(distance_matrix(policies, buffer, metric="jsd"))
    directory.mkdir(parents=True, exist_ok=True)
    plot_heatmap(matrix, names, categories, directory / "fig4_distances.png",
                 title="Figure 4: JSD policy distances on the buffers (normalised)")
    written = ["fig4_distances.png"]
    if len(names) >= 3:
        plot_mds(mds_embedding(matrix), names, categories, directory / "fig5_mds.png",
                 title="Figure 5: MDS of the policy distances")
        written.append("fig5_mds.png")
    return written


def _estimate(result: ExperimentResult) -> dict[str, Any]:
    per_step = {kind: float(np.median(v)) for kind, v in result.run_seconds.items() if v}
    runs, config = full_protocol_runs(methods=result.plan.methods)
    total_steps = sum(r.steps(config) for r in runs)
    seconds = estimate_seconds(runs, config, per_step, result.workers)
    return {"full_protocol_runs": len(runs), "full_protocol_steps": total_steps,
            "seconds_per_step_by_kind": per_step, "workers": result.workers, "estimated_seconds": seconds}


def sensor_noise_text(sigma: float) -> str:
    """How the report names a run's sensor noise (the level sensors' standard deviation, m)."""
    if not sigma:
        return "noise-free sensors, sigma = 0 m"
    return f"level sensors with noise sigma = {sigma:g} m (standard deviation)"


def _markdown(result: ExperimentResult, summary: dict[str, Any], estimate: dict[str, Any],
              figures: list[str]) -> str:
    plan, cfg = result.plan, result.plan.config
    jump, asym = metrics.windows_for_budget(cfg.budget)
    speed = learning_speed_window(cfg.budget, cfg.plants)
    methods = method_order(plan.scorers, plan.methods)
    lines = [
        "# Policy reuse on the six-tank plant: the paper's tables 2 and 3, with intervals",
        "",
        "Generated by `ftc experiment` (service/experiments). Numbers are means over (target, seed)",
        "units with 95 % percentile-bootstrap confidence intervals (10,000 resamples of whole units, so",
        "each method-minus-Vanilla pair stays together).",
        "",
        "## Configuration",
        "",
        f"- command: `{result.command or 'n/a'}`",
        f"- splits: {', '.join(plan.splits)}; categories: {', '.join(plan.categories)}; "
        f"targets: {', '.join(plan.targets) if plan.targets else 'all'}",
        f"- seeds: {len(plan.seeds)} ({', '.join(map(str, plan.seeds))}); every learning run is the "
        f"service's adaptation pipeline (service/control/pipeline.py) on one plant: the buffer's "
        f"N = {cfg.buffer_steps} steps under the extant policy, then {cfg.budget:,} steps of fine-tuning; "
        f"every method's curve spans those {cfg.span:,} steps from the fault event (Vanilla = the "
        f"pipeline picking the extant policy)",
        f"- windows: jump-start = first {jump:,} steps, asymptote = last {asym:,} steps (the paper's 2,000 "
        f"and 4,000 at 40,000 steps, scaled to the budget); learning speed = steps until the "
        f"{speed:,}-step moving average (at least one episode of every plant) reaches 98 % of "
        f"Vanilla's final moving average",
        f"- sensor noise: {sensor_noise_text(cfg.sensor_noise)}"
        + ("" if not cfg.sensor_noise else
           ": every plant reads true level + N(0, sigma^2), clipped to the tank, from a generator seeded "
           "per run; the policies, rules and buffers see the readings, the rewards are the true levels', "
           "the twin pipelines' identification assumes this noise"),
        f"- engine: {cfg.engine}"
        + (" (learning runs computed many at a time as PPO cohorts, service/rl/cohort.py; each "
           "run's randomness from its own seed)" if cfg.engine == "cohort" else
           " (each learning run flown by the lockstep controller itself, service/experiments/live.py)"),
        f"- scorers: {', '.join(plan.scorers)}; MPC = service.reuse.rules.ModelPredictive (true fault, "
        f"64 patterns, horizon {cfg.mpc_horizon}); zero-shot J0 over {cfg.zero_shot_episodes} episodes",
        f"- F-matrix: {int(result.timing['runs'])} runs, {int(result.timing['computed'])} computed in "
        f"this invocation ({int(result.timing['computed_steps']):,} steps in "
        f"{result.timing['seconds']:.0f} s), "
        f"the rest from the cache; wall time of this invocation {result.wall_seconds:.0f} s with "
        f"{result.workers} worker(s)",
        "",
    ]
    lines += ["## Ours vs Vanilla (the paper's tables 2 and 3)", "",
              "Total-reward AuC difference to Vanilla in percent of Vanilla's AuC. `sum` = the sum of the "
              "per-step reward over the span; `trapezoid` = the paper's form (per-episode returns "
              "integrated over the episode index).", ""]
    header = "| split | category | units | Vanilla AuC (sum) |"
    rule = "|---|---|---|---|"
    for s in plan.scorers:
        header += f" {ours(s)} % (sum) | {ours(s)} % (trapezoid) |"
        rule += "---|---|"
    header += " paper % |"
    rule += "---|"
    lines += [header, rule]
    for key, group in summary.items():
        split, category = key.split("/")
        vanilla_auc = _fmt(group["methods"]["Vanilla"]["auc"], 0, False)
        row = f"| {split} | {category} | {group['units']} | {vanilla_auc} |"
        for s in plan.scorers:
            m = group["methods"][ours(s)]
            row += f" {_fmt(m['diff_auc_pct'])} | {_fmt(m['diff_auc_trapezoid_pct'])} |"
        paper = PAPER_DIFF_PCT.get((split, category))
        row += f" {paper:+.2f} |" if paper is not None else " - |"
        lines.append(row)
    lines += ["", "## Every method", "",
              "Difference to Vanilla (total-reward AuC, %), normalised score "
              "(J - J_closed) / (J_mpc - J_closed), jump-start and asymptote (mean reward per step), "
              "learning speed (median steps over the units that got there, and the share that did).", ""]
    for key, group in summary.items():
        lines += [f"### {key}", "",
                  "| method | AuC (sum) | vs Vanilla % | normalised | jump-start | asymptote "
                  "| learning speed |",
                  "|---|---|---|---|---|---|---|"]
        for method in methods:
            if method not in group["methods"]:
                continue
            m = group["methods"][method]
            speed = m["learning_speed_median"]
            speed_text = "n/a" if math.isnan(speed) else f"{speed:,.0f} ({m['learning_speed_reached']:.0%})"
            lines.append(
                f"| {method} | {_fmt(m['auc'], 0, False)} | {_fmt(m['diff_auc_pct'])} | "
                f"{_fmt(m['normalised'], 3, False)} | {m['jump_start']['mean']:.3f} | "
                f"{m['asymptote']['mean']:.3f} | {speed_text} |"
            )
        lines.append("")
    lines += ["## AuC of each reward component (mean over units)", "",
              "`centre` is signed (positive = right-heavy); `activity` and `deficit` are costs.", ""]
    lines += ["| split/category | method | " + " | ".join(COMPONENTS) + " |",
              "|---|---|" + "---|" * len(COMPONENTS)]
    for key, group in summary.items():
        for method in methods:
            if method in group["methods"]:
                m = group["methods"][method]
                lines.append(f"| {key} | {method} | " +
                             " | ".join(f"{m[f'auc_{c}']['mean']:.1f}" for c in COMPONENTS) + " |")
    lines += ["", "## Selection quality", "",
              "Regret = the oracle's AuC minus the pick's, in % of the oracle's; top-1 = share of "
              "units where the pick is the oracle's; Spearman = rank correlation between the scores "
              "and the fine-tuned AuCs of the candidates (extant included).", "",
              "| split/category | scorer | regret % | top-1 | Spearman | picked extant | picks |",
              "|---|---|---|---|---|---|---|"]
    for key, group in summary.items():
        for scorer, sel in group["selection"].items():
            picks = ", ".join(f"{k}: {v}" for k, v in sorted(sel["picks"].items()))
            lines.append(f"| {key} | {scorer} | {_fmt(sel['regret_pct'], 2, False)} | {sel['top1']:.0%} | "
                         f"{_fmt(sel['spearman'])} | {sel['picked_extant']:.0%} | {picks} |")
        oracle = ", ".join(f"{k}: {v}" for k, v in sorted(group["oracle_picks"].items()))
        lines.append(f"| {key} | (oracle) | 0 | 100% | - | - | {oracle} |")
    if plan.methods:
        lines += _twin_markdown(summary, cfg)
    lines += ["", "## What it shows (generated from the intervals)", ""]
    for key, group in summary.items():
        for s in plan.scorers:
            stat = group["methods"][ours(s)]["diff_auc_pct"]
            lines.append(f"- {key}, {ours(s)} vs Vanilla: {_fmt(stat)} % -> {_verdict(stat)}")
        for method in ("Oracle", "Average", "Scratch"):
            if method in group["methods"]:
                stat = group["methods"][method]["diff_auc_pct"]
                lines.append(f"- {key}, {method} vs Vanilla: {_fmt(stat)} % -> {_verdict(stat)}")
    lines += ["", "## Figures", ""]
    for name in figures:
        lines.append(f"![{name}](figures/{name})")
        lines.append("")
    hours = estimate["estimated_seconds"] / 3600
    per_kind = sorted(estimate["seconds_per_step_by_kind"].items())
    rates = ", ".join(f"{k}: {v * 1e3:.2f} ms" for k, v in per_kind)
    workers = estimate["workers"]
    lines += ["## Cost of the full protocol on this machine", "",
              f"Both splits, all four categories, 5 seeds, 40,000 steps"
              f"{', the twin pipelines of this run' if result.plan.methods else ''}: "
              f"{estimate['full_protocol_runs']:,} "
              f"runs, {estimate['full_protocol_steps']:,} environment steps. At the seconds per step "
              f"measured here ({rates}, per worker with {workers} worker(s) running), that is about "
              f"{hours:,.1f} hours of wall time with {workers} worker(s).", ""]
    return "\n".join(lines)


def _gap(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.2f}"


def _policy_actions_text(cfg: Any) -> str:
    """How the gate scored the PPO policies, in words."""
    mode = getattr(cfg, "gate_policy_actions", "deterministic")
    if mode == "as-flown":
        return ("a PPO policy scored as it flies live: sampled where it is fine-tuned, deterministic "
                "without exploration")
    return f"every PPO policy scored by its {mode} actions"


def _evidence_text(cfg: Any) -> str:
    """How the gate weighs a PPO policy's lead over a rule, as the configuration says."""
    evidence = getattr(cfg, "gate_evidence", 0.0)  # results written before the option: the gate without it
    if not evidence:
        return ""
    return (f" when its lead less {evidence:g} standard error(s) of the start-by-start difference "
            "stays within it")


def _objective_text(cfg: Any) -> str:
    """What the gate's roll-outs measured, in words."""
    if getattr(cfg, "gate_objective", "return") == "rate":
        return "each roll-out scored by its reward per step times the horizon (its rate)"
    return "each roll-out scored by its episode return"


def _twin_markdown(summary: dict[str, Any], cfg: Any) -> list[str]:
    """Issue 13's section: each twin pipeline against its targets, and what flew."""
    lines = ["", "## The twin pipelines (issue 13)", "",
             "Each pipeline identifies the fault from the buffer alone "
             f"with {sensor_noise_text(cfg.sensor_noise)}, then: "
             "MPC (twin) plans with the identified fault; Twin (no rehearsal) ranks the extant policy, the "
             "library and the rules on the twin and gates; Twin also rehearses the best-ranked policy on "
             f"the twin (imitation of MPC, then at most {cfg.rehearsal_steps:,} PPO steps), the live plant "
             f"flown meanwhile by the ranking's best for the interim (twin steps / {cfg.twin_rate:g} per "
             f"live second), then gates over the rehearsed policy, its unrehearsed start, the extant one "
             f"and the rules "
             f"(twin return over {cfg.gate_horizon} steps, a policy preferred within "
             f"{cfg.gate_margin:.1%}{_evidence_text(cfg)}, {_policy_actions_text(cfg)}, "
             f"{_objective_text(cfg)}); a gated "
             "policy is fine-tuned live "
             "(Twin (no exploration): flown "
             "deterministically), a gated rule flies to the end of the budget"
             f"{_monitor_text(cfg)}{_check_text(cfg)}. When the family does not "
             "explain the buffer, the twin is not trusted: the pick is the "
             f"{untrusted_fingerprint()['scorer']} scorer's (the controller's FTC_UNTRUSTED_SCORER "
             "default; before 2026-12-22, seed-return); "
             "fine-tuned live or flown unlearned, it is judged live against the extant policy's reward "
             "per step over the buffer and rolled back to the extant policy (flown deterministically, "
             "no more fine-tuning) after 3 clearly worse episodes in a row (the controller's live gate).",
             "",
             "Paired differences per unit in % of Vanilla's AuC, with 95 % bootstrap intervals. Targets: "
             "vs Vanilla lower bound >= -0.25 %, above Closed and Average; >= Oracle and normalised >= 0.8 "
             "(catalogue and composite rows, where the MPC margin over Closed is >= 1 %). Normalised: "
             "the mean of the per-unit ratios (J - J_closed) / (J_mpc - J_closed), and the ratio of the "
             "row's means (mean J - mean J_closed) / (mean J_mpc - mean J_closed), which a unit where "
             "MPC is barely above closed valves cannot swing. A rule by the evidence: the units where "
             "the gate flew a rule although the best PPO policy's lead was within the margin, because "
             "the lead less the gate's paired standard errors was not.", "",
             "| split/category | method | units | vs Vanilla % | vs Closed | vs Average | vs Oracle "
             "| vs MPC (true) | normalised (per unit) | normalised (row means) | flies (policy / closed / "
             "MPC) | a rule by the evidence | best policy behind MPC on the twin % (median) | fallbacks "
             "(rolled back) | fine-tuned live: checked (switched to a rule) | decision s (median) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, group in summary.items():
        twin = group.get("twin", {})
        for name, row in twin.items():
            if name == "mpc_margin_pct":
                continue
            m = group["methods"][name]
            flies = row["flies"]
            lines.append(
                f"| {key} | {name} | {row['units']} | {_fmt(m['diff_auc_pct'])} | "
                f"{_fmt(row['vs']['Closed'])} | "
                f"{_fmt(row['vs']['Average'])} | {_fmt(row['vs']['Oracle'])} | {_fmt(row['vs']['MPC'])} | "
                f"{_fmt(m['normalised'], 3, False)} | {_fmt(row['normalised_of_means'], 3, False)} | "
                f"{flies.get('policy', 0)} / {flies.get('closed', 0)} / "
                f"{flies.get('mpc', 0)} | {row.get('held_back', 0)} | {_gap(row['policy_gap_pct'])} | "
                f"{row['fallback']} ({row.get('rollbacks', 0)}) | "
                f"{row.get('checked', 0)} ({row.get('switched', 0)}) | "
                f"{row['decide_seconds']:.1f} |")
    lines += ["", "MPC margin over Closed (% of Closed's AuC, mean over units): " + ", ".join(
        f"{key} {group['twin']['mpc_margin_pct']:+.2f}" for key, group in summary.items() if "twin" in group),
        ""]
    if any("twin" in g["selection"] for g in summary.values()):
        lines += ["Twin-rank's selection: normalised regret (oracle - pick) / (oracle - worst) on "
                  "fine-tuned AuC (target <= 0.2 in-category, <= 0.35 novel and composite) and Spearman "
                  "between the twin scores and the candidates' true returns from the same buffer states "
                  "over the same horizon (target >= 0.7).", "",
                  "| split/category | normalised regret | Spearman (true returns) |", "|---|---|---|"]
        for key, group in summary.items():
            sel = group["selection"].get("twin")
            if sel:
                lines.append(f"| {key} | {_fmt(sel['regret_normalised'], 3, False)} | "
                             f"{_fmt(sel['spearman_true'], 3)} |")
        lines.append("")
    return lines


def write_report(result: ExperimentResult, out: Path) -> dict[str, Path]:
    """Write report.md, results.json and the figures into ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures_dir = out / "figures"
    summary = aggregate(result)
    curves = plot_learning_curves(result, figures_dir)
    figures = sorted(p.name for p in figures_dir.glob("curves_*.png"))
    try:
        figures += plot_distances(result, figures_dir)
    except Exception:  # the figures are a by-product; the tables must still be written
        logger.exception("could not draw the distance figures")
    estimate = _estimate(result)
    report = out / "report.md"
    report.write_text(_markdown(result, summary, estimate, figures))
    raw = {
        "command": result.command,
        "plan": {
            "splits": list(result.plan.splits), "seeds": list(result.plan.seeds),
            "scorers": list(result.plan.scorers), "categories": list(result.plan.categories),
            "targets": list(result.plan.targets) if result.plan.targets else None,
            "methods": list(result.plan.methods),
            "config": {k: v for k, v in result.plan.config.fingerprint().items()},
            "sensor_noise": result.plan.config.sensor_noise,
            "live_monitor": result.plan.config.live_monitor,
        },
        "timing": result.timing,
        "wall_seconds": result.wall_seconds,
        "workers": result.workers,
        "estimate": estimate,
        "paper_diff_pct": {f"{s}/{c}": v for (s, c), v in PAPER_DIFF_PCT.items()},
        "summary": summary,
        "units": [u.to_dict() for u in result.units],
        "curves": curves,
    }
    raw_path = out / "results.json"
    raw_path.write_text(json.dumps(raw, indent=1, default=json_default, allow_nan=True))
    return {"report": report, "results": raw_path, "figures": figures_dir}


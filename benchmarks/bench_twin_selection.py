"""Twin-rank's selection against what it is judged on: the fine-tuned AuC of an experiment's F-matrix.

Issue 13's selection target is the normalised regret ``(oracle - pick) / (oracle - worst)`` of the
candidate the ``twin`` scorer picks, on the total-reward AuC each candidate reached when it was
fine-tuned live for the whole budget (the F-matrix), and Spearman between the scores and those AuCs.
``bench_twin_rank.py`` judges a ranking against zero-shot returns from the buffer's states; this script
judges it against the F-matrix itself, so a scorer setting can be chosen for what the experiments
measure, without flying anything again.

It reads a finished ``ftc experiment`` directory (``--out``: its cache of buffers and fine-tuning runs)
and the library the experiment used (``--database-url``), rebuilds the same trials, identifies each
buffer as the experiment does (noise-free unless ``--sensor-noise``), then ranks every trial's
candidates (the extant policy and its library; no rules: the F-matrix fine-tunes policies only) under
each ``--setting`` and prints, per setting and split/category: the mean normalised regret with its 95 %
bootstrap interval over the units, the mean Spearman against the fine-tuned AuC, the share of units
where the pick is the oracle's, and the median wall time of one ranking of the trial's candidates (one
torch thread, the identification given); then the wall time of one ranking of 31 candidates (29
policies and the two rules, closed valves and MPC on the identified fault). Two reference rows need
no twin: ``zero-shot`` picks by the F-matrix's true zero-shot return (3 deterministic episodes from
reset on the true plant), and ``extant`` always keeps the extant policy (Vanilla).

A setting is ``horizon:samples:starts:start-source:policy-actions:objective``, for example
``50:8:4:buffer:deterministic:return`` (the scorer's defaults before 2026-12-20) or
``300:8:4:reset:sampled:rate`` (today's); trailing fields may be left out (the scorer's defaults).

    .venv/bin/python benchmarks/bench_twin_selection.py --out results/exp \\
        --database-url sqlite:///results/lib/library.db --seeds 5 [--split single-mode,novel] \\
        [--setting 50:8:4:buffer:deterministic:return --setting 300:4:4:reset:sampled:rate]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.experiments import metrics  # noqa: E402
from service.experiments.fmatrix import ExperimentConfig, Run, RunCache, load_model, run_hash  # noqa: E402
from service.experiments.pipeline import ExperimentPlan, needed_policies, policies_from_store  # noqa: E402
from service.experiments.protocol import EXTANT  # noqa: E402
from service.experiments.twin_runs import buffer_of, identify_buffer  # noqa: E402
from service.reuse.scorers import Candidate  # noqa: E402
from service.reuse.twin_scorer import TwinScorer, TwinScoreSettings, rule_candidates  # noqa: E402

#: the fields a setting's colon-separated parts fill, in order
SETTING_FIELDS = ("horizon", "samples", "starts", "starts_from", "policy_actions", "objective")
DEFAULT_SETTINGS = (
    "50:8:4:buffer:deterministic:return",
    "100:8:4:buffer:deterministic:return",
    "300:4:4:reset:deterministic:return",
    "300:4:4:reset:sampled:rate",
)


def parse_setting(text: str) -> TwinScoreSettings:
    """A :class:`TwinScoreSettings` from ``horizon:samples:starts:start-source:policy-actions:objective``
    (trailing parts optional); SystemExit naming the form otherwise."""
    parts = text.split(":")
    if not 1 <= len(parts) <= len(SETTING_FIELDS):
        raise SystemExit(f"a setting is {':'.join(SETTING_FIELDS)}, got {text!r}")
    types = {f.name: f.type for f in fields(TwinScoreSettings)}
    values: dict[str, object] = {}
    for name, part in zip(SETTING_FIELDS, parts, strict=False):
        values[name] = int(part) if types[name] in (int, "int") else part
    try:
        return TwinScoreSettings(**values)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"bad setting {text!r}: {exc}") from None


def label(s: TwinScoreSettings) -> str:
    return f"h{s.horizon} s{s.samples} k{s.starts} {s.starts_from} {s.policy_actions[:3]} {s.objective}"


def _interval(values: list[float]) -> str:
    mean, low, high = metrics.bootstrap_ci(values)
    return f"{mean:.3f} [{low:.3f}, {high:.3f}]"


def judge(rows: dict, name: str, key_row: str, aucs: np.ndarray, scores: np.ndarray) -> None:
    """Add one unit's judgement of ``scores`` (pick = the best score) against the fine-tuned ``aucs``."""
    pick = int(np.argmax(scores))
    spread = float(aucs.max() - aucs.min())
    regret = metrics.selection_regret(aucs, pick)
    rows.setdefault(name, {}).setdefault(key_row, []).append({
        "regret": regret / spread if spread > 0 else 0.0,
        "spearman": metrics.rank_correlation(scores, aucs),
        "top1": float(metrics.top1_hit(aucs, pick)),
    })


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="an ftc experiment's --out directory")
    parser.add_argument("--database-url", required=True, help="the library the experiment used")
    parser.add_argument("--split", default="single-mode,novel", help="comma-separated splits")
    parser.add_argument("--seeds", type=int, default=5, help="the experiment's --seeds")
    parser.add_argument("--steps", type=int, default=None, help="the experiment's --steps (default: its)")
    parser.add_argument("--sensor-noise", type=float, default=0.0, help="the experiment's --sensor-noise")
    parser.add_argument("--targets", default=None, help="the experiment's --targets (default: all)")
    parser.add_argument("--composite-targets", type=int, default=None, help="the composite split's count")
    parser.add_argument("--setting", action="append", help="a twin setting (repeatable); see the docstring")
    parser.add_argument("--repeats", type=int, default=3, help="timed rankings of 31 candidates per setting")
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = [parse_setting(s) for s in (args.setting or DEFAULT_SETTINGS)]

    from library_store.store import LibraryStore
    from service.experiments.protocol import composite_targets

    config_args = {"sensor_noise": args.sensor_noise}
    if args.steps is not None:
        config_args["budget"] = args.steps
    config = ExperimentConfig(**config_args)
    splits = tuple(s.strip() for s in args.split.split(",") if s.strip())
    composite = tuple(composite_targets(args.composite_targets)) if args.composite_targets else None
    targets = tuple(t.strip() for t in args.targets.split(",")) if args.targets else None
    plan = ExperimentPlan(splits=splits, seeds=tuple(range(args.seeds)), config=config, composite=composite,
                          targets=targets)
    trials = plan.trials()
    store = LibraryStore.open(args.database_url)
    policies = policies_from_store(store, needed_policies(trials))
    cache = RunCache(args.out / "cache")

    def cached(run: Run) -> dict:
        digest = run_hash(run, config, policies)
        path = cache.path(run, digest)
        if not path.exists():
            raise SystemExit(f"{path} is not in the cache: run the same `ftc experiment` first "
                             "(same library, seeds, steps and noise)")
        return cache.load(run, digest)

    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} cores; "
          f"{len(trials)} trials x {args.seeds} seeds; noise {args.sensor_noise:g} m")
    loaded = {name: load_model(policies.zips[name]).policy for name in needed_policies(trials)}
    identified: dict[tuple[str, int], tuple[object, object]] = {}
    rows: dict[str, dict[str, list[dict[str, float]]]] = {}
    walls: dict[str, list[float]] = {}
    for trial in trials:
        candidates = [Candidate(policies.ids.get(n), loaded[n], n) for n in trial.candidates]
        key_row = f"{trial.split}/{trial.category}"
        zero_shot = [float(np.mean(cached(Run("zero-shot", n, trial.target, 0))["returns"]))
                     for n in trial.candidates]
        for seed in plan.seeds:
            aucs = np.array([metrics.auc_sum(cached(Run("finetune", n, trial.target, seed))["reward"])
                             for n in trial.candidates])
            if (trial.target, seed) not in identified:
                buffer = buffer_of(cached(Run("buffer", EXTANT, trial.target, seed)))
                identified[(trial.target, seed)] = (buffer, identify_buffer(buffer, (), args.sensor_noise))
            buffer, identification = identified[(trial.target, seed)]

            extant = np.array([1.0 if n == EXTANT else 0.0 for n in trial.candidates])
            judge(rows, "extant (Vanilla)", key_row, aucs, extant)
            judge(rows, "zero-shot (true, reset)", key_row, aucs, np.array(zero_shot))
            for setting in settings:
                began = time.perf_counter()
                result = TwinScorer(setting).score(candidates, buffer, identification=identification)
                walls.setdefault(label(setting), []).append(time.perf_counter() - began)
                judge(rows, label(setting), key_row, aucs, np.array(result.scores))

    # one ranking of 31 candidates (29 policies, the first trial's repeated, and the two rules), timed
    first = trials[0]
    buffer, identification = identified[(first.target, plan.seeds[0])]
    pool = [Candidate(policies.ids.get(n), loaded[n], n) for n in first.candidates] * 3
    pool = pool[:29] + rule_candidates(identification)
    print(f"one ranking of 31 candidates (29 policies and the two rules), median of {args.repeats}:")
    for setting in settings:
        scorer, times = TwinScorer(setting), []
        for _ in range(args.repeats):
            began = time.perf_counter()
            scorer.score(pool, buffer, identification=identification)
            times.append(time.perf_counter() - began)
        print(f"    {label(setting):<34}{statistics.median(times):.3f} s")
    print(f"{'ranking':<34}{'s/rank':>7} | {'split/category':<22}{'norm. regret [95 % CI]':>26}"
          f"{'Spearman':>10}{'top-1':>7}")
    for name, per_row in rows.items():
        wall = statistics.median(walls[name]) if name in walls else float("nan")
        for j, (key_row, units) in enumerate(sorted(per_row.items())):
            first = f"{name:<34}{wall:>7.3f}" if j == 0 else " " * 41
            rho = [u["spearman"] for u in units if np.isfinite(u["spearman"])]
            print(f"{first} | {key_row:<22}{_interval([u['regret'] for u in units]):>26}"
                  f"{(np.mean(rho) if rho else float('nan')):>10.3f}"
                  f"{np.mean([u['top1'] for u in units]):>7.2f}")
        everything = [u["regret"] for units in per_row.values() for u in units]
        print(f"{'':<41} | {'all':<22}{_interval(everything):>26}")


if __name__ == "__main__":
    main()

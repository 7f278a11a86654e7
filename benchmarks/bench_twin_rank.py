"""Ranking on the twin: what a ranking of 31 candidates costs, and how good it is against full episodes.

For each fault (the 16 catalogue faults, plus ``--faults`` random composite faults drawn with
``random_fault`` from seed ``--seed``) a ``--steps`` buffer is collected on the true faulty plant as the
controller collects it (the extant nominal policy of the library, sampling), the fault is identified
from it (:func:`identify`, sensor noise ``--noise``), and the candidates are the library's active
policies (the nominal and the 16 catalogue policies) plus the two rules of :func:`rule_candidates`
(all valves closed; MPC on the identified fault). For each twin setting ``horizon:samples:starts[:k]``
the ``twin`` scorer ranks them, and the ranking is judged against the truth: each candidate's
undiscounted return over full 300-step episodes on the true faulty plant, from the same buffer states
the scorer started from (the zero-shot return of what would fly). Printed per setting and fault group:

- Spearman's rank correlation between twin scores and true returns (mean and minimum over faults);
- top-1: the share of faults where the twin's pick is the truly best candidate;
- normalised regret ``(best - pick) / (best - worst)`` of the true returns (mean, worst);
- the share of picks that are rules;
- the same figures for the library policies alone (``/policies``: the rules left out of the ranking and
  of the truth), which is what a rehearsal would start from;
- wall time of one ranking of 31 candidates (the 17 policies, 12 of them again, and the two rules; the
  identification given), median of ``--repeats`` on one fault, one torch thread; and the median
  identification time, which a ranking without a given identification adds.

The library comes from ``--data-dir`` (an ``FTC_DATA_DIR``); the quickest one is
``FTC_DATA_DIR=D ftc db upgrade && FTC_DATA_DIR=D ftc train --faults all --steps 40000`` (about 1.5 min).

    .venv/bin/python benchmarks/bench_twin_rank.py --data-dir D [--faults 8] [--settings 50:16:4,...]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.reuse.buffer import collect_buffer  # noqa: E402
from service.reuse.identification import IdentificationSettings, identify, measured  # noqa: E402
from service.reuse.scorers import Candidate  # noqa: E402
from service.reuse.twin import Twin  # noqa: E402
from service.reuse.twin_scorer import TwinScorer, TwinScoreSettings, recent_states, rule_candidates  # noqa: E402
from simulator.episode import MAX_EPISODE_STEPS  # noqa: E402
from simulator.faults import CATALOGUE, random_fault  # noqa: E402

DEFAULT_SETTINGS = "25:16:4,50:16:4,50:8:4,50:0:4,50:16:4:0,50:16:8,100:16:4"


def _parse_setting(text: str) -> TwinScoreSettings:
    parts = text.split(":")
    if len(parts) not in (3, 4):
        raise SystemExit(f"a setting is horizon:samples:starts[:k], got {text!r}")
    horizon, samples, starts = (int(p) for p in parts[:3])
    k = float(parts[3]) if len(parts) == 4 else TwinScoreSettings().k
    # from the buffer's states, deterministic, returns: what the truth here measures (the scorer's defaults
    # score whole episodes from resets since 2026-12-20; benchmarks/bench_twin_selection.py judges those)
    return TwinScoreSettings(horizon=horizon, samples=samples, starts=starts, k=k, starts_from="buffer",
                             policy_actions="deterministic", objective="return")


def _label(s: TwinScoreSettings) -> str:
    return f"h{s.horizon} s{s.samples} k{s.starts} lcb{s.k:g}"


def _load_library(data_dir: str) -> tuple[list[Candidate], object]:
    from library_store.store import LibraryStore

    os.environ["FTC_DATA_DIR"] = data_dir
    store = LibraryStore.open(check_schema=False)
    records = store.list_policies(status="active")
    if not records:
        raise SystemExit(
            f"no active policies in {data_dir}: FTC_DATA_DIR={data_dir} ftc db upgrade && "
            f"FTC_DATA_DIR={data_dir} ftc train --faults all --steps 40000"
        )
    models = {r.id: store.load_policy(r.id) for r in records}
    nominal = next((r for r in records if r.name == "nominal"), records[0])
    candidates = [Candidate(r.id, models[r.id].policy, r.name) for r in records]
    return candidates, models[nominal.id]


def _quality(scores: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    pick, best, worst = int(np.argmax(scores)), float(truth.max()), float(truth.min())
    rho = spearmanr(scores, truth).statistic if np.ptp(scores) > 0 else 0.0
    return {
        "spearman": float(rho),
        "top1": float(truth[pick] >= best),
        "regret": (best - float(truth[pick])) / (best - worst) if best > worst else 0.0,
    }


def _time_ranking(
    settings: TwinScoreSettings, policies: list[Candidate], case: dict, repeats: int
) -> tuple[float, int]:
    """Median wall time of ranking 31 candidates (29 policies, the library's repeated as needed, and the
    two rules) on one fault, and the number of candidates."""
    pool = policies * (29 // len(policies) + 1)
    candidates = pool[:29] + case["rules"]
    scorer = TwinScorer(settings)
    walls = []
    for _ in range(repeats):
        began = time.perf_counter()
        scorer.score(candidates, case["buffer"], identification=case["identification"])
        walls.append(time.perf_counter() - began)
    return statistics.median(walls), len(candidates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=".ftc", help="FTC_DATA_DIR of a trained library")
    parser.add_argument("--faults", type=int, default=8, help="random composite faults beside the catalogue")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=500, help="buffer length")
    parser.add_argument("--noise", type=float, default=0.0, help="sensor noise of the buffer (m)")
    parser.add_argument("--settings", default=DEFAULT_SETTINGS, help="horizon:samples:starts[:k], ...")
    parser.add_argument("--repeats", type=int, default=5, help="timed rankings per setting")
    parser.add_argument("--verbose", action="store_true", help="a line per fault and setting")
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = [_parse_setting(s) for s in args.settings.split(",")]
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} cores (shared machine)")

    policies, extant = _load_library(args.data_dir)
    rng = np.random.default_rng(args.seed)
    faults = [("catalogue", f) for f in CATALOGUE[1:]] + [
        ("composite", random_fault(rng)) for _ in range(args.faults)
    ]
    print(
        f"{len(policies)} library policies + closed + mpc on the identified fault; {len(faults)} faults "
        f"({len(faults) - args.faults} catalogue, {args.faults} composite, seed {args.seed}); "
        f"{args.steps}-step buffers of the extant nominal policy, noise {args.noise:g} m; truth: "
        f"{MAX_EPISODE_STEPS}-step episodes on the true plant from the scorer's start states"
    )
    ident_settings = IdentificationSettings(sensor_noise=args.noise)
    cases, identify_walls = [], []
    for i, (group, fault) in enumerate(faults):
        buffer = collect_buffer(extant, fault, steps=args.steps, seed=10_000 + i)
        if args.noise > 0:
            buffer = measured(buffer, args.noise, seed=20_000 + i)
        began = time.perf_counter()
        ident = identify(buffer, settings=ident_settings, seed=i)
        identify_walls.append(time.perf_counter() - began)
        cases.append({
            "group": group, "fault": fault, "buffer": buffer, "identification": ident,
            "rules": rule_candidates(ident), "truth": {},
        })

    results: dict[str, dict[str, list[dict[str, float]]]] = {}
    for setting in settings:
        groups = ("catalogue", "composite", "catalogue/policies", "composite/policies")
        per_group: dict[str, list[dict[str, float]]] = {g: [] for g in groups}
        for i, case in enumerate(cases):
            candidates = policies + case["rules"]
            scorer = TwinScorer(setting, seed=i)
            ranked = scorer.score(candidates, case["buffer"], identification=case["identification"])
            scores = np.array(ranked.scores)
            key = (setting.starts, setting.recent)
            if key not in case["truth"]:
                starts = recent_states(case["buffer"], setting.starts, setting.recent)
                true = Twin.from_fault(case["fault"]).returns([c.policy for c in candidates], starts)
                case["truth"][key] = true.mean(axis=(1, 2))
            truth = case["truth"][key]
            quality = _quality(scores, truth)
            quality["rule_pick"] = float(candidates[int(np.argmax(scores))].is_rule)
            per_group[case["group"]].append(quality)
            n_library = len(policies)  # the library alone: what a rehearsal would start from
            library = _quality(scores[:n_library], truth[:n_library])
            per_group[f"{case['group']}/policies"].append({**library, "rule_pick": 0.0})
            if args.verbose:
                pick, best = candidates[int(np.argmax(scores))].name, candidates[int(np.argmax(truth))].name
                identified = case["identification"].fault.key
                print(
                    f"    {_label(setting)} {case['fault'].key}: identified {identified}; spearman "
                    f"{quality['spearman']:.2f}, pick {pick}, best {best}, regret {quality['regret']:.3f}",
                    flush=True,
                )
        results[_label(setting)] = per_group

    median_identify = statistics.median(identify_walls)
    print(f"identification: median {median_identify:.3f} s per buffer (not in the ranking times)")
    header = (
        f"{'setting':<22}{'31 cand. s':>11} | {'group':<19}{'spearman mean/min':>19}{'top-1':>7}"
        f"{'regret mean/max':>17}{'rule picks':>11}"
    )
    print(header)
    for setting in settings:
        wall, n = _time_ranking(setting, policies, cases[0], args.repeats)
        for j, (group, rows) in enumerate(results[_label(setting)].items()):
            if not rows:
                continue
            rho = [r["spearman"] for r in rows]
            regret = [r["regret"] for r in rows]
            first = f"{_label(setting):<22}{wall:>11.3f}" if j == 0 else " " * 33
            print(
                f"{first} | {group:<19}{np.mean(rho):>11.3f} / {np.min(rho):.3f}"
                f"{np.mean([r['top1'] for r in rows]):>7.2f}{np.mean(regret):>9.3f} / {np.max(regret):.3f}"
                f"{np.mean([r['rule_pick'] for r in rows]):>11.2f}",
                flush=True,
            )
    print(f"(ranking times: {n} candidates, identification given, median of {args.repeats}, 1 torch thread)")
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()

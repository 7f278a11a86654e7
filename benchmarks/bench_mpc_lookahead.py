"""MPC's look-ahead: what one decision costs, and what it makes a ranking of 31 candidates on the twin cost.

The model-predictive rule scores the 64 valve patterns from each state over a 10-step look-ahead
(simulator/lookahead.py). This script times, in one process, :class:`PatternLookahead` against its
definition, the plain loop of ``step_batch`` and ``compute_reward`` (:func:`plain_returns`, what the
rule ran before), and prints the medians and their ratio:

1. one decision for N states (N = 1: an MPC-flown control step; 32: the MPC rows of a ranking, 8
   posterior plants x 4 starts), on a composite fault with a stuck valve and on a leak;
2. with ``--data-dir`` (an ``FTC_DATA_DIR`` holding a trained library), one ranking of 31 candidates
   (29 library policies, repeated as needed, all valves closed and MPC on the identified fault) with the
   ``twin`` scorer's default settings, the identification given, one torch thread: issue 13's <= 1 s
   target. The same ranking is run with an MPC planning by the plain loop, as the baseline.

    .venv/bin/python benchmarks/bench_mpc_lookahead.py [--data-dir D] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.reuse.rules import ModelPredictive  # noqa: E402
from simulator.faults import parse_fault  # noqa: E402
from simulator.lookahead import plain_returns  # noqa: E402
from simulator.plant import VALVE_PATTERNS  # noqa: E402

FAULTS = {
    "stuck valve + pump": [{"kind": "valve_stuck", "tanks": [2], "magnitude": 0.4},
                           {"kind": "pump", "tanks": [4], "magnitude": 0.3}],
    "leak": {"kind": "leak", "tanks": [1], "magnitude": 0.006},
}


class PlainMPC(ModelPredictive):
    """The rule planning with the plain loop (the baseline)."""

    def predicted_returns(self, levels: np.ndarray) -> np.ndarray:
        x = np.repeat(np.asarray(levels, dtype=np.float64).reshape(-1, 6), len(VALVE_PATTERNS), axis=0)
        n = x.shape[0] // len(VALVE_PATTERNS)
        lookahead = self._lookahead(n)  # its parameters and patterns, planned by the plain loop
        total = plain_returns(x, lookahead.patterns, lookahead.params, self.horizon, self.hold, self.gamma)
        return total.reshape(n, len(VALVE_PATTERNS))


def _median(call: Any, repeats: int) -> float:
    walls = []
    for _ in range(repeats):
        began = time.perf_counter()
        call()
        walls.append(time.perf_counter() - began)
    return statistics.median(walls)


def _decisions(repeats: int) -> None:
    print(f"{'fault':<20}{'states':>7}{'plain ms':>10}{'lookahead ms':>14}{'ratio':>7}")
    rng = np.random.default_rng(0)
    for label, fault in FAULTS.items():
        for n in (1, 32):
            levels = rng.uniform(0.2, 0.9, size=(n, 6))
            fast, plain = ModelPredictive(fault), PlainMPC(fault)
            assert np.array_equal(fast.predicted_returns(levels), plain.predicted_returns(levels))
            t_plain = _median(lambda p=plain, x=levels: p.act(x), repeats * 20)
            t_fast = _median(lambda f=fast, x=levels: f.act(x), repeats * 20)
            print(f"{label:<20}{n:>7}{t_plain * 1e3:>10.2f}{t_fast * 1e3:>14.2f}{t_plain / t_fast:>7.2f}",
                  flush=True)


def _ranking(data_dir: str, repeats: int) -> None:
    from library_store.store import LibraryStore
    from service.reuse.buffer import collect_buffer
    from service.reuse.identification import identify
    from service.reuse.scorers import Candidate
    from service.reuse.twin_scorer import TwinScorer, TwinScoreSettings, rule_candidates

    os.environ["FTC_DATA_DIR"] = data_dir
    store = LibraryStore.open(check_schema=False)
    records = store.list_policies(status="active")
    if not records:
        raise SystemExit(f"no active policies in {data_dir}: run ftc train there first")
    models = {r.id: store.load_policy(r.id) for r in records}
    nominal = next((r for r in records if r.name == "nominal"), records[0])
    policies = [Candidate(r.id, models[r.id].policy, r.name) for r in records]
    fault = parse_fault(FAULTS["stuck valve + pump"])
    buffer = collect_buffer(models[nominal.id], fault, steps=500, seed=0)
    identification = identify(buffer, seed=0)
    rules = rule_candidates(identification)
    plain_rules = [Candidate(None, PlainMPC(identification.fault), "mpc") if c.name == "mpc" else c
                   for c in rules]
    pool = (policies * (29 // len(policies) + 1))[:29]
    scorer = TwinScorer(TwinScoreSettings())
    settings = scorer.settings
    print(f"\nranking of {len(pool) + len(rules)} candidates ({len(pool)} policies, closed, mpc), "
          f"horizon {settings.horizon} from {settings.starts_from}s x {settings.starts}, "
          f"{settings.samples} posterior plants, {settings.policy_actions} PPO valves, {settings.objective}; "
          f"fault {fault.key}, identified {identification.fault.key}")

    def rank(candidates: list[Candidate]) -> Any:
        return scorer.score(candidates, buffer, identification=identification)

    assert rank(pool + rules).scores == rank(pool + plain_rules).scores, "the look-ahead changed a score"
    t_plain = _median(lambda: rank(pool + plain_rules), repeats)
    t_fast = _median(lambda: rank(pool + rules), repeats)
    t_policies = _median(lambda: rank(pool + rules[:1]), repeats)
    print(f"  plain MPC {t_plain:.3f} s, look-ahead MPC {t_fast:.3f} s (ratio {t_plain / t_fast:.2f}); "
          f"without MPC {t_policies:.3f} s; median of {repeats}, 1 torch thread")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", help="FTC_DATA_DIR of a trained library (for the ranking)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} cores")
    _decisions(args.repeats)
    if args.data_dir:
        _ranking(args.data_dir, args.repeats)
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()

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
   target, on two faults. The same ranking is run with an MPC planning by the plain loop, as the
   baseline; and the MPC decisions one ranking made are counted against its roll-out's steps (the
   roll-out stops asking MPC once MPC's own episodes all ended, while the policies' go on).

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

import service.reuse.twin as twin_module  # noqa: E402
from service.reuse.rules import ModelPredictive  # noqa: E402
from simulator.faults import parse_fault  # noqa: E402
from simulator.lookahead import plain_returns  # noqa: E402
from simulator.plant import VALVE_PATTERNS  # noqa: E402

FAULTS = {
    "stuck valve + pump": [{"kind": "valve_stuck", "tanks": [2], "magnitude": 0.4},
                           {"kind": "pump", "tanks": [4], "magnitude": 0.3}],
    "leak": {"kind": "leak", "tanks": [1], "magnitude": 0.006},
}

#: the faults of the ranking: the decisions' composite one, and the first composite trial's (two leaks
#: and a stuck valve: MPC's episodes there end about 100 steps before a library policy's)
RANKING_FAULTS = {
    "stuck valve + pump": FAULTS["stuck valve + pump"],
    "2 leaks + stuck valve": "leak[1,5]@0.00213+leak[2,3]@0.00853+valve_stuck[3,5]@0.4647",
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
    pool = (policies * (29 // len(policies) + 1))[:29]
    scorer = TwinScorer(TwinScoreSettings())
    settings = scorer.settings
    print(f"\nranking of 31 candidates ({len(pool)} policies, closed, mpc), horizon {settings.horizon} from "
          f"{settings.starts_from}s x {settings.starts}, {settings.samples} posterior plants, "
          f"{settings.policy_actions} PPO valves, {settings.objective}; median of {repeats}, 1 torch thread")
    print(f"{'fault':<22}{'plain s':>8}{'look-ahead s':>13}{'ratio':>7}{'no MPC s':>9}"
          f"{'MPC decisions / roll-out steps':>32}")
    for label, spec in RANKING_FAULTS.items():
        fault = parse_fault(spec)
        buffer = collect_buffer(models[nominal.id], fault, steps=500, seed=0)
        identification = identify(buffer, seed=0)
        rules = rule_candidates(identification)
        plain_rules = [Candidate(None, PlainMPC(identification.fault), "mpc") if c.name == "mpc" else c
                       for c in rules]

        def rank(candidates: list[Candidate], buffer: Any = buffer, ident: Any = identification) -> Any:
            return scorer.score(candidates, buffer, identification=ident)

        assert rank(pool + rules).scores == rank(pool + plain_rules).scores, "the look-ahead changed a score"
        t_plain = _median(lambda r=plain_rules: rank(pool + r), repeats)
        t_fast = _median(lambda r=rules: rank(pool + r), repeats)
        t_policies = _median(lambda r=rules: rank(pool + r[:1]), repeats)
        decisions, steps = _mpc_decisions(lambda r=rules: rank(pool + r))
        print(f"{label:<22}{t_plain:>8.3f}{t_fast:>13.3f}{t_plain / t_fast:>7.2f}{t_policies:>9.3f}"
              f"{f'{decisions} / {steps}':>32}", flush=True)


def _mpc_decisions(call: Any) -> tuple[int, int]:
    """How many MPC decisions one ranking made, and how many steps its roll-out ran (the last episode's
    end): ``Twin.returns`` stops asking a rule once its own episodes all ended."""
    decisions, steps = 0, 0
    act, step = ModelPredictive.act, twin_module.step_batch

    def counting_act(self: ModelPredictive, levels: np.ndarray) -> np.ndarray:
        nonlocal decisions
        decisions += 1
        return act(self, levels)

    def counting_step(*args: Any, **kwargs: Any) -> Any:
        nonlocal steps
        steps += 1
        return step(*args, **kwargs)

    ModelPredictive.act, twin_module.step_batch = counting_act, counting_step  # type: ignore[method-assign]
    try:
        call()
    finally:
        ModelPredictive.act, twin_module.step_batch = act, step  # type: ignore[method-assign]
    return decisions, steps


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

"""Rehearsal on the twin: what rehearsing the extant policy on the identified twin buys, predicted and true.

For each fault (``--catalogue`` catalogue faults and ``--composite`` random composite faults drawn with
``random_fault`` from seed ``--seed``) a 500-step buffer of the extant policy (the library's nominal
policy, sampling) is collected on the true faulty plant, the fault is identified from it
(:func:`identify`, sensor noise ``--noise``), and :func:`rehearse` fine-tunes the extant policy on the
twin for each budget of ``--steps`` (PPO alone, imitation off) and, for each ``--imitation-rounds``,
once more with the MPC teacher's imitation first (1 round: MPC's own states; more: DAgger rounds), then
``--imitation-steps`` PPO steps (0: the imitation alone). Printed per fault and policy: the twin's evaluation
(posterior mean and lower bound over the evaluation twin's 8 plants, 4 buffer start states, 300
steps) and the true return (the same deterministic policy on the true faulty plant from the same
start states, 300 steps), the twin steps, the wall time and the checkpoint kept (PPO steps; ``i``:
after the imitation). MPC on the
identified fault and all valves closed are printed beside for scale (true returns). One torch thread.

The library comes from ``--library`` (a SQLAlchemy URL; a 40,000-step library trained by ``ftc train``).

    nice -n 10 .venv/bin/python benchmarks/bench_rehearsal.py --library sqlite:////tmp/ftc-twinrank/library.db
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from library_store.serialization import load_ppo  # noqa: E402
from library_store.store import LibraryStore  # noqa: E402
from service.control.rehearsal import RehearsalSettings, rehearse  # noqa: E402
from service.reuse.buffer import collect_buffer  # noqa: E402
from service.reuse.identification import IdentificationSettings, identify  # noqa: E402
from service.reuse.rules import ClosedValves, ModelPredictive  # noqa: E402
from service.reuse.twin import Twin  # noqa: E402
from simulator.episode import MAX_EPISODE_STEPS  # noqa: E402
from simulator.faults import parse_fault, random_fault  # noqa: E402

DEFAULT_CATALOGUE = "valves25-1,leaks-1,pumps-3"


def _faults(catalogue: str, composite: int, seed: int) -> list:
    faults = [parse_fault(name) for name in catalogue.split(",") if name]
    rng = np.random.default_rng(seed)
    return faults + [random_fault(rng) for _ in range(composite)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--library", default=os.environ.get("FTC_LIBRARY", "sqlite:////tmp/ftc-twinrank/library.db"))
    parser.add_argument("--catalogue", default=DEFAULT_CATALOGUE)
    parser.add_argument("--composite", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--steps", default="20000,50000")
    parser.add_argument("--imitation-steps", type=int, default=20_000,
                        help="PPO steps after the imitation; -1: no imitation row")
    parser.add_argument("--imitation-rounds", default=str(RehearsalSettings.imitation_rounds),
                        help="comma-separated imitation rounds, a row each (1: MPC's states; more: DAgger)")
    parser.add_argument("--imitation-epochs", type=int, default=RehearsalSettings.imitation_epochs)
    parser.add_argument("--wall", type=float, default=600.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    store = LibraryStore.open(args.library)
    nominal = store.find_policy_for_fault(parse_fault(None).key)
    if nominal is None:
        raise SystemExit(f"{args.library}: no nominal policy")
    extant = load_ppo(store.load_artifact(nominal.id))
    budgets = [int(s) for s in args.steps.split(",") if s]
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}, {os.cpu_count()} cores (shared)")
    print(f"extant policy: library policy {nominal.id} (nominal); buffer 500 steps, noise {args.noise} m; "
          f"rehearsal {RehearsalSettings.plants} posterior plants, evaluation {RehearsalSettings.samples} "
          f"plants x {RehearsalSettings.eval_starts} buffer starts x {RehearsalSettings.eval_horizon} steps")
    header = (f"{'fault':44} {'policy':16} {'twin mean':>9} {'twin low':>9} {'true':>7} {'steps':>7} "
              f"{'wall s':>7} {'kept at':>7}")
    print(header)
    gains: list[tuple[str, float, float]] = []
    for k, fault in enumerate(_faults(args.catalogue, args.composite, args.seed)):
        buffer = collect_buffer(extant, fault, steps=500, seed=args.seed + k)
        ident = identify(buffer, None, IdentificationSettings(sensor_noise=args.noise), seed=args.seed)
        truth = Twin.from_fault(fault)
        label = fault.key if len(fault.key) <= 44 else fault.key[:41] + "..."
        runs = [(f"rehearsed {b // 1000}k",
                 RehearsalSettings(steps=b, wall_s=args.wall, seed=args.seed, imitation=False), b)
                for b in budgets]
        if args.imitation_steps >= 0:
            for rounds in (int(r) for r in args.imitation_rounds.split(",") if r):
                runs.append((f"imit.{rounds}r+PPO {args.imitation_steps // 1000}k",
                             RehearsalSettings(steps=args.imitation_steps, wall_s=args.wall, seed=args.seed,
                                               imitation=True, imitation_rounds=rounds,
                                               imitation_epochs=args.imitation_epochs),
                             args.imitation_steps))
        starts = None
        start_true = None
        for name, settings, _ in runs:
            result = rehearse(extant, ident, settings, buffer=buffer)
            starts = result.start_levels
            true = truth.returns([extant, result.model], starts, MAX_EPISODE_STEPS).mean(axis=(1, 2))
            if start_true is None:
                start_true = float(true[0])
                print(f"{label:44} {'extant':16} {result.before.mean:9.1f} {result.before.low:9.1f} "
                      f"{start_true:7.1f} {0:7d} {0.0:7.1f} {'':>7}")
            print(f"{'':44} {name:16} {result.after.mean:9.1f} {result.after.low:9.1f} {true[1]:7.1f} "
                  f"{result.steps + result.imitation_steps:7d} {result.wall_s:7.1f} "
                  f"{str(result.checkpoint) + ('i' if result.imitated else ''):>7}"
                  f"{'  (wall)' if result.stopped_by == 'wall' else ''}")
            gains.append((name, result.after.mean - result.before.mean, float(true[1] - true[0])))
        began = time.perf_counter()
        rules = truth.returns([ModelPredictive(ident.fault), ClosedValves()], starts, MAX_EPISODE_STEPS)
        rules = rules.mean(axis=(1, 2))
        print(f"{'':44} {'MPC (identified)':16} {'':9} {'':9} {rules[0]:7.1f}   (true plant, "
              f"{time.perf_counter() - began:.1f} s)")
        print(f"{'':44} {'closed valves':16} {'':9} {'':9} {rules[1]:7.1f}")
        sys.stdout.flush()
    print("mean gain over the extant policy (twin mean / true):")
    for name in dict.fromkeys(n for n, _, _ in gains):
        twin_gain = [g for n, g, _ in gains if n == name]
        true_gain = [g for n, _, g in gains if n == name]
        print(f"  {name:16} {np.mean(twin_gain):+7.1f} / {np.mean(true_gain):+7.1f}")
    print(f"load average at the end {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()

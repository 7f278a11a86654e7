"""Does the library really learn? Per fault: the learned policy against all-valves-closed, random valves
(and, with --mpc, the model-predictive reference), each on its own fault, with the step budget.

Every controller runs the same seeded episodes (service.rl.training.evaluate: episode i reset with
seed EVAL_SEED + i, deterministic actions for the learned policy). Policies are trained here from scratch
(--steps, --workers) or taken from the library (--from-library: the newest active policy per fault).
Prints a table; asserts nothing.

    .venv/bin/python benchmarks/library_quality.py [--faults all] [--steps 40000] [--workers 2]
        [--episodes 10] [--mpc] [--from-library] [--engine cohort|sb3] [--set ent_coef=0.005 ...]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from service.reuse.rules import make_rule
from service.rl.training import ENGINES, PPO_CONFIG, TrainJob, evaluate, library_faults, train_many


def _overrides(pairs: list[str]) -> dict:
    """``KEY=VALUE`` overrides of PPO_CONFIG (values parsed as JSON, ``none`` as None)."""
    config = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        if key not in PPO_CONFIG:
            raise SystemExit(f"--set {pair}: {key!r} is not a PPO_CONFIG key ({', '.join(PPO_CONFIG)})")
        config[key] = None if value.lower() == "none" else json.loads(value)
    return config


def _trained(faults, steps: int, seed: int, workers: int, config: dict, engine: str):
    from library_store.serialization import load_ppo

    jobs = [TrainJob(fault=f.to_dict(), seed=seed, steps=steps, config=config, engine=engine) for f in faults]
    models = {}
    for index, result in train_many(jobs, workers=workers):
        models[faults[index].key] = (load_ppo(result.artifact), steps)
        selection = result.summary.get("selection")
        chosen = f", checkpoint at step {selection['step']}" if selection else ""
        print(f"  trained {faults[index].name} in {result.summary['wall_s']:.0f} s{chosen}", flush=True)
    return models


def _from_library(faults):
    from library_store import LibraryStore

    models = {}
    with LibraryStore.open() as store:
        for fault in faults:
            records = store.list_policies(fault_key=fault.key, status="active")
            if records:
                record = records[-1]
                models[fault.key] = (store.load_policy(record.id), record.hyperparameters.get("total_steps"))
    return models


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faults", default="all")
    parser.add_argument("--steps", type=int, default=int(PPO_CONFIG["total_steps"]))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--mpc", action="store_true", help="also evaluate the model-predictive reference")
    parser.add_argument("--from-library", action="store_true")
    parser.add_argument("--engine", choices=ENGINES, default="cohort",
                        help="cohort: all runs in lockstep (default); sb3: one SB3 learn() per run")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a PPO_CONFIG entry for this run, e.g. --set ent_coef=0.005")
    args = parser.parse_args()
    torch.set_num_threads(1)
    faults = library_faults(args.faults)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    started = time.perf_counter()
    if args.from_library:
        models = _from_library(faults)
    else:
        models = _trained(faults, args.steps, args.seed, args.workers, _overrides(args.set), args.engine)
    header = f"{'fault':<12}{'budget':>8}{'learned':>9}{'closed':>9}{'random':>9}"
    print(header + (f"{'mpc':>9}" if args.mpc else "") + "  beats both")
    wins = 0
    for fault in faults:
        if fault.key not in models:
            print(f"{fault.name:<12}  (no policy)")
            continue
        model, budget = models[fault.key]
        learned = evaluate(model, fault, episodes=args.episodes)["mean_return"]
        closed = evaluate(make_rule("closed"), fault, episodes=args.episodes)["mean_return"]
        random = evaluate(make_rule("random", seed=args.seed), fault, episodes=args.episodes)["mean_return"]
        row = f"{fault.name:<12}{budget or 0:>8}{learned:>9.1f}{closed:>9.1f}{random:>9.1f}"
        if args.mpc:
            row += f"{evaluate(make_rule('mpc', fault), fault, episodes=args.episodes)['mean_return']:>9.1f}"
        beats = learned > closed and learned > random
        wins += beats
        print(row + f"  {'yes' if beats else 'NO'}", flush=True)
    print(f"{wins}/{len(models)} policies beat both rules; {time.perf_counter() - started:.0f} s in all")


if __name__ == "__main__":
    main()

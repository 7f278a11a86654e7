"""Training throughput: env-steps/s of one PPO run (single env vs the batched VecEnv), and the wall time
of the whole library (nominal + 16 faults) with local workers.

Every run uses the one configuration (service.reuse.training.PPO_CONFIG); only the rollout layout differs
in the single-env row (1 env x 500 steps). Prints medians over --repeats; asserts nothing.

    .venv/bin/python benchmarks/bench_training.py [--steps 20000] [--repeats 3]
        [--library-steps 40000] [--workers 2] [--skip-library]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from service.reuse.training import PPO_CONFIG, TrainJob, make_ppo, train_many
from simulator.env import FuelTanksEnv, FuelTanksVecEnv
from simulator.faults import CATALOGUE


def _rate(env_factory, steps: int, repeats: int) -> float:
    rates = []
    for seed in range(repeats):
        model = make_ppo(env_factory(seed), seed=seed)
        started = time.perf_counter()
        model.learn(total_timesteps=steps)
        rates.append(model.num_timesteps / (time.perf_counter() - started))
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--library-steps", type=int, default=int(PPO_CONFIG["total_steps"]))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip-library", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    n_envs = int(PPO_CONFIG["n_envs"])
    print(f"load average before: {os.getloadavg()} on {os.cpu_count()} cores")
    single = _rate(lambda s: FuelTanksEnv(), args.steps, args.repeats)
    print(f"one training run, single FuelTanksEnv (1 x 500):      {single:8.0f} env-steps/s")
    batched = _rate(lambda s: FuelTanksVecEnv(n_envs, seed=s), args.steps, args.repeats)
    print(f"one training run, FuelTanksVecEnv ({n_envs} x {500 // n_envs}):      {batched:8.0f} env-steps/s")
    if args.skip_library:
        return
    jobs = [TrainJob(fault=f.to_dict(), seed=0, steps=args.library_steps) for f in CATALOGUE]
    started = time.perf_counter()
    for index, result in train_many(jobs, workers=args.workers):
        print(f"  {jobs[index].name:<12} {result.summary['wall_s']:6.1f} s "
              f"(return {result.summary['evaluation']['mean_return']:.1f})", flush=True)
    wall = time.perf_counter() - started
    print(f"whole library: {len(jobs)} policies x {args.library_steps} steps, {args.workers} workers: "
          f"{wall:.1f} s wall")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()

"""Training throughput: env-steps/s of one SB3 PPO run (single env and the batched VecEnv), of PPO
cohorts of several sizes (service/rl/cohort.py), and the wall time of the whole library (nominal + 16
faults) with local workers.

Every run uses the one configuration (service.rl.training.PPO_CONFIG); only the rollout layout differs
in the single-env row (1 env x 500 steps). The cohort rows give a ratio against the SB3 VecEnv run
measured in the same process. Prints medians over --repeats; asserts nothing.

    .venv/bin/python benchmarks/bench_training.py [--steps 20000] [--repeats 3] [--cohorts 1,8,17,32]
        [--library-steps 40000,200000] [--workers 2] [--engines cohort,sb3] [--skip-library]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from service.rl.cohort import CohortRun, PPOCohort
from service.rl.training import PPO_CONFIG, TrainJob, make_ppo, train_many
from service.rl.vecenv import FuelTanksVecEnv
from simulator.env import FuelTanksEnv
from simulator.faults import CATALOGUE


def _rate(env_factory, steps: int, repeats: int) -> float:
    rates = []
    for seed in range(repeats):
        model = make_ppo(env_factory(seed), seed=seed)
        started = time.perf_counter()
        model.learn(total_timesteps=steps)
        rates.append(model.num_timesteps / (time.perf_counter() - started))
    return statistics.median(rates)


def _cohort_rate(size: int, steps: int, repeats: int) -> float:
    rates = []
    for repeat in range(repeats):
        cohort = PPOCohort([CohortRun(CATALOGUE[i % len(CATALOGUE)], 100 * repeat + i) for i in range(size)])
        started = time.perf_counter()
        cohort.learn(steps)
        rates.append(size * cohort.num_timesteps / (time.perf_counter() - started))
    return statistics.median(rates)


def _library(steps: int, workers: int, engine: str) -> float:
    jobs = [TrainJob(fault=f.to_dict(), seed=0, steps=steps, engine=engine) for f in CATALOGUE]
    started = time.perf_counter()
    returns = {}
    for index, result in train_many(jobs, workers=workers):
        returns[jobs[index].name] = result.summary["evaluation"]["mean_return"]
    wall = time.perf_counter() - started
    shown = ", ".join(f"{name} {value:.1f}" for name, value in returns.items())
    print(f"whole library, {engine}: {len(jobs)} policies x {steps} steps, {workers} workers: "
          f"{wall:.1f} s wall (selection and evaluation included)\n    returns: {shown}", flush=True)
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cohorts", default="1,8,17,32", help="cohort sizes to time")
    parser.add_argument("--library-steps", default=f"40000,{PPO_CONFIG['total_steps']}",
                        help="budgets of the whole-library runs, comma-separated")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--engines", default="cohort", help="engines of the whole-library runs: cohort,sb3")
    parser.add_argument("--skip-library", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    n_envs = int(PPO_CONFIG["n_envs"])
    print(f"load average before: {os.getloadavg()} on {os.cpu_count()} cores")
    single = _rate(lambda s: FuelTanksEnv(), args.steps, args.repeats)
    print(f"one SB3 run, single FuelTanksEnv (1 x 500):        {single:8.0f} env-steps/s")
    batched = _rate(lambda s: FuelTanksVecEnv(n_envs, seed=s), args.steps, args.repeats)
    print(f"one SB3 run, FuelTanksVecEnv ({n_envs} x {500 // n_envs}):          {batched:8.0f} env-steps/s")
    for size in (int(s) for s in args.cohorts.split(",") if s.strip()):
        rate = _cohort_rate(size, args.steps, args.repeats)
        print(f"cohort of {size:>3} runs ({n_envs} x {500 // n_envs} each), one process: "
              f"{rate:8.0f} env-steps/s ({rate / batched:.1f}x the SB3 VecEnv run)", flush=True)
    if args.skip_library:
        return
    for engine in (e.strip() for e in args.engines.split(",") if e.strip()):
        for steps in (int(s) for s in args.library_steps.split(",") if s.strip()):
            _library(steps, args.workers, engine)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()

"""Speed of the plant: single-env steps/s through gymnasium.make, batched plant-steps/s.

Prints figures (median of repeats); asserts nothing. Targets (issue 2): >= 25,000 env.step/s single,
>= 5,000,000 plant-steps/s at batch 16384. Run: ``.venv/bin/python benchmarks/bench_plant.py``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import simulator  # noqa: F401  (registers FuelTanks-v0)
from simulator.env import FuelTanksVecEnv
from simulator.faults import CATALOGUE
from simulator.plant import BatchParams, step_batch


def bench_single(steps: int, repeats: int) -> list[float]:
    """env.step per second with random valves through gymnasium.make (wrappers included)."""
    env = gym.make("FuelTanks-v0", fault=9)
    rng = np.random.default_rng(0)
    actions = list(rng.integers(0, 2, (steps, 6), dtype=np.int8))
    rates = []
    for r in range(repeats):
        env.reset(seed=r)
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        rates.append(steps / (time.perf_counter() - start))
    return rates


def bench_batch(n: int, steps: int, repeats: int) -> list[float]:
    """Plant-steps per second of step_batch on n plants with mixed catalogue faults and random valves."""
    rng = np.random.default_rng(n)
    params = BatchParams.stack([CATALOGUE[int(i)].apply() for i in rng.integers(0, len(CATALOGUE), n)])
    valves = rng.integers(0, 2, (steps, n, 6), dtype=np.int8)
    rates = []
    for _ in range(repeats):
        levels = 1.0 - 0.2 * rng.random((n, 6))
        start = time.perf_counter()
        for k in range(steps):
            levels = step_batch(levels, valves[k], params).levels
        rates.append(n * steps / (time.perf_counter() - start))
    return rates


def bench_vecenv(n: int, steps: int, repeats: int) -> list[float]:
    """Plant-steps per second of the SB3 VecEnv (reward, termination, autoreset; no per-step infos)."""
    vec = FuelTanksVecEnv(n, faults=9, seed=0, step_infos=False)
    vec.reset()
    actions = np.random.default_rng(0).integers(0, 2, (steps, n, 6), dtype=np.int8)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for k in range(steps):
            vec.step(actions[k])
        rates.append(n * steps / (time.perf_counter() - start))
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    args = parser.parse_args()
    scale = 10 if args.quick else 1
    single = bench_single(20000 // scale, args.repeats)
    print(f"single env (gymnasium.make, random valves): {statistics.median(single):12,.0f} steps/s "
          f"({1e6 / statistics.median(single):.1f} us/step), median of {args.repeats}")
    for n, steps in ((1, 5000), (64, 2000), (1024, 500), (16384, 60)):
        rates = bench_batch(n, max(steps // scale, 5), args.repeats)
        median = statistics.median(rates)
        print(f"batched plant, batch {n:6d}: {median:14,.0f} plant-steps/s ({n / median * 1e3:8.3f} ms/step)")
    for n in (16, 16384):
        rates = bench_vecenv(n, max((2000 if n == 16 else 40) // scale, 5), args.repeats)
        median = statistics.median(rates)
        print(f"SB3 VecEnv,     batch {n:6d}: {median:14,.0f} plant-steps/s "
              f"({n / median * 1e3:8.3f} ms/step)")


if __name__ == "__main__":
    main()

"""Speed of the plant: single-env steps/s through gymnasium.make, batched plant-steps/s.

Prints figures (median of repeats); asserts nothing. Each figure is given twice: from wall-clock time
and from this process's CPU time (``time.process_time``), which stays meaningful on a shared machine
where other processes hold the cores (the wall figure is then lower by the load factor).
Targets (issue 2): >= 25,000 env.step/s single, >= 5,000,000 plant-steps/s at batch 16384.
Run: ``.venv/bin/python benchmarks/bench_plant.py`` (``--quick`` for a smoke run).
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import simulator  # noqa: F401  (registers FuelTanks-v0)
from service.rl.vecenv import FuelTanksVecEnv
from simulator.faults import CATALOGUE
from simulator.plant import BatchParams, step_batch


def bench_single(steps: int, repeats: int) -> list[tuple[float, float]]:
    """env.step per second with random valves through gymnasium.make (wrappers included)."""
    env = gym.make("FuelTanks-v0", fault=9)
    rng = np.random.default_rng(0)
    actions = list(rng.integers(0, 2, (steps, 6), dtype=np.int8))
    rates = []
    for r in range(repeats):
        env.reset(seed=r)
        start, cpu = time.perf_counter(), time.process_time()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        rates.append((steps / (time.perf_counter() - start), steps / (time.process_time() - cpu)))
    return rates


def bench_batch(n: int, steps: int, repeats: int) -> list[tuple[float, float]]:
    """Plant-steps per second of step_batch on n plants with mixed catalogue faults and random valves."""
    rng = np.random.default_rng(n)
    params = BatchParams.stack([CATALOGUE[int(i)].apply() for i in rng.integers(0, len(CATALOGUE), n)])
    valves = rng.integers(0, 2, (steps, n, 6), dtype=np.int8)
    rates = []
    step_batch(1.0 - 0.2 * rng.random((n, 6)), valves[0], params)  # warm-up (scratch arrays)
    for _ in range(repeats):
        levels = 1.0 - 0.2 * rng.random((n, 6))
        start, cpu = time.perf_counter(), time.process_time()
        for k in range(steps):
            levels = step_batch(levels, valves[k], params).levels
        rates.append((n * steps / (time.perf_counter() - start), n * steps / (time.process_time() - cpu)))
    return rates


def bench_vecenv(n: int, steps: int, repeats: int) -> list[tuple[float, float]]:
    """Plant-steps per second of the SB3 VecEnv (reward, termination, autoreset; no per-step infos)."""
    vec = FuelTanksVecEnv(n, faults=9, seed=0, step_infos=False)
    vec.reset()
    actions = np.random.default_rng(0).integers(0, 2, (steps, n, 6), dtype=np.int8)
    rates = []
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        for k in range(steps):
            vec.step(actions[k])
        rates.append((n * steps / (time.perf_counter() - start), n * steps / (time.process_time() - cpu)))
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    args = parser.parse_args()
    scale = 10 if args.quick else 1

    def report(label: str, rates: list[tuple[float, float]], n: int | None, unit: str) -> None:
        wall = statistics.median(r[0] for r in rates)
        cpu = statistics.median(r[1] for r in rates)
        per = f"{1e6 / wall:9.1f} us/step" if n is None else f"{n / wall * 1e3:9.3f} ms/batch-step"
        print(f"{label:38s} wall {wall:14,.0f} {unit} ({per});  cpu-time {cpu:14,.0f} {unit}")

    print(f"median of {args.repeats} repeats")
    report("single env (gymnasium.make, random)", bench_single(20000 // scale, args.repeats), None, "steps/s")
    for n, steps in ((1, 5000), (64, 2000), (1024, 500), (16384, 60)):
        report(f"batched plant, batch {n}", bench_batch(n, max(steps // scale, 5), args.repeats), n,
               "plant-steps/s")
    for n in (16, 16384):
        steps = max((2000 if n == 16 else 40) // scale, 5)
        report(f"SB3 VecEnv (no step infos), batch {n}", bench_vecenv(n, steps, args.repeats), n,
               "plant-steps/s")


if __name__ == "__main__":
    main()

"""Time to score 10, 100 and 1,000 candidates on a 500-step buffer, for each registered scorer.

Candidates are freshly initialised SB3 policies with the library's layout (separate 96-96 tanh actor and
critic); the buffer is 500 steps of the first one on the nominal plant. The time includes stacking the
candidates' weights (what a ranking pays). Prints the median of --repeats runs; asserts nothing.

    .venv/bin/python benchmarks/bench_scoring.py [--sizes 10,100,1000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from service.reuse.buffer import collect_buffer
from service.reuse.scorers import SCORERS, Candidate, get_scorer
from service.rl.training import PPO_CONFIG, make_ppo
from service.rl.vecenv import FuelTanksVecEnv


def _policies(n: int, template: ActorCriticPolicy) -> list[ActorCriticPolicy]:
    policies = []
    for i in range(n):
        torch.manual_seed(i)
        policies.append(
            ActorCriticPolicy(
                template.observation_space,
                template.action_space,
                lambda _: 1e-3,
                net_arch=dict(PPO_CONFIG["net_arch"]),
                activation_fn=nn.Tanh,
            )
        )
    return policies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10,100,1000")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--buffer-steps", type=int, default=500)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = [int(s) for s in args.sizes.split(",")]
    model = make_ppo(FuelTanksVecEnv(1, seed=0), seed=0)
    buffer = collect_buffer(model, None, steps=args.buffer_steps, seed=0)
    pool = _policies(max(sizes), model.policy)
    print(f"buffer {len(buffer)} steps; torch threads 1; load average {os.getloadavg()[0]:.2f} (2 cores)")
    print(f"{'scorer':<14}{'candidates':>12}{'median s':>12}{'min s':>10}")
    for name in sorted(SCORERS):
        scorer = get_scorer(name)
        for size in sizes:
            candidates = [Candidate(i, p, f"c{i}") for i, p in enumerate(pool[:size])]
            times = []
            for _ in range(args.repeats):
                started = time.perf_counter()
                scorer.score(candidates, buffer)
                times.append(time.perf_counter() - started)
            print(f"{name:<14}{size:>12}{statistics.median(times):>12.4f}{min(times):>10.4f}")


if __name__ == "__main__":
    main()

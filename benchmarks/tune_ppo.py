"""The documented, reproducible tuning sweep of the PPO settings SB3 leaves open, on the nominal plant.

A grid over learning rate, rollout layout (n_envs x n_steps = 500), minibatch size, reward scale and
entropy coefficient, the valves' initial open probability ("none" = SB3's 1/2) and the checkpoint
selection interval (0 = keep the final weights); everything else is PPO_CONFIG. Each cell trains from
scratch for each seed and is scored by the deterministic mean return over the shared seeded evaluation
episodes, beside the all-valves-closed and random-valves references on the same episodes. Prints one
line per cell (the median over seeds, and each seed); asserts nothing.

    .venv/bin/python benchmarks/tune_ppo.py --steps 40000 --seeds 0,1 \
        --lr 3e-4,1e-3,3e-3 --n-envs 1,10 --batch 100 --reward-scale 1,0.01 --ent 0.01 \
        --open-prob none,0.08 --select-every 0,5000
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import time

import torch

from service.reuse.rules import make_rule
from service.rl.training import evaluate, train_policy


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v]


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--lr", default="3e-4,1e-3,3e-3")
    parser.add_argument("--n-envs", default="1,10")
    parser.add_argument("--batch", default="100")
    parser.add_argument("--reward-scale", default="1,0.01")
    parser.add_argument("--ent", default="0.01")
    parser.add_argument("--open-prob", default="0.08", help="initial open probability; 'none' = 1/2")
    parser.add_argument("--select-every", default="5000", help="checkpoint selection interval; 0 = off")
    parser.add_argument("--fault", default=None, help="tune on a fault instead of the nominal plant")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(1)
    seeds = _ints(args.seeds)
    closed = evaluate(make_rule("closed"), args.fault, episodes=args.episodes)["mean_return"]
    random = evaluate(make_rule("random"), args.fault, episodes=args.episodes)["mean_return"]
    print(f"load average {os.getloadavg()[0]:.2f}; fault {args.fault or 'nominal'}; {args.steps} steps; "
          f"references on the same episodes: closed {closed:.1f}, random {random:.1f}")
    print(f"{'lr':>8}{'n_envs':>8}{'batch':>7}{'scale':>7}{'ent':>7}{'p_open':>7}{'select':>7}"
          f"{'median':>9}  per seed; wall")
    open_probs = [None if v == "none" else float(v) for v in args.open_prob.split(",") if v]
    grid = itertools.product(_floats(args.lr), _ints(args.n_envs), _ints(args.batch),
                             _floats(args.reward_scale), _floats(args.ent), open_probs,
                             _ints(args.select_every))
    for lr, n_envs, batch, scale, ent, open_prob, select in grid:
        config = {"learning_rate": lr, "n_envs": n_envs, "batch_size": batch, "reward_scale": scale,
                  "ent_coef": ent, "initial_open_probability": open_prob, "select_every": select}
        started = time.perf_counter()
        returns = []
        for seed in seeds:
            _, summary = train_policy(args.fault, args.steps, seed, config=config,
                                      evaluate_episodes=args.episodes)
            returns.append(summary["evaluation"]["mean_return"])
        print(f"{lr:>8.0e}{n_envs:>8}{batch:>7}{scale:>7}{ent:>7}{open_prob or 0.5:>7}{select:>7}"
              f"{statistics.median(returns):>9.1f}  "
              f"{' '.join(f'{r:.1f}' for r in returns)}; {time.perf_counter() - started:.0f} s", flush=True)


if __name__ == "__main__":
    main()

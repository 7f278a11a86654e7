"""MPC planned a step ahead in the planner process against MPC planned inline (service.control.mpc_planner).

One plant with a fault (``--fault``, default the composite leak + stuck valve below) is flown by MPC
planning with a twin whose magnitudes are the true ones times ``1 + error`` (``--errors``: 0 is a perfect
twin; identification at noise 0 is within about 1 %), at sensor noise 0 and 2 mm, for ``--steps`` steps
(episodes of 300), the plant's measurements arriving at ``--rate`` steps/s (0: flat out, each step as
soon as the last is answered). Per condition it prints: the time per MPC step on the serving side with
the planner (p50, p99, waits included) and inline (the same steps planned in this process), the serving
thread's CPU per step (what the other plants' steps wait for, the interpreter lock being held), the
share of steps answered from a plan made ahead (hits), the share of hits whose valves differ from an
inline plan of the measured levels, and the mean episode return with the planner and inline.

    nice -n 0 .venv/bin/python benchmarks/bench_mpc_planner.py --steps 1500
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from service.control.mpc_planner import MPCPlanner, PlannedMPC  # noqa: E402
from service.reuse.rules import ModelPredictive  # noqa: E402
from simulator.faults import parse_fault  # noqa: E402
from simulator.vector import PlantBatch  # noqa: E402

FAULT = "leak[2]@0.004+valve_stuck[4]@0.5"


def scaled(fault: str, factor: float) -> object:
    """``fault`` with each magnitude times ``factor`` (a twin identified with that relative error)."""
    parsed = parse_fault(fault)
    components = [{"kind": c.kind, "tanks": list(c.tanks), "magnitude": c.magnitude * factor}
                  for c in parsed.components]
    return {"components": components}


def run(planner: MPCPlanner | None, fault: str, error: float, noise: float, steps: int,
        seed: int, rate: float) -> dict[str, object]:
    twin = scaled(fault, 1.0 + error)
    flight = PlannedMPC(ModelPredictive(twin), planner, wait_s=1.0)
    inline = ModelPredictive(twin)
    plant = PlantBatch(1, faults=fault, sensor_noise=noise)
    plant.seed(0, seed)
    plant.reset_rows([0])
    observed = plant.measured.copy()
    times, cpu, returns, episode, differ, hits = [], [], [], 0.0, 0, 0
    began = time.perf_counter()
    for step in range(steps):
        delay = began + step / rate - time.perf_counter() if rate > 0 else 0.0
        if delay > 0:
            time.sleep(delay)  # the plant's next measurement arrives
        before = flight.counts["hit"]
        started, started_cpu = time.perf_counter(), time.thread_time()
        valves = flight.act(observed[0])
        times.append(time.perf_counter() - started)
        cpu.append(time.thread_time() - started_cpu)
        if flight.counts["hit"] > before:
            hits += 1
            differ += int(not np.array_equal(valves, inline.act(observed).reshape(-1)))
        result = plant.step(valves.reshape(1, -1))
        episode += float(result["reward"][0])
        if len(result["done_rows"]):
            returns.append(episode)
            episode = 0.0
        observed = result["obs"]
    flight.close()
    return {"times": np.asarray(times) * 1e3, "cpu": np.asarray(cpu) * 1e3, "counts": dict(flight.counts),
            "differ": differ, "hits": hits, "returns": returns}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--fault", default=FAULT)
    parser.add_argument("--errors", default="0,0.01", help="relative magnitude errors of the twin")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rate", type=float, default=50.0, help="the plant's steps per second (0: flat out)")
    args = parser.parse_args()
    planner = MPCPlanner(name="ftc-mpc-planner-bench")
    if not planner.wait_ready(120.0):
        raise SystemExit("the planner process did not start")
    print(f"fault {args.fault}, {args.steps} steps per condition at {args.rate:.0f} steps/s; load "
          + "/".join(f"{v:.2f}" for v in os.getloadavg()))
    try:
        for error in (float(e) for e in args.errors.split(",")):
            for noise in (0.0, 0.002):
                planned = run(planner, args.fault, error, noise, args.steps, args.seed, args.rate)
                inline = run(None, args.fault, error, noise, args.steps, args.seed, args.rate)
                counts = planned["counts"]
                n = sum(counts.values())
                t, u = planned["times"], inline["times"]
                print(
                    f"twin error {error:+.0%}, noise {noise * 1e3:.0f} mm: serving side per MPC step "
                    f"planner p50 {np.percentile(t, 50):.3f} / p99 {np.percentile(t, 99):.3f} ms, inline "
                    f"p50 {np.percentile(u, 50):.3f} / p99 {np.percentile(u, 99):.3f} ms; serving thread's "
                    f"CPU per step planner {np.mean(planned['cpu']):.3f} ms, inline "
                    f"{np.mean(inline['cpu']):.3f} ms; hits "
                    f"{counts['hit'] / n:.1%}, misses {counts['miss'] / n:.1%}, inline {counts['inline']}; "
                    f"hits whose valves differ from an inline plan {planned['differ']} of {planned['hits']}; "
                    f"mean episode return planner {np.mean(planned['returns']):.2f}, inline "
                    f"{np.mean(inline['returns']):.2f} ({len(planned['returns'])} episodes)")
    finally:
        planner.stop()


if __name__ == "__main__":
    main()

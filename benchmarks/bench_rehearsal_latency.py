"""Control-step latency while a rehearsal runs, and of MPC-flown steps (issue 13's service targets).

A real ``ftc serve`` (``FTC_ADAPTATION=twin``) on loopback, a library holding a nominal policy. Each of
``--pairs`` pairs uses a new plant, the *flyer*, fed by a real simulated plant (``FuelTanksEnv``, fault
``--fault``) from a separate process at ``--rate`` steps/s over its WebSocket, and a nominal *probe*
plant, flown by the library policy, that this process steps over its own stream one step at a time:

1. **idle:** ``--steps`` probe steps while the flyer flies nominal (the same feed, no adaptation);
2. the feeder injects the fault and posts the fault event with its diagnosis; the controller buffers,
   identifies, ranks and starts the rehearsal (a process of its own, ``FTC_REHEARSAL_WALL_S`` =
   ``--rehearsal-wall``); once the flyer's adaptation says ``rehearsing``,
3. **rehearsing:** ``--steps`` probe steps again; the pair counts only if the adaptation still says
   ``rehearsing`` when they end.

Printed per pair: the probe's p50 / p99 idle and rehearsing and their p99 ratio; then the median ratio
over pairs with its spread (min, max) against the target (p99 during rehearsal <= 2x idle, median of at
least 5 pairs); then every flyer step's latency by what answered it (the reply's ``flying``: the policy,
``mpc`` or ``closed``; target for MPC-flown steps: p99 <= 5 ms), and what the gate chose.
The probe is policy-flown throughout. While the flyer rehearses, the ranking's best controller flies it
(MPC when it ranks first, unless ``--no-mpc`` sets ``FTC_MAX_MPC_PLANTS=0``): that compute is part of what
the probe sees. MPC plans in the planner process, a step ahead (service.control.mpc_planner), unless
``--mpc-inline`` sets ``FTC_MPC_PLANNER=false`` (each MPC step planned in the serving process, as
before). ``--helper-cpus`` sets ``FTC_HELPER_CPUS`` (``any``: the helper processes run wherever the kernel
puts them, as before it existed). ``--background idle`` sets ``FTC_BACKGROUND_SCHEDULING`` (the learner
and the rehearsals under ``SCHED_IDLE``). ``--settle S`` waits S seconds after the rehearsal starts before the
rehearsing phase's probe steps. Lines end with the load averages; figures compare only on a quiet
machine.

    nice -n 10 .venv/bin/python benchmarks/bench_rehearsal_latency.py --pairs 5
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root: tests.api.server
from tests.api.server import API_KEY_HEADER, LiveServer, nominal_artifact, seed_library  # noqa: E402

LEVELS = [0.95, 0.9, 0.85, 0.85, 0.9, 0.95]


def load() -> str:
    return "load " + "/".join(f"{value:.2f}" for value in os.getloadavg())


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1e3, q))


def clip(levels: Any) -> list[float]:
    """Levels as the step message takes them (within [0, 1])."""
    return [min(max(float(x), 0.0), 1.0) for x in levels]


def fly(base_url: str, api_key: str, plant_id: str, fault: str, rate_hz: float, fault_at: int,
        stop: Any, out: str) -> None:
    """The flyer's simulated plant (a separate process): step it against the controller at ``rate_hz``,
    inject ``fault`` at step ``fault_at`` and post its fault event; write each step's latency and the
    reply's ``flying`` and ``mode`` to ``out`` (JSON) when ``stop`` is set."""
    from simulator.env import FuelTanksEnv
    from simulator.faults import parse_fault

    env = FuelTanksEnv()
    levels, _ = env.reset(seed=1)
    ws_url = base_url.replace("http://", "ws://") + f"/v1/plants/{plant_id}/stream"
    rows: list[tuple[float, str, str]] = []
    seq, episode, supplied, step = 1, 0, 0.0, 0
    began = time.monotonic()
    with connect(ws_url, additional_headers={API_KEY_HEADER: api_key}) as websocket, \
            httpx.Client(base_url=base_url, headers={API_KEY_HEADER: api_key}, timeout=30) as client:
        while not stop.is_set():
            delay = began + step / rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            message = {"seq": seq, "episode": episode, "levels": clip(levels),
                       "supplied": max(float(supplied), 0.0), "terminated": False, "truncated": False}
            sent = time.perf_counter()
            websocket.send(json.dumps(message))
            reply = json.loads(websocket.recv())
            rows.append((time.perf_counter() - sent, reply.get("flying", "?"), reply.get("mode", "?")))
            seq += 1
            if step == fault_at:
                parsed = parse_fault(fault)
                env.inject_fault(parsed)
                client.post(f"/v1/plants/{plant_id}/faults", json={
                    "event_id": f"bench-{plant_id}",
                    "diagnosis": [c.to_dict() for c in parsed.components]}).raise_for_status()
            levels, _, terminated, truncated, info = env.step(np.asarray(reply["valves"], dtype=float))
            supplied = info["supplied"]
            step += 1
            if terminated or truncated:
                websocket.send(json.dumps({**message, "seq": seq, "levels": clip(levels),
                                           "supplied": float(supplied), "terminated": bool(terminated),
                                           "truncated": bool(truncated)}))
                websocket.recv()
                seq += 1
                episode += 1
                levels, _ = env.reset(options={"fault": env.fault})
                supplied = 0.0
    Path(out).write_text(json.dumps(rows))


def probe_run(websocket: Any, steps: int, seq: int) -> tuple[list[float], int]:
    """``steps`` probe steps, one at a time; their latencies (s) and the next seq."""
    latencies = []
    for _ in range(steps):
        levels = [round(0.5 + 0.4 * np.sin(seq * 0.01 + tank), 6) for tank in range(6)]
        message = {"seq": seq, "episode": 0, "levels": levels, "supplied": 0.02, "terminated": False,
                   "truncated": False}
        sent = time.perf_counter()
        websocket.send(json.dumps(message))
        reply = json.loads(websocket.recv())
        latencies.append(time.perf_counter() - sent)
        if reply.get("flying", "policy") != "policy":
            raise RuntimeError(f"the probe plant is not policy-flown: {reply}")
        seq += 1
    return latencies, seq


def adaptation_of(client: httpx.Client, plant_id: str) -> dict[str, Any] | None:
    """The plant's latest adaptation record (None before its fault event is stored)."""
    response = client.get("/v1/adaptations", params={"plant_id": plant_id})
    response.raise_for_status()
    items = response.json()["adaptations"]
    return items[-1] if items else None


def wait_for(client: httpx.Client, plant_id: str, statuses: set[str], timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        record = adaptation_of(client, plant_id)
        if record is not None and record["status"] in statuses:
            return record
        time.sleep(0.2)
    raise RuntimeError(f"plant {plant_id} did not reach {sorted(statuses)} within {timeout_s:.0f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1000, help="probe steps per phase")
    parser.add_argument("--rate", type=float, default=50.0, help="the flyer's steps per second")
    parser.add_argument("--fault", default="leaks-1")
    parser.add_argument("--rehearsal-wall", type=float, default=40.0, help="FTC_REHEARSAL_WALL_S")
    parser.add_argument("--no-mpc", action="store_true", help="FTC_MAX_MPC_PLANTS=0: no plant flies MPC")
    parser.add_argument("--mpc-inline", action="store_true",
                        help="FTC_MPC_PLANNER=false: MPC plans each step inline in the serving process")
    parser.add_argument("--helper-cpus", default=None,
                        help="FTC_HELPER_CPUS: auto (the default), any or a CPU list")
    parser.add_argument("--background", choices=("batch", "idle"), default=None,
                        help="FTC_BACKGROUND_SCHEDULING: the learner's and the rehearsals' scheduling class")
    parser.add_argument("--settle", type=float, default=0.0,
                        help="seconds between the flyer's rehearsal starting and the probe steps")
    parser.add_argument("--database-url", default=None)
    args = parser.parse_args()

    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="ftc-bench-rehearsal-") as workdir:
        database_url = args.database_url or f"sqlite:///{Path(workdir) / 'library.db'}"
        seed_library(database_url, nominal_artifact())
        overrides = {"FTC_ADAPTATION": "twin", "FTC_BUFFER_STEPS": "500", "FTC_FINETUNE_STEPS": "2000",
                     "FTC_REHEARSAL_STEPS": "100000000", "FTC_REHEARSAL_WALL_S": str(args.rehearsal_wall),
                     "FTC_LIVE_EXPLORATION": "false"}
        if args.no_mpc:
            overrides["FTC_MAX_MPC_PLANTS"] = "0"
        if args.mpc_inline:
            overrides["FTC_MPC_PLANNER"] = "false"
        if args.helper_cpus is not None:
            overrides["FTC_HELPER_CPUS"] = args.helper_cpus
        if args.background is not None:
            overrides["FTC_BACKGROUND_SCHEDULING"] = args.background
        server = LiveServer(database_url=database_url, data_dir=Path(workdir) / "data",
                            env_overrides=overrides)
        server.start()
        ratios: list[float] = []
        flyer_rows: list[tuple[float, str, str]] = []
        choices: list[str] = []
        planning: dict[str, int] = {}
        try:
            print(f"controller at {server.base_url} (twin adaptation, rehearsal wall "
                  f"{args.rehearsal_wall:.0f} s, MPC {'off' if args.no_mpc else 'allowed'}, helper CPUs "
                  f"{args.helper_cpus or 'auto'}, background helpers {args.background or 'batch'}); flyer at "
                  f"{args.rate:.0f} steps/s, fault "
                  f"{args.fault}; {args.steps} probe steps per phase")
            headers = {API_KEY_HEADER: server.api_key or ""}
            with httpx.Client(base_url=server.base_url, headers=headers, timeout=60) as client, \
                    connect(f"{server.ws_url}/v1/plants/probe/stream", additional_headers=headers) as probe:
                seq = 1
                _, seq = probe_run(probe, 200, seq)  # warm-up
                for pair in range(args.pairs):
                    flyer = f"flyer-{pair}"
                    stop = ctx.Event()
                    out = str(Path(workdir) / f"{flyer}.json")
                    fault_at = int(args.rate * (2 + args.steps / 400))  # after the idle phase, roughly
                    feeder = ctx.Process(target=fly, args=(server.base_url, server.api_key, flyer, args.fault,
                                                           args.rate, fault_at, stop, out), daemon=True)
                    feeder.start()
                    time.sleep(2.0)
                    idle, seq = probe_run(probe, args.steps, seq)
                    wait_for(client, flyer, {"rehearsing"}, 300)
                    time.sleep(args.settle)
                    busy, seq = probe_run(probe, args.steps, seq)
                    still = adaptation_of(client, flyer)
                    counted = still is not None and still["status"] == "rehearsing"
                    record = wait_for(client, flyer, {"adapting", "completed", "failed"},
                                      args.rehearsal_wall + 120)
                    time.sleep(2.0)  # a few steps of what the gate chose
                    counts = client.get(f"/v1/plants/{flyer}").json().get("mpc_planning") or {}
                    for how, count in counts.items():
                        planning[how] = planning.get(how, 0) + int(count)
                    stop.set()
                    feeder.join(60)
                    flyer_rows += [tuple(row) for row in json.loads(Path(out).read_text())]
                    choices.append(str(((record.get("progress") or {}).get("gate") or {}).get("choice")))
                    ratio = percentile(busy, 99) / percentile(idle, 99)
                    if counted:
                        ratios.append(ratio)
                    print(f"pair {pair}: probe p50/p99 idle {percentile(idle, 50):.3f}/"
                          f"{percentile(idle, 99):.3f} ms, rehearsing {percentile(busy, 50):.3f}/"
                          f"{percentile(busy, 99):.3f} ms, p99 ratio "
                          f"{ratio:.2f}x{'' if counted else ' (not counted: the rehearsal ended first)'}; "
                          f"the gate chose {choices[-1]}; {load()}")
            if ratios:
                print(f"p99 rehearsing / idle, policy-flown probe steps: median "
                      f"{statistics.median(ratios):.2f}x (min {min(ratios):.2f}x, max {max(ratios):.2f}x) "
                      f"over "
                      f"{len(ratios)} pairs; target <= 2x")
            by_flier: dict[str, list[float]] = {}
            for latency, flying, _ in flyer_rows:
                by_flier.setdefault(flying, []).append(latency)
            for flying, values in sorted(by_flier.items()):
                print(f"flyer steps flown by {flying}: {len(values)} steps, p50 "
                      f"{percentile(values, 50):.3f} ms, p99 {percentile(values, 99):.3f} ms, "
                      f"max {max(values) * 1e3:.3f} ms"
                      f"{'; target p99 <= 5 ms' if flying == 'mpc' else ''}")
            if planning:
                print("MPC-flown flyer steps after the gate, how they were planned: "
                      + ", ".join(f"{how} {count}" for how, count in sorted(planning.items()))
                      + " (hit: planned a step ahead in the planner process; miss: planned there for the"
                      " measured levels; inline: in the serving process)")
        finally:
            server.stop()


if __name__ == "__main__":
    main()

"""Control-loop performance of the controller service, over a real ``ftc serve`` on loopback.

Prints (median over ``--repeats`` runs of ``--steps`` steps each):

* HTTP step latency p50 / p99 (one keep-alive httpx connection, one plant),
* WebSocket step latency p50 / p99 and steps/s on one stream (request -> answer, one at a time),
* both again while another plant, in nominal mode, is fed as fast as it answers from a separate process
  (what the feed alone costs: event loop and CPU), then while PPO updates run (that plant is now adapting,
  fed the same way; the updates run in the controller's learner process; the measurement starts after the
  first update; the number of updates during the window and the p99 ratios to both earlier phases are
  printed),
* 50 plants at 10 Hz for ``--duration`` seconds over HTTP: steps, errors, latency p50 / p99 / max,
* with ``--viewers N`` (issue 14), paired runs with and without N dashboards open: a plant steps as fast
  as it answers over one stream while N push clients (one separate process) watch that plant's view of
  ``/v1/dashboard/live``; ``--viewer-pairs`` pairs, the order alternating within each pair; per pair the
  WebSocket step p99 with and without viewers, then the median of the ratios with its spread (min, max)
  and the frames each viewer got per second. ``--viewers-only`` runs this part alone.

Targets (issue 5): HTTP p50 <= 1.5 ms, p99 <= 5 ms; WebSocket >= 2,000 steps/s; p99 during an update
<= 2x idle. This script asserts nothing. Each line ends with the machine's load averages (1, 5, 15 min):
the figures are only comparable on a quiet machine. The WebSocket lines also give the CPU time the server
process spent per step it answered (user + system; all plants' steps, the feeder's included), which depends
less on the client and on other load than the rate.

Usage: ``python benchmarks/bench_control_loop.py [--duration 60] [--steps 2000] [--repeats 3]``
``[--viewers 5 --viewer-pairs 5 [--viewers-only]]``
(``--database-url`` to run against PostgreSQL; default is a fresh SQLite file).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing
import os
import re
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import WebSocketException
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root: tests.api.server
from tests.api.server import API_KEY_HEADER, LiveServer, nominal_artifact, seed_library  # noqa: E402

LEVELS = [0.95, 0.9, 0.85, 0.85, 0.9, 0.95]


def message(seq: int, levels: list[float] | None = None) -> dict[str, Any]:
    return {
        "seq": seq,
        "episode": 0,
        "levels": levels or LEVELS,
        "supplied": 0.02,
        "terminated": False,
        "truncated": False,
    }


def wobble(seq: int) -> list[float]:
    """Levels that change from step to step (so no answer comes from a cache)."""
    return [round(0.5 + 0.4 * np.sin(seq * 0.01 + tank), 6) for tank in range(6)]


def load() -> str:
    """The load averages over 1, 5 and 15 minutes, for the end of a line of figures."""
    return "load " + "/".join(f"{value:.2f}" for value in os.getloadavg())


def cpu_seconds(pid: int) -> float:
    """User + system CPU time a process has used (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentiles(latencies_s: list[float]) -> tuple[float, float]:
    values = np.asarray(latencies_s) * 1e3
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def http_run(server: LiveServer, plant_id: str, steps: int, first_seq: int) -> list[float]:
    latencies: list[float] = []
    with httpx.Client(base_url=server.base_url, headers=server.headers) as client:
        url = f"/v1/plants/{plant_id}/step"
        client.post(url, json=message(first_seq)).raise_for_status()  # connect + warm up
        for seq in range(first_seq + 1, first_seq + 1 + steps):
            start = time.perf_counter()
            response = client.post(url, json=message(seq, wobble(seq)))
            latencies.append(time.perf_counter() - start)
            response.raise_for_status()
    return latencies


def ws_run(server: LiveServer, plant_id: str, steps: int, first_seq: int) -> tuple[list[float], float]:
    """Sequential steps over one stream (asyncio client: the sync client's reader thread adds latency)."""

    async def run() -> tuple[list[float], float]:
        latencies: list[float] = []
        url = f"{server.ws_url}/v1/plants/{plant_id}/stream"
        async with ws_connect(url, additional_headers=server.headers) as websocket:
            await websocket.send(json.dumps(message(first_seq)))
            await websocket.recv()
            began = time.perf_counter()
            for seq in range(first_seq + 1, first_seq + 1 + steps):
                start = time.perf_counter()
                await websocket.send(json.dumps(message(seq, wobble(seq))))
                answer = await websocket.recv()
                latencies.append(time.perf_counter() - start)
                if '"valves"' not in str(answer):
                    raise RuntimeError(answer)
            return latencies, steps / (time.perf_counter() - began)

    return asyncio.run(run())


def measure(
    server: LiveServer, label: str, steps: int, repeats: int, plant_prefix: str
) -> dict[str, float]:
    """Latency runs over HTTP and the WebSocket; prints the medians over ``repeats`` and returns them."""
    assert server.process is not None
    http_p50, http_p99, ws_p50, ws_p99, ws_rate, ws_cpu = [], [], [], [], [], []
    for repeat in range(repeats):
        seq0 = repeat * (steps + 10)
        p50, p99 = percentiles(http_run(server, f"{plant_prefix}-http", steps, seq0))
        http_p50.append(p50)
        http_p99.append(p99)
        cpu_before, served_before = cpu_seconds(server.process.pid), steps_served(server)
        latencies, rate = ws_run(server, f"{plant_prefix}-ws", steps, seq0)
        cpu = cpu_seconds(server.process.pid) - cpu_before
        ws_cpu.append(cpu / max(1.0, steps_served(server) - served_before) * 1e6)
        p50, p99 = percentiles(latencies)
        ws_p50.append(p50)
        ws_p99.append(p99)
        ws_rate.append(rate)
    med = statistics.median
    figures = {
        "http_p50": med(http_p50), "http_p99": med(http_p99),
        "ws_p50": med(ws_p50), "ws_p99": med(ws_p99), "ws_rate": med(ws_rate), "ws_cpu_us": med(ws_cpu),
    }
    print(
        f"[{label}] HTTP step latency  p50 {figures['http_p50']:6.3f} ms  p99 {figures['http_p99']:6.3f} ms"
        f"  ({load()})"
    )
    print(
        f"[{label}] WS   step latency  p50 {figures['ws_p50']:6.3f} ms  p99 {figures['ws_p99']:6.3f} ms  "
        f"rate {figures['ws_rate']:8.0f} steps/s (one stream), "
        f"server CPU {figures['ws_cpu_us']:.0f} us/step served  ({load()})"
    )
    return figures


def counter(server: LiveServer, name: str) -> float:
    """A counter of the server's /metrics (0 when absent)."""
    text = httpx.get(server.base_url + "/metrics").text
    match = re.search(rf"^{name} (\S+)$", text, re.MULTILINE)
    return float(match.group(1)) if match else 0.0


def ppo_updates(server: LiveServer) -> float:
    return counter(server, "ftc_ppo_updates_total")


def steps_served(server: LiveServer) -> float:
    """Steps the server answered, all plants together (the adapting plant's feeder included)."""
    return counter(server, "ftc_steps_total")


def feed_adapting_plant(
    base_url: str, api_key: str, plant_id: str, stop_after_s: float, rate_hz: float = 0.0
) -> None:
    """Keep a plant stepping (as fast as it answers, or at ``rate_hz``): an adapting one runs PPO updates."""
    ws_url = base_url.replace("http://", "ws://") + f"/v1/plants/{plant_id}/stream"
    began = time.monotonic()
    deadline = began + stop_after_s
    seq = 1_000_000
    with connect(ws_url, additional_headers={API_KEY_HEADER: api_key}) as websocket:
        while time.monotonic() < deadline:
            if rate_hz > 0:
                delay = began + (seq - 1_000_000) / rate_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            websocket.send(json.dumps(message(seq, wobble(seq))))
            websocket.recv()
            seq += 1


@contextlib.contextmanager
def feeding(server: LiveServer, plant_id: str, rate_hz: float) -> Iterator[None]:
    """A separate process keeps ``plant_id`` stepping over its own stream while the block runs."""
    feeder = multiprocessing.get_context("spawn").Process(
        target=feed_adapting_plant,
        args=(server.base_url, server.api_key, plant_id, 3600.0, rate_hz),
        daemon=True,
    )
    feeder.start()
    try:
        yield
    finally:
        feeder.terminate()
        feeder.join()


def start_adaptation(server: LiveServer, plant_id: str) -> None:
    with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=60) as client:
        client.post(f"/v1/plants/{plant_id}/step", json=message(0)).raise_for_status()
        diagnosis = {"kind": "leak", "tanks": [1], "magnitude": 0.02}
        client.post(
            f"/v1/plants/{plant_id}/faults", json={"event_id": f"bench-{plant_id}", "diagnosis": diagnosis}
        ).raise_for_status()
        seq = 1
        deadline = time.monotonic() + 120
        while client.get(f"/v1/plants/{plant_id}").json()["mode"] != "adapting":
            if time.monotonic() > deadline:
                raise RuntimeError("the benchmark plant did not reach ADAPTING within 120 s")
            for _ in range(50):
                client.post(f"/v1/plants/{plant_id}/step", json=message(seq, wobble(seq))).raise_for_status()
                seq += 1


async def fleet(server: LiveServer, plants: int, rate_hz: float, duration_s: float, transport: str) -> None:
    """``plants`` plants each stepping at ``rate_hz`` for ``duration_s`` s, over HTTP or one stream each."""
    latencies: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=plants, max_keepalive_connections=plants)
    async with httpx.AsyncClient(
        base_url=server.base_url, headers=server.headers, limits=limits, timeout=5
    ) as client:

        async def plant(index: int) -> None:
            nonlocal errors
            name = f"fleet-{transport}-{index}"
            websocket = None
            if transport == "ws":
                url = f"{server.ws_url}/v1/plants/{name}/stream"
                websocket = await ws_connect(url, additional_headers=server.headers)
            period = 1.0 / rate_hz
            began = time.perf_counter() + index * period / plants  # spread the plants over the period
            seq = 0
            while True:
                tick = began + seq * period
                now = time.perf_counter()
                if tick - began > duration_s:
                    break
                if tick > now:
                    await asyncio.sleep(tick - now)
                start = time.perf_counter()
                body = message(seq, wobble(seq))
                try:
                    if websocket is not None:
                        await websocket.send(json.dumps(body))
                        if '"valves"' not in str(await websocket.recv()):
                            errors += 1
                    else:
                        response = await client.post(f"/v1/plants/{name}/step", json=body)
                        if response.status_code != 200:
                            errors += 1
                except (httpx.HTTPError, OSError, WebSocketException):
                    errors += 1
                latencies.append(time.perf_counter() - start)
                seq += 1
            if websocket is not None:
                await websocket.close()

        assert server.process is not None
        server_cpu, client_cpu = cpu_seconds(server.process.pid), time.process_time()
        began = time.perf_counter()
        await asyncio.gather(*(plant(index) for index in range(plants)))
        elapsed = time.perf_counter() - began
        server_cpu = cpu_seconds(server.process.pid) - server_cpu
        client_cpu = time.process_time() - client_cpu
    values = np.asarray(latencies) * 1e3
    print(
        f"[fleet, {transport}] {plants} plants at {rate_hz:g} Hz for {duration_s:g} s: "
        f"{len(latencies)} steps "
        f"({len(latencies) / elapsed:.0f}/s, target {plants * rate_hz:.0f}/s), {errors} errors, "
        f"latency p50 {np.percentile(values, 50):.3f} ms p99 {np.percentile(values, 99):.3f} ms "
        f"max {values.max():.3f} ms; CPU: server {server_cpu / elapsed:.0%} of a core, "
        f"client {client_cpu / elapsed:.0%}  ({load()})"
    )


def watch_plant(
    base_url: str, api_key: str, plant_id: str, viewers: int, ready: Any, stop: Any, counts: Any
) -> None:
    """``viewers`` dashboards on one plant's view (one process, one asyncio loop); reports frames each."""

    async def viewer(client: httpx.AsyncClient, frames: list[int], index: int) -> None:
        ticket = (await client.post("/v1/dashboard/tickets")).json()["ticket"]
        url = base_url.replace("http://", "ws://") + f"/v1/dashboard/live?ticket={ticket}"
        async with ws_connect(url) as websocket:
            await websocket.send(json.dumps({"view": "plant", "plant_id": plant_id}))
            await websocket.recv()
            frames[index] = 0
            while not stop.is_set():
                try:
                    await asyncio.wait_for(websocket.recv(), timeout=0.2)
                except TimeoutError:
                    continue
                frames[index] += 1

    async def run() -> None:
        frames = [-1] * viewers
        async with httpx.AsyncClient(base_url=base_url, headers={API_KEY_HEADER: api_key}) as client:
            tasks = [asyncio.create_task(viewer(client, frames, i)) for i in range(viewers)]
            while min(frames) < 0:
                await asyncio.sleep(0.05)
            began = time.monotonic()
            ready.set()
            await asyncio.gather(*tasks)
            counts.put([count / (time.monotonic() - began) for count in frames])

    asyncio.run(run())


@contextlib.contextmanager
def viewing(server: LiveServer, plant_id: str, viewers: int) -> Iterator[list[float]]:
    """``viewers`` dashboards watch ``plant_id`` while the block runs; the list gets their frames/s."""
    context = multiprocessing.get_context("spawn")
    ready, stop, counts = context.Event(), context.Event(), context.Queue()
    process = context.Process(
        target=watch_plant,
        args=(server.base_url, server.api_key, plant_id, viewers, ready, stop, counts),
        daemon=True,
    )
    process.start()
    rates: list[float] = []
    try:
        if not ready.wait(60):
            raise RuntimeError("the dashboard viewers did not connect within 60 s")
        time.sleep(0.3)  # their first frames (the plant's history) are sent
        yield rates
    finally:
        stop.set()
        with contextlib.suppress(Exception):
            rates.extend(counts.get(timeout=30))
        process.join(timeout=30)
        if process.is_alive():
            process.terminate()


def viewer_pairs(server: LiveServer, viewers: int, pairs: int, steps: int) -> None:
    """Paired WebSocket step runs with and without ``viewers`` dashboards on the stepping plant."""
    plant_id = "viewed"
    seq = 0
    ws_run(server, plant_id, 200, seq)  # warm-up
    seq += 300
    assert server.process is not None
    ratios: list[float] = []
    frame_rates: list[float] = []
    cpu: dict[str, list[float]] = {"with": [], "without": []}
    for pair in range(pairs):
        order = ("without", "with") if pair % 2 == 0 else ("with", "without")
        p99: dict[str, float] = {}
        for condition in order:
            with contextlib.ExitStack() as stack:
                if condition == "with":
                    rates = stack.enter_context(viewing(server, plant_id, viewers))
                cpu_before = cpu_seconds(server.process.pid)
                latencies, _ = ws_run(server, plant_id, steps, seq)
                cpu[condition].append((cpu_seconds(server.process.pid) - cpu_before) / steps * 1e6)
            if condition == "with":
                frame_rates.extend(rates)
            seq += steps + 10
            p99[condition] = percentiles(latencies)[1]
        ratios.append(p99["with"] / p99["without"])
        print(
            f"[{viewers} viewers, pair {pair + 1}] WS step p99 without {p99['without']:6.3f} ms, "
            f"with {p99['with']:6.3f} ms, ratio {ratios[-1]:.3f}; server CPU per step without "
            f"{cpu['without'][-1]:.0f} us, with {cpu['with'][-1]:.0f} us  ({load()})"
        )
    time.sleep(0.5)  # the server notices the last viewers leave
    gauge = counter(server, "ftc_dashboard_viewers")
    rates = frame_rates or [float("nan")]
    print(
        f"[{viewers} viewers] p99 with / without: median {statistics.median(ratios):.3f} over {pairs} pairs "
        f"(min {min(ratios):.3f}, max {max(ratios):.3f}); frames per viewer per second: median "
        f"{statistics.median(rates):.1f} (max {max(rates):.1f}); server CPU per step: median without "
        f"{statistics.median(cpu['without']):.0f} us, with {statistics.median(cpu['with']):.0f} us; "
        f"viewers open after: {gauge:.0f}  ({load()})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of the 50-plant run")
    parser.add_argument("--plants", type=int, default=50)
    parser.add_argument("--rate", type=float, default=10.0, help="steps per second per plant")
    parser.add_argument("--steps", type=int, default=2000, help="steps per latency run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--database-url", default=None)
    parser.add_argument("--fleet-transport", choices=("http", "ws", "both"), default="both")
    parser.add_argument(
        "--feed-rate", type=float, default=0.0,
        help="steps/s fed to the adapting plant during the update runs (0: as fast as it answers, which "
        "also loads the event loop; e.g. 1000 isolates the interference of the PPO updates)",
    )
    parser.add_argument(
        "--viewers", type=int, default=0, help="dashboards for the paired viewer runs (0: none)"
    )
    parser.add_argument("--viewer-pairs", type=int, default=5, help="paired runs with and without viewers")
    parser.add_argument("--viewers-only", action="store_true", help="run only the paired viewer runs")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="ftc-bench-") as workdir:
        database_url = args.database_url or f"sqlite:///{Path(workdir) / 'library.db'}"
        seed_library(database_url, nominal_artifact())
        server = LiveServer(
            database_url=database_url,
            data_dir=Path(workdir) / "data",
            # the paper's path: the adapting plant's PPO updates are what the update runs measure
            env_overrides={"FTC_ADAPTATION": "paper", "FTC_BUFFER_STEPS": "64",
                           "FTC_FINETUNE_STEPS": "100000000"},
        )
        server.start()
        try:
            print(f"controller at {server.base_url}, database {database_url.split('@')[-1]}")
            if args.viewers:
                viewer_pairs(server, args.viewers, args.viewer_pairs, args.steps)
            if args.viewers_only:
                return
            idle = measure(server, "idle", args.steps, args.repeats, "idle")
            feed = f"fed at {args.feed_rate:.0f} steps/s" if args.feed_rate else "fed as fast as it answers"

            # The same feed to a nominal plant (no learning): what the feeder alone costs the others.
            with feeding(server, "fed-nominal", args.feed_rate):
                time.sleep(1.0)
                fed = measure(server, "fed plant, no PPO", args.steps, args.repeats, "fed")

            start_adaptation(server, "learner")
            with feeding(server, "learner", args.feed_rate):
                first = ppo_updates(server)
                deadline = time.monotonic() + 180
                while ppo_updates(server) == first and time.monotonic() < deadline:
                    time.sleep(0.5)  # the learner process starts, and the first rollout fills
                before = ppo_updates(server)
                busy = measure(server, "during PPO updates", args.steps, args.repeats, "busy")
                after = ppo_updates(server)
            print(
                f"[during PPO updates] {after - before:.0f} PPO updates ran in the window (plant {feed}); "
                f"p99 during / idle: HTTP {busy['http_p99'] / idle['http_p99']:.2f}x, "
                f"WS {busy['ws_p99'] / idle['ws_p99']:.2f}x; during / fed without PPO: "
                f"HTTP {busy['http_p99'] / fed['http_p99']:.2f}x, WS {busy['ws_p99'] / fed['ws_p99']:.2f}x"
            )

            transports = ("http", "ws") if args.fleet_transport == "both" else (args.fleet_transport,)
            for transport in transports:
                asyncio.run(fleet(server, args.plants, args.rate, args.duration, transport))
        finally:
            server.stop()


if __name__ == "__main__":
    main()

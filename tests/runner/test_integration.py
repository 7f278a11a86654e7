"""The simulator process (``ftc simulate``, a real subprocess) against a real controller (``ftc serve``).

The library is tiny and built quickly: untrained PPO policies for the nominal plant and two faults, so
the controller has candidates to rank; what is tested is the plumbing a user relies on -- the scenario's
fault reaches the plant, its diagnosis reaches the controller, the controller buffers, ranks, adapts and
consolidates, the telemetry and the figure are written, and a controller restart does not end the run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from simulator.telemetry import read_telemetry
from tests.api.server import LiveServer

pytestmark = pytest.mark.slow

KEY = "runner-integration-key"
LIBRARY_FAULTS = ("nominal", "leaks-2", "pumps-1")


def build_library(database_url: str) -> dict[str, int]:
    """Schema at head plus one untrained policy per fault of LIBRARY_FAULTS; returns their ids."""
    import torch

    from library_store.migrate import upgrade
    from library_store.store import LibraryStore
    from service.rl.training import make_ppo
    from simulator.env import FuelTanksEnv

    torch.set_num_threads(1)
    upgrade(database_url)
    ids = {}
    with LibraryStore.open(database_url) as store:
        for seed, name in enumerate(LIBRARY_FAULTS):
            model = make_ppo(FuelTanksEnv(), seed=seed, n_steps=100)
            ids[name] = store.add_policy(model, name=name, fault=name, training={"note": "untrained"}).id
    return ids


@pytest.fixture(scope="module")
def controller(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    root = tmp_path_factory.mktemp("controller")
    database_url = f"sqlite:///{root / 'library.db'}"
    build_library(database_url)
    server = LiveServer(
        database_url=database_url,
        data_dir=root / "data",
        api_key=KEY,
        env_overrides={"FTC_BUFFER_STEPS": "100", "FTC_FINETUNE_STEPS": "1000", "FTC_LOG_LEVEL": "WARNING",
                       "FTC_ADAPTATION": "paper"},
    )
    server.start()
    yield server
    server.stop()


def simulate(controller: LiveServer, *args: str, **popen: object) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FTC_")}
    env.update(FTC_API_KEY=KEY, OMP_NUM_THREADS="1")
    command = [sys.executable, "-m", "service.cli", "simulate", "--controller", controller.base_url, *args]
    return subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen
    )


def test_scenario_fault_diagnosis_and_adaptation_happen(controller: LiveServer, tmp_path: Path) -> None:
    scenario = tmp_path / "leak.yaml"
    scenario.write_text(
        "name: it-leak\nseed: 3\nafter_adaptation: {episodes: 1, max_steps: 30000}\n"
        "events:\n  - step: 60\n    fault: leak in tank 0\n    diagnosis: {delay: 5}\n"
    )
    telemetry, figure = tmp_path / "run.csv", tmp_path / "run.png"
    process = simulate(
        controller,
        "--plant-id",
        "it-1",
        "--scenario",
        str(scenario),
        "--telemetry",
        str(telemetry),
        "--plot",
        str(figure),
    )
    output, _ = process.communicate(timeout=600)
    assert process.returncode == 0, output

    rows = read_telemetry(telemetry)
    assert rows and all(row["fallback"] == "0" for row in rows)
    # what flew each step, after the policy id: the paper's adaptation flies policies only
    header = list(rows[0])
    assert header[header.index("policy_id") + 1] == "flying"
    assert {row["flying"] for row in rows} == {"policy"}
    assert [row["fault_active"] for row in rows[59:61]] == ["0", "1"]
    assert rows[60]["fault"] == "leaks-1"
    modes = [row["mode"] for row in rows]
    # nominal, then the controller's adaptation walks through its modes, and comes back to nominal
    first_buffering = modes.index("buffering")
    first_adapting = modes.index("adapting")
    assert 65 <= first_buffering < first_adapting
    assert modes[-1] == "nominal"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "adaptation 1, finished at step" in output and "after adaptation" in output

    headers = {"X-API-Key": KEY}
    adaptation = httpx.get(f"{controller.base_url}/v1/adaptations/1", headers=headers, timeout=10).json()
    assert adaptation["plant_id"] == "it-1" and adaptation["status"] == "completed"
    assert sorted(score["name"] for score in adaptation["scores"]) == sorted(LIBRARY_FAULTS)
    assert adaptation["progress"]["diagnosis"] == {"kind": "leak", "tanks": [0], "magnitude": 0.005}
    consolidated = httpx.get(
        f"{controller.base_url}/v1/policies/{adaptation['resulting_policy_id']}", headers=headers, timeout=10
    ).json()
    assert consolidated["parent_id"] == adaptation["chosen_policy_id"]
    # after consolidation the steps were answered by the consolidated policy
    assert rows[-1]["policy_id"] == str(adaptation["resulting_policy_id"])
    # the summary prints what the controller identified from its buffer
    (line,) = [line for line in output.splitlines() if line.startswith("  adaptation 1: ")]
    assert "identified leak" in line and "tank 0" in line, output

    # the same identification offline, on the flight's CSV from the fault on
    offline = subprocess.run(
        [sys.executable, "-m", "service.cli", "identify", "--telemetry", str(telemetry), "--from-step", "60",
         "--to-step", "160", "--diagnosis", "leaks-1", "--json"],
        capture_output=True, text=True, timeout=120, check=False,
    )
    assert offline.returncode == 0, offline.stderr
    answer = json.loads(offline.stdout)
    assert [(c["kind"], c["tanks"]) for c in answer["fault"]["components"]] == [("leak", [0])]
    assert answer["diagnosis_agrees"] is True


@pytest.mark.parametrize("transport", ["http", "ws"])
def test_controller_restart_does_not_end_the_run(
    controller: LiveServer, tmp_path: Path, transport: str
) -> None:
    scenario = tmp_path / "long.yaml"
    scenario.write_text("name: it-restart\nseed: 5\nsteps: 1500\n")
    telemetry = tmp_path / "restart.csv"
    plant = f"it-restart-{transport}"
    process = simulate(
        controller,
        "--plant-id",
        plant,
        "--scenario",
        str(scenario),
        "--telemetry",
        str(telemetry),
        "--transport",
        transport,
        "--deadline",
        "1.0",
    )
    try:
        headers = {"X-API-Key": KEY}
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:  # wait until the run is well under way
            response = httpx.get(f"{controller.base_url}/v1/plants/{plant}", headers=headers, timeout=5)
            if response.status_code == 200 and response.json()["steps"] >= 200:
                break
            assert process.poll() is None, process.communicate()[0]
            time.sleep(0.1)
        controller.stop()
        time.sleep(1.0)  # the runner is on the fallback now, retrying with backoff
        controller.start()
        output, _ = process.communicate(timeout=600)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output
    rows = read_telemetry(telemetry)
    assert len(rows) == 1500
    fallback = [int(row["step"]) for row in rows if row["fallback"] == "1"]
    assert fallback, output
    assert all(all(rows[step][f"valve_{i}"] == "0" for i in range(6)) for step in fallback)
    assert rows[-1]["fallback"] == "0" and rows[-1]["mode"] == "nominal"
    assert "1 reconnections" in output

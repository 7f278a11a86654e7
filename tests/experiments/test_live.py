"""The experiments measure the service: an F-matrix run is a lockstep controller's adaptation, step for step.

A real ``ftc serve`` (lockstep, seeded) is flown by a real ``ftc simulate`` with the fault from the first
step and its diagnosis as soon as the controller knows the plant (after its first step); the F-matrix
run of the same target, seed and pick (``sb3`` engine) must give the same per-step reward curve over
the buffer and the budget.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from library_store.migrate import upgrade
from library_store.store import LibraryStore
from service.experiments import ExperimentConfig
from service.experiments.fmatrix import Run, execute_run
from service.experiments.pipeline import policies_from_store
from simulator.telemetry import read_telemetry
from tests.api.server import LiveServer

pytestmark = pytest.mark.slow

KEY = "live-equality-key"
SEED = 3
TARGET = "leaks-1"
CONFIG = ExperimentConfig(budget=1_000, buffer_steps=100, engine="sb3")


def _library(database_url: str) -> None:
    import torch

    from service.rl.training import make_ppo
    from simulator.env import FuelTanksEnv

    torch.set_num_threads(1)
    upgrade(database_url)
    with LibraryStore.open(database_url) as store:
        for seed, name in enumerate(("nominal", "leaks-2")):
            model = make_ppo(FuelTanksEnv(), seed=seed, initial_open_probability=0.3)
            store.add_policy(model, name=name, fault=name)


def test_an_fmatrix_run_is_the_curve_of_a_lockstep_controller_flown_by_the_simulator(tmp_path: Path) -> None:
    database_url = f"sqlite:///{tmp_path / 'library.db'}"
    _library(database_url)
    server = LiveServer(
        database_url=database_url, data_dir=tmp_path / "data", api_key=KEY,
        # the F-matrix's finetune run is the paper's path: rank, then fine-tune the pick live
        env_overrides={"FTC_ADAPTATION": "paper", "FTC_LOCKSTEP": "1", "FTC_SEED": str(SEED),
                       "FTC_LOG_LEVEL": "WARNING",
                       "FTC_BUFFER_STEPS": str(CONFIG.buffer_steps),
                       "FTC_FINETUNE_STEPS": str(CONFIG.budget)},
    )
    scenario = tmp_path / "onset.yaml"
    scenario.write_text(
        f"name: onset\nseed: {SEED}\nsteps: {CONFIG.span + 2}\n"
        f"events:\n  - step: 0\n    fault: {TARGET}\n    diagnosis: {{delay: 0}}\n"
    )
    telemetry = tmp_path / "run.csv"
    server.start()
    try:
        env = {k: v for k, v in os.environ.items() if not k.startswith("FTC_")}
        env.update(FTC_API_KEY=KEY, OMP_NUM_THREADS="1")
        # (a lockstep controller identifies, ranks and updates inside the step that completes a stage,
        # which takes seconds on a loaded machine: a long deadline keeps the runner from falling back)
        flight = subprocess.run(
            [sys.executable, "-m", "service.cli", "simulate", "--controller", server.base_url, "--plant-id",
             "p-1", "--scenario", str(scenario), "--telemetry", str(telemetry), "--deadline", "120"],
            env=env, capture_output=True, text=True, timeout=600, check=False,
        )
        assert flight.returncode == 0, flight.stdout + flight.stderr
        adaptation = httpx.get(f"{server.base_url}/v1/adaptations/1", headers={"X-API-Key": KEY},
                               timeout=10).json()
    finally:
        server.stop()
    assert adaptation["status"] == "completed", adaptation
    chosen = next(s["name"] for s in adaptation["scores"] if s["policy_id"] == adaptation["chosen_policy_id"])

    rows = read_telemetry(telemetry)
    # the first step before the event, the span, then one step of the consolidated policy
    assert len(rows) == CONFIG.span + 2 and rows[0]["mode"] == "nominal" and rows[0]["fault"] == TARGET
    assert rows[-1]["mode"] == "nominal" and rows[-1]["policy_id"] == str(adaptation["resulting_policy_id"])
    rows = rows[1:-1]  # from the fault event on
    modes = [row["mode"] for row in rows]
    assert modes[: CONFIG.buffer_steps] == ["buffering"] * CONFIG.buffer_steps
    assert set(modes[CONFIG.buffer_steps:]) == {"adapting"}
    served = np.array([float(row["reward"]) for row in rows])

    with LibraryStore.open(database_url) as store:
        policies = policies_from_store(store, ["nominal", chosen])
    result = execute_run(Run("finetune", chosen, TARGET, SEED), CONFIG, policies.zips)
    np.testing.assert_allclose(result["reward"], served, rtol=0, atol=1e-5)
    ends = np.array([row["terminated"] == "1" or row["truncated"] == "1" for row in rows])
    np.testing.assert_array_equal(result["episode_end"], ends)

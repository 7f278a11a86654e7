"""The plant reproduces the paper's own model: every trajectory of reference_plant.json, step for step."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import simulator  # noqa: F401
from simulator.faults import parse_fault
from simulator.reward import COMPONENTS

# Vendored with its provenance (tests/simulator/data/README.md): a fresh clone needs nothing beside it.
REFERENCE = Path(__file__).resolve().parent / "data" / "reference_plant.json"
TRAJECTORIES = json.loads(REFERENCE.read_text())["trajectories"]
TOLERANCE = 1e-9


@pytest.mark.parametrize(
    "trajectory", TRAJECTORIES, ids=[f"{t['fault_index']}-{t['actions']}" for t in TRAJECTORIES]
)
def test_replay_matches_reference(trajectory: dict) -> None:
    env = gym.make("FuelTanks-v0")
    obs, _ = env.reset(options={"levels": trajectory["initial_levels"], "fault": trajectory["fault_index"]})
    np.testing.assert_array_equal(obs, trajectory["initial_levels"])
    for k, step in enumerate(trajectory["steps"]):
        obs, reward, terminated, truncated, info = env.step(np.array(step["action"], dtype=np.int8))
        assert np.max(np.abs(obs - step["levels"])) < TOLERANCE, f"levels at step {k}"
        assert abs(reward - step["reward"]) < TOLERANCE, f"reward at step {k}"
        for name in COMPONENTS:
            assert abs(info["components"][name] - step["components"][name]) < TOLERANCE, f"{name} at step {k}"
        assert terminated == step["terminated"], f"termination at step {k}"
        assert not truncated
    env.close()


@pytest.mark.parametrize("trajectory", TRAJECTORIES, ids=[t["fault"] for t in TRAJECTORIES])
def test_catalogue_fault_has_the_reference_parameters(trajectory: dict) -> None:
    params = parse_fault(trajectory["fault_index"]).apply()
    overrides = trajectory["fault_params"]
    np.testing.assert_allclose(params.vmin, overrides.get("valves_min", np.zeros(6)), atol=0)
    np.testing.assert_allclose(params.pump, overrides.get("pumps", np.full(6, 0.01)), rtol=1e-15)
    np.testing.assert_allclose(params.leak, overrides.get("leaks", np.zeros(6)), atol=0)

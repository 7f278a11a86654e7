"""MPC planned one step ahead in the planner process (service.control.mpc_planner): the same valves as
planning inline, answered from plans made ahead when the plant does what the twin predicts, and inline
when the planner is gone."""

from __future__ import annotations

import numpy as np
import pytest

from service.control.mpc_planner import MPCPlanner, PlannedMPC
from service.reuse.rules import ModelPredictive
from simulator.vector import PlantBatch

FAULT = {"components": [{"kind": "leak", "tanks": [2], "magnitude": 0.004},
                        {"kind": "valve_stuck", "tanks": [4], "magnitude": 0.5}]}


@pytest.fixture(scope="module")
def planner():
    planner = MPCPlanner(name="ftc-mpc-planner-test")
    assert planner.wait_ready(120.0), "the planner process did not start"
    yield planner
    planner.stop()


def fly(flight: PlannedMPC, steps: int, noise: float = 0.0, seed: int = 0) -> tuple[list, list, int]:
    """Fly one plant with FAULT under ``flight`` (episodes of 40 steps); the measured levels, the valves
    and how many episodes began (a reset: no plan ahead can predict it)."""
    plant = PlantBatch(1, faults=FAULT, max_episode_steps=40, sensor_noise=noise)
    plant.seed(0, seed)
    plant.reset_rows([0])
    observed = plant.measured.copy()
    seen, chosen, episodes = [], [], 1
    for _ in range(steps):
        valves = flight.act(observed[0])
        seen.append(observed[0].copy())
        chosen.append(valves.copy())
        result = plant.step(valves.reshape(1, -1))
        observed = result["obs"]
        episodes += len(result["done_rows"])
    return seen, chosen, episodes - (1 if len(result["done_rows"]) else 0)


def test_plans_made_ahead_fly_when_the_plant_does_what_the_twin_predicts_and_match_inline_planning(planner):
    mpc = ModelPredictive(FAULT, horizon=10)
    flight = PlannedMPC(mpc, planner, tolerance=1e-9, wait_s=5.0)
    seen, chosen, episodes = fly(flight, 120)
    assert episodes >= 3
    inline = ModelPredictive(FAULT, horizon=10)
    for levels, valves in zip(seen, chosen, strict=True):
        assert np.array_equal(valves, inline.act(levels.reshape(1, -1)).reshape(-1))
    # each episode's first step has no plan ahead (a reset); every later step is a hit
    assert flight.counts["hit"] == 120 - episodes
    assert flight.counts["miss"] == episodes and flight.counts["inline"] == 0
    flight.close()


def test_a_measurement_off_the_prediction_waits_for_a_plan_of_the_measured_levels(planner):
    mpc = ModelPredictive(FAULT, horizon=10)
    flight = PlannedMPC(mpc, planner, tolerance=1e-4, wait_s=5.0)
    seen, chosen, _ = fly(flight, 60, noise=0.002, seed=3)  # 2 mm noise: no prediction within 0.1 mm
    inline = ModelPredictive(FAULT, horizon=10)
    for levels, valves in zip(seen, chosen, strict=True):
        assert np.array_equal(valves, inline.act(levels.reshape(1, -1)).reshape(-1))
    assert flight.counts["hit"] == 0
    assert flight.counts["miss"] == 60 and flight.counts["inline"] == 0


def test_without_a_running_planner_every_step_plans_inline():
    mpc = ModelPredictive(FAULT, horizon=10)
    flight = PlannedMPC(mpc, None)
    _, chosen, _ = fly(flight, 20)
    assert flight.counts == {"hit": 0, "miss": 0, "inline": 20}
    planner = MPCPlanner(name="ftc-mpc-planner-dies")
    assert planner.wait_ready(120.0)
    flight = PlannedMPC(ModelPredictive(FAULT, horizon=10), planner, wait_s=5.0)
    fly(flight, 5)
    planner._process.kill()  # the planner dies mid-flight: the steps go on, planned inline
    planner._process.join(10.0)
    planner._receiver.join(10.0)
    _, chosen2, _ = fly(flight, 20)
    assert not planner.alive
    assert flight.counts["inline"] >= 19
    assert all(np.array_equal(a, b) for a, b in zip(chosen, chosen2, strict=True))
    planner.stop()


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="tolerance"):
        PlannedMPC(ModelPredictive(None), None, tolerance=-1.0)


# ------------------------------------------------------------------------------ in the controller
DATABASE_BACKENDS = ("sqlite",)  # the pipeline, not the store, is under test (tests/conftest.py)


def _fly_until_mpc(hub, steps_after: int):
    from tests.control import BUFFER, LEAK_1, PlantLoop, new_plant_id

    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=4)
    loop.inject(LEAK_1)
    controller.fault_event("leak", LEAK_1.to_dict())
    planner = hub.mpc_planner()  # the fault event started it; its start-up overlaps the buffer's steps,
    if planner is not None:  # which this loop flies flat out, far faster than a plant's 1 step/s
        assert planner.wait_ready(120.0), "the planner process did not start"
    loop.run(BUFFER + 1)
    assert controller.wait_idle(timeout=120)
    assert loop.run(1)[0].flying == "mpc"  # the untrained test library loses to MPC on the twin
    return controller, loop, loop.run(steps_after)


def test_mpc_flies_through_the_planner_process_off_the_serving_process(
    store, library, hub_factory
) -> None:
    hub = hub_factory(adaptation="twin", lockstep=False, finetune_steps=10_000, rehearsal_steps=0)
    controller, loop, replies = _fly_until_mpc(hub, 200)
    assert all(reply.flying == "mpc" and reply.policy_id is None for reply in replies)
    planning = controller.snapshot()["mpc_planning"]
    assert planning is not None and sum(planning.values()) >= 200
    # noise-free and identified from the buffer: the plant does what the twin predicts, so most steps are
    # answered from a plan made ahead (each reset is a miss)
    assert planning["hit"] >= 150, planning
    assert hub.settings.mpc_planner and hub._planner is not None and hub._planner.alive


def test_lockstep_and_a_planner_switched_off_plan_mpc_inline(store, library, hub_factory) -> None:
    for overrides in ({"lockstep": True}, {"lockstep": False, "mpc_planner": False}):
        hub = hub_factory(adaptation="twin", finetune_steps=10_000, rehearsal_steps=0, **overrides)
        controller, _, replies = _fly_until_mpc(hub, 20)
        assert all(reply.flying == "mpc" for reply in replies)
        assert controller.snapshot()["mpc_planning"] is None
        assert hub._planner is None

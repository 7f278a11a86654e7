"""Fault identification inside the controller's adaptation, on the real plant and a real library.

Lockstep mode unless a test says otherwise (identification, ranking and PPO updates run inside the step
that triggers them), so each run is deterministic. The identification is the real one
(:mod:`service.reuse.identification`); the library holds untrained policies of the one configuration.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

import service.reuse.identification as identification_module
from library_store import LibraryStore
from service.control.plant import Mode
from simulator.faults import parse_fault
from tests.control import (
    BUFFER,
    LEAK_0,
    LEAK_1,
    LEAK_4,
    ROLLOUT,
    PlantLoop,
    modes,
    new_plant_id,
)

#: The adaptation pipeline, not the store, is under test here, so SQLite only (tests/conftest.py):
#: tests/library_store and tests/api run both backends, the controller's restart and outage tests included.
DATABASE_BACKENDS = ("sqlite",)


def _components(record: dict[str, Any]) -> list[tuple[str, tuple[int, ...], float]]:
    fault = parse_fault(record["fault"])
    return [(c.kind, tuple(c.tanks), c.magnitude) for c in fault.components]


def test_the_buffer_after_a_leak_is_identified_and_recorded(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory()
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=1)
    loop.run(10)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("leak-1", LEAK_1.to_dict())
    loop.run(BUFFER + 2 * ROLLOUT + 20)
    assert modes(loop.replies) == ["nominal", "buffering", "adapting", "nominal"]
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed" and record.scorer == "seed-return"
    assert {entry["policy_id"] for entry in record.scores} >= set(library.values())  # ranked as before
    identified = record.identification
    [(kind, tanks, magnitude)] = _components(identified)
    assert (kind, tanks) == ("leak", (1,))
    assert magnitude == pytest.approx(0.005, rel=0.02)
    assert identified["explained"] is True and identified["diagnosis_agrees"] is True
    assert identified["reward_params"] == "identified"
    assert identified["buffer_steps"] == BUFFER and identified["sensor_noise"] == 0.0
    assert identified["wall_s"] > 0 and "error" not in identified
    residuals = identified["residuals"]
    assert residuals["identified"] < residuals["nominal"]
    assert set(identified["uncertainty"]) == set(identified["estimate"]) and len(identified["estimate"]) == 18
    assert all(name in identified["estimate"] for name in identified["unidentified"])
    # the diagnosis agreed: the consolidated policy is stored under it
    assert store.get_policy(record.resulting_policy_id).fault_key == LEAK_1.key


def test_identification_assumes_the_configured_sensor_noise(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    """Level sensors with 2 mm of noise (FTC_SENSOR_NOISE): a 500-step buffer still finds the leak."""
    hub = hub_factory(sensor_noise=0.002, buffer_steps=500, finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=9, sensor_noise=0.002)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("noisy-leak", None)
    loop.run(500 + 10)
    assert hub.flush(timeout=60)
    identified = store.get_adaptation(adaptation_id).identification
    assert identified["sensor_noise"] == 0.002 and identified["diagnosis_agrees"] is None
    assert identified["explained"] is True
    [(kind, tanks, magnitude)] = _components(identified)
    assert (kind, tanks) == ("leak", (1,))
    assert magnitude == pytest.approx(0.005, rel=0.10)
    assert identified["residuals"]["noise_floor"] > 0


def test_the_identified_parameters_replace_the_diagnosis_in_the_reward(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    """A valve diagnosed stuck at 0.1 that is stuck at 0.5: the reward's activity term follows the data."""
    stuck = parse_fault({"kind": "valve_stuck", "tanks": [2], "magnitude": 0.5})
    diagnosed = {"kind": "valve_stuck", "tanks": [2], "magnitude": 0.1}
    hub = hub_factory()
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=4)
    loop.inject(stuck)
    adaptation_id = controller.fault_event("stuck-valve", diagnosed)
    loop.run(BUFFER // 2)
    assert controller._reward_params.vmin[2] == pytest.approx(0.1)  # the diagnosis's, until identified
    loop.run(BUFFER)
    assert controller.mode is Mode.ADAPTING
    np.testing.assert_allclose(controller._reward_params.vmin, stuck.apply().vmin, atol=0.01)
    assert hub.flush(timeout=60)
    identified = store.get_adaptation(adaptation_id).identification
    assert identified["reward_params"] == "identified"
    assert ("valve_stuck", (2,)) in [(kind, tanks) for kind, tanks, _ in _components(identified)]


def test_a_diagnosis_the_data_contradict_is_reported_ranked_and_stored_under_the_identified_fault(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory(finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=2)
    loop.inject(LEAK_1)  # the leak is in tank 1; the diagnosis says tank 4
    adaptation_id = controller.fault_event("wrong-tank", LEAK_4.to_dict())
    loop.run(BUFFER + ROLLOUT + 20)
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed" and record.scorer == "seed-return"
    assert record.identification["diagnosis_agrees"] is False
    assert _components(record.identification)[0][:2] == ("leak", (1,))
    residuals = record.identification["residuals"]
    assert residuals["identified"] < residuals["diagnosis"]
    result = store.get_policy(record.resulting_policy_id)
    assert result.fault_key == parse_fault(record.identification["fault"]).key != LEAK_4.key
    assert result.category == "leaks" and result.parent_id == record.chosen_policy_id


def test_an_exact_match_flies_at_once_and_still_buffers_and_identifies(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory(finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=3)
    loop.run(5)
    loop.inject(LEAK_0)
    adaptation_id = controller.fault_event("known-leak", LEAK_0.to_dict())
    loop.run(ROLLOUT + 10)

    assert modes(loop.replies) == ["nominal", "adapting", "nominal"]
    assert all(r.policy_id == library["leak-0"] for r in loop.replies if r.mode is Mode.ADAPTING)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.scorer == "exact-match" and record.scores is None
    assert record.buffer_summary["steps"] == BUFFER
    assert record.identification["diagnosis_agrees"] is True and record.identification["explained"] is True
    assert record.identification["buffer_steps"] == BUFFER
    assert record.chosen_policy_id == library["leak-0"]
    assert store.get_policy(record.resulting_policy_id).fault_key == LEAK_0.key
    assert record.progress["steps"] == ROLLOUT


def test_an_exact_match_the_data_contradict_is_ranked_on_its_buffer_and_fine_tuned_afresh(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory(finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=5)
    loop.inject(LEAK_1)  # diagnosed as the leak in tank 0 the library knows
    adaptation_id = controller.fault_event("misdiagnosed", LEAK_0.to_dict())
    first = loop.run(BUFFER)
    # the matched policy flies at once, for the buffer's N steps
    assert all(r.mode is Mode.ADAPTING and r.policy_id == library["leak-0"] for r in first[1:])
    after_switch = loop.run(ROLLOUT + 10)
    assert controller.mode is Mode.NOMINAL
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed"
    assert record.identification["diagnosis_agrees"] is False
    assert record.scorer == "seed-return"  # ranked, no longer the exact match
    assert {entry["policy_id"] for entry in record.scores} >= set(library.values())
    assert all(
        r.policy_id == record.chosen_policy_id for r in after_switch if r.mode is Mode.ADAPTING
    )
    # the whole budget again for the ranked choice (the matched policy's steps were dropped)
    assert record.progress["steps"] == ROLLOUT and record.progress["updates"] == 1
    result = store.get_policy(record.resulting_policy_id)  # under what the data say, not the diagnosis
    assert result.fault_key == parse_fault(record.identification["fault"]).key != LEAK_0.key
    assert result.parent_id == record.chosen_policy_id


def test_a_failed_identification_is_recorded_and_the_adaptation_ranks_as_before(
    store: LibraryStore, library: dict[str, int], hub_factory, failing_identification: None
) -> None:
    hub = hub_factory(finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=6)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("broken-fit", LEAK_1.to_dict())
    loop.run(BUFFER + ROLLOUT + 20)
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed" and record.scorer == "seed-return" and record.scores
    assert record.identification["error"] == "FloatingPointError: the fit diverged"
    assert record.identification["reward_params"] == "diagnosis"
    assert store.get_policy(record.resulting_policy_id).fault_key == LEAK_1.key


def test_a_restart_during_identification_restarts_from_buffering(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    plant_id = new_plant_id()
    first_hub = hub_factory()
    controller = first_hub.get(plant_id)
    loop = PlantLoop(controller, seed=7)
    adaptation_id = controller.fault_event("stopped-identifying", LEAK_1.to_dict())
    loop.run(BUFFER // 2)
    first_hub.close()
    store.update_adaptation(adaptation_id, status="identifying")  # where the stop caught it

    hub = hub_factory()
    resumed = hub.get(plant_id, create=False)
    assert resumed.mode is Mode.BUFFERING and resumed.adaptation_id == adaptation_id
    assert resumed.snapshot()["buffer_fill"] == 0
    assert hub.flush(timeout=30)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "buffering" and record.progress["restarts"] == 1


@pytest.fixture
def held_identification(monkeypatch: pytest.MonkeyPatch) -> Iterator[threading.Event]:
    """The real identification behind a gate the test opens."""
    gate = threading.Event()
    real = identification_module.identify

    def held(*args: Any, **kwargs: Any) -> Any:
        assert gate.wait(60), "the test never opened the gate"
        return real(*args, **kwargs)

    monkeypatch.setattr(identification_module, "identify", held)
    try:
        yield gate
    finally:
        gate.set()


def test_identification_runs_off_the_control_path(
    store: LibraryStore, library: dict[str, int], hub_factory, held_identification: threading.Event
) -> None:
    hub = hub_factory(lockstep=False, finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=8)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("slow-identification", LEAK_1.to_dict())
    loop.run(BUFFER + 1)
    assert controller.mode is Mode.IDENTIFYING
    during = loop.run(30)  # identification is held: the extant policy answers every step
    assert all(r.mode is Mode.IDENTIFYING and r.policy_id == library["nominal"] for r in during)
    held_identification.set()
    assert controller.wait_idle(timeout=60)
    assert controller.mode is Mode.ADAPTING
    assert hub.flush(timeout=30)
    record = store.get_adaptation(adaptation_id)
    assert record.identification["diagnosis_agrees"] is True and record.scores

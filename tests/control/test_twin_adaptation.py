"""``FTC_ADAPTATION=twin``: the library and the rules ranked on the identified twin, and the gate's choice.

The test library's policies are untrained, so on a leak the model-predictive rule on the twin is far
better than any of them: the gate must let it fly (no policy id, nothing learned live, nothing stored),
unless MPC is capped, and a rule never outlives the next fault event.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest
from pydantic import ValidationError

from library_store import LibraryStore
from service.control.pipeline import TwinGate
from service.control.plant import Mode
from service.settings import Settings
from service.vocabulary import AdaptationMethod
from tests.control import BUFFER, LEAK_1, ROLLOUT, PlantLoop, leak_fault, modes, new_plant_id

#: The adaptation pipeline, not the store, is under test here, so SQLite only (tests/conftest.py):
#: tests/library_store and tests/api run both backends, the controller's restart and outage tests included.
DATABASE_BACKENDS = ("sqlite",)


def _twin_hub(hub_factory, **overrides):
    return hub_factory(**{"adaptation": "twin", "finetune_steps": ROLLOUT, "rehearsal_steps": 0, **overrides})


def test_the_twin_ranks_policies_and_rules_and_a_rule_the_gate_chooses_flies(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _twin_hub(hub_factory)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=4)
    loop.run(3)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("leak", LEAK_1.to_dict())
    replies = loop.run(BUFFER + ROLLOUT + 20)
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed" and record.scorer == "twin"
    kinds = {entry["name"]: entry.get("kind", "policy") for entry in record.scores}
    assert kinds["closed"] == kinds["mpc"] == "rule"
    policies = {entry["policy_id"] for entry in record.scores if entry.get("kind") != "rule"}
    assert policies >= set(library.values())
    for entry in record.scores:  # the score is the lower end of its interval on the twin
        low, high = entry["interval"]
        assert low == entry["score"] <= high
    gate = record.progress["gate"]
    assert gate["choice"] == "mpc" and gate["kind"] == "rule"
    assert gate["best_rule"]["score"] > gate["best_policy"]["score"]
    # the gate re-scores every candidate on the twin over its own horizon (the default: a whole episode)
    # and records each gate score beside the ranking's
    assert gate["horizon"] == 300 and gate["margin"] == 0.005
    ranked = {entry["name"]: entry["score"] for entry in record.scores}
    entries = {entry["name"]: entry for entry in gate["candidates"]}
    assert set(entries) == set(ranked) == set(gate["scores"])
    for name, entry in entries.items():
        assert entry["score"] == ranked[name] and entry["gate_score"] == gate["scores"][name]
        low, high = entry["gate_interval"]
        assert low == entry["gate_score"] <= high
    # the ranking scored as the gate does (whole episodes from resets, the scorer's defaults): the gate
    # adopted its scores rather than rolling every candidate out again
    assert gate["best_rule"]["score"] == entries["mpc"]["gate_score"] == ranked["mpc"]
    assert all(entry["gate_score"] == entry["score"] for entry in entries.values())
    assert gate["fallback"]["score"] == entries[gate["fallback"]["name"]]["gate_score"]
    assert gate["wall_s"] > 0
    # a rule is never stored as a policy; the rule flew from the gate on, and goes on flying after
    assert record.resulting_policy_id is None and record.chosen_policy_id is None
    flown = [r for r in replies if r.flying != "policy"]
    assert flown and all(r.flying == "mpc" and r.policy_id is None for r in flown)
    assert modes(replies) == ["buffering", "adapting", "nominal"]
    assert replies[-1].flying == "mpc" and controller.live_view()["flying"] == "mpc"

    # the next fault event: the extant policy buffers again (the rule stops)
    controller.fault_event("again", LEAK_1.to_dict())
    after = loop.run(5)
    assert all(r.mode is Mode.BUFFERING and r.flying == "policy" for r in after)
    assert after[-1].policy_id == library["nominal"]


def test_capped_mpc_is_left_out_of_the_gate(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _twin_hub(hub_factory, max_mpc_plants=0, gate_horizon=50)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=4)
    loop.run(3)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("leak", LEAK_1.to_dict())
    replies = loop.run(BUFFER + 10)
    assert hub.flush(timeout=60)
    gate = store.get_adaptation(adaptation_id).progress["gate"]
    assert gate["mpc_allowed"] is False and gate["choice"] != "mpc"
    assert all(r.flying != "mpc" for r in replies)


def test_the_default_adaptation_is_the_twins_with_the_measured_gate(tmp_path) -> None:
    settings = Settings(data_dir=tmp_path)
    assert settings.adaptation is AdaptationMethod.TWIN
    assert settings.gate_horizon == 300 and settings.gate_margin == 0.005
    assert Settings(data_dir=tmp_path, adaptation="paper").adaptation is AdaptationMethod.PAPER
    with pytest.raises(ValidationError, match="gate_horizon"):
        Settings(data_dir=tmp_path, gate_horizon=0)


def test_the_gate_scores_episodes_from_reset_levels_not_the_rankings_buffer_states(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    """The gate's scores are the twin scorer's over FTC_GATE_HORIZON from seeded reset levels (what
    flies after the gate flies whole episodes from the next reset): even over the ranking's 50 steps,
    with the same posterior plants, they are not the ranking's scores from the buffer's states."""
    hub = _twin_hub(hub_factory, gate_horizon=50)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=4)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("leak", LEAK_1.to_dict())
    loop.run(BUFFER + 5)
    assert hub.flush(timeout=60)
    gate = store.get_adaptation(adaptation_id).progress["gate"]
    assert gate["horizon"] == 50 and gate["starts_from"] == "reset"
    differ = [e["name"] for e in gate["candidates"] if e["gate_score"] != pytest.approx(e["score"], rel=1e-6)]
    assert differ, gate["candidates"]


def test_the_gate_runs_in_the_adaptation_worker_while_the_extant_policy_flies(
    store: LibraryStore, library: dict[str, int], hub_factory, monkeypatch: pytest.MonkeyPatch
) -> None:
    held, threads = threading.Event(), []
    original = TwinGate.run

    def held_gate(self: TwinGate, *args: Any, **kwargs: Any) -> Any:
        threads.append(threading.current_thread())
        assert held.wait(timeout=120)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(TwinGate, "run", held_gate)
    hub = _twin_hub(hub_factory, lockstep=False, gate_horizon=20)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=4)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("leak", LEAK_1.to_dict())
    try:
        loop.run(BUFFER + 1)
        deadline = time.monotonic() + 60
        while not threads and time.monotonic() < deadline:
            time.sleep(0.01)
        assert threads and threads[0] is not threading.main_thread()
        during = loop.run(20)  # the gate is held: every step is still answered, by the extant policy
        assert all(r.mode is Mode.RANKING and r.policy_id == library["nominal"] for r in during)
    finally:
        held.set()
    assert controller.wait_idle(timeout=60)
    assert hub.flush(timeout=60)
    gate = store.get_adaptation(adaptation_id).progress["gate"]
    assert gate["horizon"] == 20
    assert loop.run(1)[0].flying == (gate["choice"] if gate["choice"] in ("mpc", "closed") else "policy")


def test_after_a_rehearsal_from_a_library_policy_the_gate_weighs_its_start_and_the_extant_policy(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    """With the default ranking the leak policy, not the extant nominal one, starts the rehearsal; the
    gate after it must still weigh that start unrehearsed (a rehearsal can lose on the gate's horizon) and
    the extant policy, each once, beside the rules."""
    hub = _twin_hub(hub_factory, rehearsal_steps=1, rehearsal_imitation=False, seed=3)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + 5)
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    rehearsal = record.progress["rehearsal"]
    assert rehearsal["status"] == "done" and rehearsal["start"] == "leak-0"
    gate = record.progress["gate"]
    assert gate["stage"] == "after rehearsal"
    names = [c["name"] for c in gate["candidates"]]
    assert sorted(names) == sorted(["rehearsed leak-0", "leak-0", "nominal", "closed", "mpc"])
    ranked = {entry["name"]: entry["score"] for entry in record.scores}
    scores = {c["name"]: c["score"] for c in gate["candidates"]}
    assert scores["leak-0"] == ranked["leak-0"] and scores["nominal"] == ranked["nominal"]

"""``FTC_ADAPTATION=twin``: the library and the rules ranked on the identified twin, and the gate's choice.

The test library's policies are untrained, so on a leak the model-predictive rule on the twin is far
better than any of them: the gate must let it fly (no policy id, nothing learned live, nothing stored),
unless MPC is capped, and a rule never outlives the next fault event.
"""

from __future__ import annotations

from library_store import LibraryStore
from service.control.plant import Mode
from tests.control import BUFFER, LEAK_1, ROLLOUT, PlantLoop, modes, new_plant_id


def _twin_hub(hub_factory, **overrides):
    return hub_factory(adaptation="twin", finetune_steps=ROLLOUT, rehearsal_steps=0, **overrides)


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
    hub = _twin_hub(hub_factory, max_mpc_plants=0)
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

"""``FTC_ADAPTATION=twin`` when the twin does not explain the buffer (issue 13, point 5): the twin is not
trusted, the library is ranked model-free with ``FTC_SCORER``, and a live gate against the extant policy
rolls back to it when the pick's live episodes do clearly worse than the extant policy did on the buffer.

Identification is made to say "unexplained" (the real fit, its verdict flipped) or to fail; the scorer
prefers the ``leak-0`` policy so that the pick is not the extant (nominal) one. The buffer covers one
whole episode (300 steps) so that its mean reward per step is an episode's, as the default N = 500 is.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import pytest

import service.reuse.identification as identification_module
from library_store import LibraryStore
from service.control.plant import Mode
from service.reuse.scorers import SCORERS, ScoreResult, SeedReturnScorer, register_scorer
from tests.control import LEAK_1, ROLLOUT, PlantLoop, new_plant_id
from tests.control.conftest import IDENTIFICATION_FAILURE

#: The adaptation pipeline, not the store, is under test here, so SQLite only (tests/conftest.py):
#: tests/library_store and tests/api run both backends, the controller's restart and outage tests included.
DATABASE_BACKENDS = ("sqlite",)

#: the buffer: one whole episode of the extant policy
BUFFER = 300
#: a fault the buffer never saw, injected in the live plant after the swap: the pick does clearly worse
SEVERE = "leak[0,1,2,3,4,5]@0.02"


@pytest.fixture
def unexplained(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every identification the controller makes says the fault family does not explain the buffer."""
    real = identification_module.identify

    def unexplained_identify(*args: Any, **kwargs: Any) -> Any:
        return dataclasses.replace(real(*args, **kwargs), explained=False)

    monkeypatch.setattr(identification_module, "identify", unexplained_identify)


@pytest.fixture
def prefers_leak_0() -> Iterator[str]:
    """A model-free scorer (registered for the test) that ranks the ``leak-0`` policy first."""

    class PrefersLeak0(SeedReturnScorer):
        name = "prefers-leak-0"

        def score(self, candidates, buffer):  # type: ignore[no-untyped-def]
            return ScoreResult([1.0 if c.name == "leak-0" else 0.0 for c in candidates])

    register_scorer(PrefersLeak0)
    try:
        yield PrefersLeak0.name
    finally:
        SCORERS.pop(PrefersLeak0.name, None)


def _hub(hub_factory, scorer: str, **overrides: Any):
    values = {"adaptation": "twin", "untrusted_scorer": scorer, "buffer_steps": BUFFER,
              "finetune_steps": 2 * ROLLOUT, "rehearsal_steps": 1_000, "monitor_episodes": 1,
              "monitor_tolerance": 0.2, "seed": 3}
    values.update(overrides)
    return hub_factory(**values)


def _fault(controller) -> tuple[PlantLoop, int]:
    """A leak, and a fault event without a diagnosis (so what one plant consolidates is no exact match for
    the next)."""
    loop = PlantLoop(controller, seed=4)
    loop.run(3)
    loop.inject(LEAK_1)
    return loop, controller.fault_event("leak", None)


@pytest.mark.parametrize("live_exploration", [True, False], ids=["fine-tuned", "flown"])
def test_an_unexplained_twin_ranks_model_free_and_the_live_gate_rolls_back_to_the_extant_policy(
    store: LibraryStore, library: dict[str, int], hub_factory, unexplained: None, prefers_leak_0: str,
    live_exploration: bool,
) -> None:
    hub = _hub(hub_factory, prefers_leak_0, live_exploration=live_exploration)
    healthy = hub.get(new_plant_id())
    healthy_loop, healthy_id = _fault(healthy)
    healthy_replies = healthy_loop.run(BUFFER + 2 * ROLLOUT + 5)

    faulty = hub.get(new_plant_id())
    loop, adaptation_id = _fault(faulty)
    loop.run(BUFFER + 2)
    loop.inject(SEVERE)  # worse than anything the buffer saw
    replies = loop.run(2 * ROLLOUT)
    assert hub.flush(timeout=60)

    # the same plant as the buffer's: the pick is not clearly worse than the extant policy was, it keeps
    # flying (fine-tuned live, or flown), and no rule, twin ranking or rehearsal took part
    record = store.get_adaptation(healthy_id)
    assert record.identification["explained"] is False
    assert record.scorer == prefers_leak_0
    assert {entry["name"] for entry in record.scores} == {"nominal", "leak-0", "pump-1"}
    assert all(entry.get("kind", "policy") == "policy" for entry in record.scores)
    progress = record.progress
    gate = progress["gate"]
    assert gate["twin_trusted"] is False and gate["choice"] == "leak-0"
    assert "does not explain" in gate["reason"]
    assert gate["live_gate"]["against"] == "nominal" and gate["live_gate"]["basis"] == "extant"
    assert progress["rehearsal"]["status"] == "skipped"
    monitor = progress["monitor"]
    assert monitor["episodes"] and monitor["rollback"] is None
    assert not any(e["clearly_worse"] for e in monitor["episodes"])
    adapting = [r for r in healthy_replies if r.mode is Mode.ADAPTING]
    assert adapting and all(r.flying == "policy" and r.policy_id == library["leak-0"] for r in adapting)
    assert record.status == "completed" and record.chosen_policy_id == library["leak-0"]
    if live_exploration:  # fine-tuned live, and consolidated as the paper's path does
        assert progress["updates"] >= 1
        assert store.get_policy(record.resulting_policy_id).parent_id == library["leak-0"]
    else:
        assert progress["updates"] == 0 and record.resulting_policy_id is None

    # the plant got worse than the buffer showed: after M = 1 clearly worse episode, the extant policy
    record = store.get_adaptation(adaptation_id)
    monitor = record.progress["monitor"]
    rollback = monitor["rollback"]
    assert rollback is not None and rollback["from"] == "leak-0" and rollback["to"] == "nominal"
    assert rollback["policy_id"] == library["nominal"] and len(rollback["reward_per_step"]) == 1
    reference = monitor["extant_reward_per_step"]
    assert rollback["extant_reward_per_step"] == reference
    assert rollback["reward_per_step"][0] < 0.8 * reference
    judged = [e for e in monitor["episodes"] if e["flying"] == "leak-0"]
    assert judged[-1]["clearly_worse"] and judged[-1]["reward_per_step"] == rollback["reward_per_step"][0]
    after = rollback["after_steps"]  # (the first run's last steps were already adapting: a few of slack)
    flown = [r for r in replies if r.mode is Mode.ADAPTING]
    assert {r.policy_id for r in flown[:after - 5]} == {library["leak-0"]}
    assert {r.policy_id for r in flown[after + 1:]} == {library["nominal"]} and len(flown) > after + 1
    # nothing of the pick is kept: no new policy, no checkpoint to resume; the extant policy stays active
    assert record.status == "completed" and record.resulting_policy_id is None
    assert record.checkpoint_policy_id is None and record.chosen_policy_id == library["nominal"]
    assert store.get_active_policy(faulty.plant_id) == library["nominal"]
    if live_exploration:  # the fine-tuning stopped at the rollback
        assert all(point["steps"] <= after for point in record.progress["curve"])


def test_a_failed_identification_ranks_model_free_and_gates_live(
    store: LibraryStore, library: dict[str, int], hub_factory, failing_identification: None,
    prefers_leak_0: str,
) -> None:
    hub = _hub(hub_factory, prefers_leak_0, buffer_steps=100)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = _fault(controller)
    replies = loop.run(105)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert IDENTIFICATION_FAILURE in record.identification["error"]
    assert record.scorer == prefers_leak_0 and all("kind" not in entry for entry in record.scores)
    gate = record.progress["gate"]
    assert gate["twin_trusted"] is False and "identification failed" in gate["reason"]
    assert gate["live_gate"]["against"] == "nominal"
    assert replies[-1].mode is Mode.ADAPTING and replies[-1].policy_id == library["leak-0"]
    assert replies[-1].flying == "policy"


@pytest.mark.parametrize("named", [None, "twin"], ids=["default", "names-the-twins"])
def test_an_unexplained_twin_keeps_the_extant_policy_by_default(
    store: LibraryStore, library: dict[str, int], hub_factory, unexplained: None, named: str | None,
) -> None:
    overrides = {} if named is None else {"untrusted_scorer": named}
    hub = hub_factory(adaptation="twin", buffer_steps=100, finetune_steps=2 * ROLLOUT, seed=3, **overrides)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = _fault(controller)
    loop.run(105)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.scorer == "extant"
    assert {entry["name"]: entry["score"] for entry in record.scores} == {
        "nominal": 0.0, "leak-0": -1.0, "pump-1": -1.0}
    gate = record.progress["gate"]
    assert gate["twin_trusted"] is False and gate["scorer"] == "extant" and gate["choice"] == "nominal"
    assert gate["live_gate"] is None and gate["live_gate_off"] == "the pick is the extant policy"
    assert record.chosen_policy_id == library["nominal"]


def test_an_unexplained_twin_can_rank_with_the_importance_scorer(
    store: LibraryStore, library: dict[str, int], hub_factory, unexplained: None,
) -> None:
    hub = hub_factory(adaptation="twin", untrusted_scorer="importance", buffer_steps=100,
                      finetune_steps=2 * ROLLOUT, seed=3)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = _fault(controller)
    loop.run(105)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.scorer == "importance" and all("interval" in entry for entry in record.scores)
    extant = next(entry for entry in record.scores if entry["name"] == "nominal")
    assert extant["score"] == 0.0 and extant["interval"] == [0.0, 0.0]  # the behaviour policy's own bound
    best = max(record.scores, key=lambda entry: entry["score"])
    gate = record.progress["gate"]
    assert gate["twin_trusted"] is False and gate["scorer"] == "importance"
    assert gate["choice"] == best["name"]
    assert (gate["live_gate"] is None) == (best["name"] == "nominal")


def test_an_unknown_untrusted_scorer_is_refused_when_the_hub_starts(
    store: LibraryStore, library: dict[str, int], hub_factory,
) -> None:
    with pytest.raises(ValueError, match="FTC_UNTRUSTED_SCORER names no scorer: 'crystal-ball'"):
        hub_factory(adaptation="twin", untrusted_scorer="crystal-ball")


def test_a_fine_tuning_resumed_from_its_checkpoint_keeps_its_live_gate(
    store: LibraryStore, library: dict[str, int], hub_factory, unexplained: None, prefers_leak_0: str,
) -> None:
    plant_id = new_plant_id()
    first_hub = _hub(hub_factory, prefers_leak_0, finetune_steps=3 * ROLLOUT)
    controller = first_hub.get(plant_id)
    loop, adaptation_id = _fault(controller)
    loop.run(BUFFER + ROLLOUT + 50)  # one update done (and checkpointed), an episode judged
    judged = list(controller._adaptation.monitor["episodes"])
    assert judged and controller._adaptation.monitor["rollback"] is None
    first_hub.close()
    assert store.get_adaptation(adaptation_id).checkpoint_policy_id is not None

    hub = _hub(hub_factory, prefers_leak_0, finetune_steps=3 * ROLLOUT)
    resumed = hub.get(plant_id, create=False)
    assert resumed.mode is Mode.ADAPTING
    monitor = resumed._adaptation.monitor
    assert monitor["basis"] == "extant" and monitor["episodes"] == judged
    loop.controller = resumed
    loop.inject(SEVERE)
    loop.run(2 * ROLLOUT + 300)  # (short episodes: each reset takes a step without a transition)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    rollback = record.progress["monitor"]["rollback"]
    assert rollback is not None and rollback["to"] == "nominal" and rollback["after_steps"] > ROLLOUT
    assert record.status == "completed" and record.resulting_policy_id is None
    assert store.get_active_policy(plant_id) == library["nominal"]

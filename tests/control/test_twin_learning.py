"""``FTC_TWIN_LEARNING_ROUNDS``: while a rule the gate chose flies, the rehearsed policy goes on learning on
the twin in further rounds, each followed by the gate, until a policy beats the rule and takes over.

The test library's policies are untrained and MPC on the twin beats them by far, so a rule wins every
gate unless a test makes a round's policy win (a bonus on its gate score): what these tests check is the
stage around the rounds (their record, the takeover, their cancellation), in lockstep, where one round
runs inline at each end of a live episode the rule flew.
"""

from __future__ import annotations

import os
import time
from typing import Any

import pytest

from library_store import LibraryStore
from service.control.pipeline import TwinGate
from service.control.plant import Mode
from service.control.rehearsal_worker import RehearsalCancelled
from service.reuse.scorers import ScoreResult
from tests.control import BUFFER, LEAK_4, ROLLOUT, leak_fault, modes, new_plant_id

#: the rehearsal starts from the nominal policy, as these tests were written (conftest.short_ranking)
pytestmark = pytest.mark.usefixtures("short_ranking")

#: the adaptation pipeline's controller tests run on SQLite only (the store's tests cover both backends)
DATABASE_BACKENDS = ("sqlite",)
#: PPO steps of a small rehearsal (whole rollouts of the cohort of 10 plants)
SMALL = 1_000
#: a rehearsal with no PPO at all: the start is only evaluated
NO_PPO = 1
#: the gate's horizon: the default whole episode (from reset levels, MPC then leads the untrained policies)
GATE_HORIZON = 300
#: what a round's policy gains on its gate score when a test wants it to beat the rule
BONUS = 1e4


def _hub(hub_factory, **overrides):
    values = {"adaptation": "twin", "finetune_steps": 4 * ROLLOUT, "rehearsal_steps": NO_PPO,
              "rehearsal_imitation": False, "seed": 3, "gate_horizon": GATE_HORIZON,
              "twin_learning_rounds": 2}
    values.update(overrides)
    return hub_factory(**values)


def _boost(monkeypatch: pytest.MonkeyPatch, name_end: str) -> None:
    """Every candidate whose name ends with ``name_end`` gains ``BONUS`` on its gate score."""
    real = TwinGate._score

    def boosted(self: TwinGate, candidates: Any) -> ScoreResult:
        result = real(self, candidates)
        bonus = [BONUS if c.name.endswith(name_end) else 0.0 for c in candidates]
        intervals = None if result.intervals is None else [
            (low + b, high + b) for (low, high), b in zip(result.intervals, bonus, strict=True)]
        return ScoreResult(scores=[s + b for s, b in zip(result.scores, bonus, strict=True)],
                           intervals=intervals)

    monkeypatch.setattr(TwinGate, "_score", boosted)


def test_without_rounds_the_rule_flies_and_nothing_learns_on_the_twin(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _hub(hub_factory, twin_learning_rounds=0, finetune_steps=2 * ROLLOUT)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + 2 * ROLLOUT + 5)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed" and record.progress["gate"]["choice"] == "mpc"
    assert "twin_learning" not in record.progress
    assert record.progress["gate"]["stage"] == "after rehearsal"
    flown = [r for r in replies if r.mode is Mode.ADAPTING]
    assert len(flown) == 2 * ROLLOUT and all(r.flying == "mpc" and r.policy_id is None for r in flown)


def test_a_rule_that_stays_better_flies_on_after_the_rounds(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _hub(hub_factory, rehearsal_steps=SMALL)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + 4 * ROLLOUT + 5)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    progress = record.progress
    learning = progress["twin_learning"]
    assert learning["rounds_planned"] == 2 and learning["rule"] == "mpc"
    assert learning["status"] == "rule kept" and learning["stopped_by"] == "rounds"
    assert learning["took_over"] is None
    rounds = learning["rounds"]
    assert [r["round"] for r in rounds] == [1, 2] and all(r["status"] == "done" for r in rounds)
    for entry in rounds:  # each round's policy lost the gate to the rule, on the gate's own scores
        assert entry["choice"] == "mpc" and entry["twin_score"] < entry["rule_score"]
        assert entry["rule_score"] == progress["gate"]["scores"]["mpc"]  # the rule's score reused
        assert entry["steps"] == SMALL and entry["updates"] >= 1 and entry["process_wall_s"] > 0
        assert entry["twin_return_after"] >= entry["twin_return_before"]
    assert learning["steps"] == 2 * SMALL
    # one round at each of the first live episode ends under the rule
    assert 0 < rounds[0]["after_steps"] < rounds[1]["after_steps"] < 4 * ROLLOUT
    flown = [r for r in replies if r.mode is Mode.ADAPTING]
    assert len(flown) == 4 * ROLLOUT and all(r.flying == "mpc" for r in flown)
    assert record.status == "completed" and record.chosen_policy_id is None
    assert replies[-1].flying == "mpc"
    if record.resulting_policy_id is not None:  # the best PPO policy found, never the rule
        policy = store.get_policy(record.resulting_policy_id)
        assert policy.parent_id == library["nominal"] and "gate_score" in policy.training["twin"]


@pytest.mark.parametrize("live_exploration", [True, False])
def test_a_policy_that_beats_the_rule_after_a_round_takes_over(
    store: LibraryStore, library: dict[str, int], hub_factory, monkeypatch: pytest.MonkeyPatch,
    live_exploration: bool,
) -> None:
    _boost(monkeypatch, "twin round 1")
    hub = _hub(hub_factory, finetune_steps=2 * ROLLOUT, live_exploration=live_exploration,
               twin_learning_rounds=3)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + 2 * ROLLOUT + 5)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    progress = record.progress
    learning = progress["twin_learning"]
    assert learning["status"] == "took over" and len(learning["rounds"]) == 1
    took = learning["took_over"]
    assert took["round"] == 1 and took["from"] == "mpc" and took["policy"] == "nominal, twin round 1"
    entry = learning["rounds"][0]
    assert entry["choice"] == took["policy"] and entry["twin_score"] > entry["rule_score"]
    assert progress["gate"]["stage"] == "twin learning round 1"
    assert progress["gate"]["after_rehearsal"]["choice"] == "mpc"
    # the rule flew until the round's gate, then the policy (in lockstep: at the first live episode end)
    after = took["after_steps"]
    flown = [r for r in replies if r.mode is Mode.ADAPTING]
    assert 0 < after < len(flown)
    assert [r.flying for r in flown] == ["mpc"] * after + ["policy"] * (len(flown) - after)
    assert {r.policy_id for r in flown[after:]} == {library["nominal"]}  # the round's policy's parent
    assert {r.policy_id for r in flown[:after]} == {None}
    # the remaining budget went on under the policy, and the policy is consolidated with its twin numbers
    assert progress["steps"] == 2 * ROLLOUT
    if live_exploration:
        assert progress["updates"] >= 1
    else:
        assert progress["updates"] == 0
    assert record.status == "completed" and record.chosen_policy_id == library["nominal"]
    policy = store.get_policy(record.resulting_policy_id)
    assert policy.parent_id == library["nominal"]
    assert policy.training["twin"]["twin_learning_round"] == 1
    assert policy.training["twin"]["gate_score"] == entry["twin_score"]
    assert replies[-1].mode is Mode.NOMINAL and replies[-1].flying == "policy"
    assert replies[-1].policy_id == policy.id


def test_a_new_fault_event_during_a_round_cancels_the_rounds(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _hub(hub_factory, twin_learning_rounds=3)
    controller = hub.get(new_plant_id())
    runner = hub.rehearsals
    real_run = runner.run
    seen: dict[str, Any] = {}

    def run(job: Any, *, cancelled: Any = lambda: False, grace_s: Any = None) -> Any:
        if "twin round" not in job.start_name or "second" in seen:  # (the second fault's own rounds)
            return real_run(job, cancelled=cancelled, grace_s=grace_s)
        # the fault event arrives while the round rehearses (lockstep: from inside the round)
        seen["before"] = cancelled()
        seen["second"] = controller.fault_event("second", LEAK_4.to_dict())
        seen["after"] = cancelled()
        raise RehearsalCancelled("the rehearsal is no longer wanted")

    runner.run = run  # type: ignore[method-assign]
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + 2 * ROLLOUT)
    assert hub.flush(timeout=60)
    assert seen["before"] is False and seen["after"] is True
    record = store.get_adaptation(adaptation_id)
    assert record.status == "superseded"
    learning = record.progress["twin_learning"]
    assert learning["status"] == "stopped" and learning["stopped_by"] == "superseded"
    assert learning["rounds"] == [] and learning["took_over"] is None
    assert runner.running == 0  # the round's slot was given back
    second = store.get_adaptation(seen["second"])
    assert second.status != "superseded" and controller.adaptation_id == seen["second"]
    # the rule stopped with its adaptation: the extant policy buffers the new fault
    assert modes(replies)[:3] == ["buffering", "adapting", "buffering"]
    first_adapting = next(i for i, r in enumerate(replies) if r.mode is Mode.ADAPTING)
    rebuffering = next(i for i in range(first_adapting, len(replies)) if replies[i].mode is Mode.BUFFERING)
    assert replies[rebuffering - 1].flying == "mpc"
    assert all(r.flying == "policy" for r in replies[rebuffering:rebuffering + BUFFER])


def test_a_rollback_of_the_monitor_stops_the_rounds(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _hub(hub_factory, live_exploration=False, monitor_episodes=1, monitor_tolerance=0.2,
               twin_learning_rounds=3)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + 2)
    assert controller.flying == "mpc"
    loop.inject("leak[0,1,2,3,4,5]@0.02")  # a fault the twin knows nothing of: MPC does clearly worse
    loop.run(4 * ROLLOUT)
    assert hub.flush(timeout=60)
    progress = store.get_adaptation(adaptation_id).progress
    rollback = progress["monitor"]["rollback"]
    assert rollback is not None and rollback["from"] == "mpc"
    learning = progress["twin_learning"]
    assert learning["status"] == "stopped" and learning["stopped_by"] == "rollback"
    assert len(learning["rounds"]) < 3
    assert learning["stopped_after_steps"] == rollback["after_steps"]
    assert all(entry["after_steps"] <= rollback["after_steps"] for entry in learning["rounds"])


@pytest.mark.slow  # a rehearsal process's start-up (importing torch at nice +5) takes up to minutes here
def test_outside_lockstep_the_rounds_run_in_the_rehearsal_process_and_a_fault_event_kills_them(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _hub(hub_factory, lockstep=False, finetune_steps=40 * ROLLOUT, rehearsal_wall_s=300,
               twin_learning_rounds=1_000)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER)
    pids, flown = set(), []
    deadline = time.monotonic() + 400
    while time.monotonic() < deadline:
        reply = loop.run(1)[0]
        adaptation = controller._adaptation
        learning = adaptation.twin_learning if adaptation is not None else None
        if learning is not None and learning["rounds"]:
            pids |= set(hub.rehearsals.rehearsing_pids)
            flown.append(reply)
            if pids and len(flown) > 5:
                break
        time.sleep(0.005)
    assert pids and os.getpid() not in pids  # a round rehearses in another process while the rule flies
    assert all(r.mode is Mode.ADAPTING and r.flying == "mpc" for r in flown)
    controller.fault_event("second", LEAK_4.to_dict())
    deadline = time.monotonic() + 30
    while hub.rehearsals.running and time.monotonic() < deadline:
        time.sleep(0.05)
    assert hub.rehearsals.running == 0 and not set(hub.rehearsals.rehearsing_pids) & pids  # killed
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "superseded"
    learning = record.progress["twin_learning"]
    assert learning["status"] == "stopped" and learning["stopped_by"] == "superseded"
    assert learning["rounds"] and all(r["status"] == "done" for r in learning["rounds"])
    assert learning["took_over"] is None


def test_the_rounds_setting_is_checked() -> None:
    from pydantic import ValidationError

    from service.settings import Settings

    assert Settings().twin_learning_rounds == 3
    with pytest.raises(ValidationError, match="twin_learning_rounds"):
        Settings(twin_learning_rounds=-1)

"""``FTC_ADAPTATION=twin`` after the ranking: rehearsal on the twin, the gate after it, no live exploration,
and the live monitor's rollback.

The test library's policies are untrained (on a leak their deterministic valves stay closed, so they score
as all valves closed on the twin) and model-predictive control on the twin beats them: after the
rehearsal the gate still lets MPC fly unless MPC is capped. Rehearsals are tiny (one PPO rollout, or only
the evaluation of the start) so the tests stay fast; what they check is the pipeline around
:func:`service.control.rehearsal.rehearse`, which tests/control/test_rehearsal.py tests itself.
"""

from __future__ import annotations

import os

import pytest

import service.control.rehearsal_worker as rehearsal_worker
from library_store import LibraryStore
from service.control.plant import Mode, StepReply
from tests.control import BUFFER, ROLLOUT, fly_the_fault, leak_fault, modes, new_plant_id

#: the rehearsal starts from the nominal policy, as these tests were written (conftest.short_ranking)
pytestmark = pytest.mark.usefixtures("short_ranking")

#: The adaptation pipeline, not the store, is under test here, so SQLite only (tests/conftest.py):
#: tests/library_store and tests/api run both backends, the controller's restart and outage tests included.
DATABASE_BACKENDS = ("sqlite",)

#: PPO steps of a small rehearsal (whole rollouts of the cohort of 10 plants)
SMALL = 1_000
#: a rehearsal with no PPO at all: the start is only evaluated (and comes back as the rehearsed policy)
NO_PPO = 1
#: a fault the twin knows nothing of, injected in the live plant after the gate: it does clearly worse
SEVERE = "leak[0,1,2,3,4,5]@0.02"
#: the gate's horizon in these tests: the default whole episode (from reset levels, a shorter one barely
#: separates MPC from the untrained policies on this leak)
GATE_HORIZON = 300
#: the wall bound of the rehearsal that runs in a process of its own (its process is killed a grace,
#: rehearsal_worker.GRACE_S, after it)
REHEARSAL_WALL_S = 300
#: what the stages in this process (identification, ranking and the first gate, the gate after the
#: rehearsal) may take besides: 100 s were seen on the loaded 2-core machine while the test stepped flat
#: out outside the rehearsal, 6-25 s since it pauses between steps
IN_PROCESS_S = 270


def _twin_hub(hub_factory, **overrides):
    values = {"adaptation": "twin", "finetune_steps": ROLLOUT, "rehearsal_steps": SMALL,
              "rehearsal_imitation": False, "seed": 3, "gate_horizon": GATE_HORIZON}
    values.update(overrides)
    return hub_factory(**values)


def test_lockstep_rehearses_in_the_triggering_step_then_the_gate_decides_and_the_best_policy_is_kept(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _twin_hub(hub_factory)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + ROLLOUT + 20)
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    rehearsal = record.progress["rehearsal"]
    assert rehearsal["status"] == "done" and rehearsal["start"] == "nominal"
    assert rehearsal["steps"] == SMALL and rehearsal["updates"] >= 1 and rehearsal["stopped_by"] == "steps"
    assert rehearsal["twin_return_after"] >= rehearsal["twin_return_before"]  # never below its start
    assert rehearsal["wall_s"] > 0 and rehearsal["process_wall_s"] >= rehearsal["wall_s"]
    assert rehearsal["interim_steps"] == 0  # lockstep: no live step passes while it runs
    low, high = rehearsal["interval"]
    assert low == rehearsal["score"] <= high

    gate = record.progress["gate"]
    assert gate["stage"] == "after rehearsal" and gate["interim"]["choice"] == "mpc"
    scores = {c["name"]: c["score"] for c in gate["candidates"]}
    assert set(scores) == {"rehearsed nominal", "nominal", "closed", "mpc"}
    assert scores["rehearsed nominal"] == rehearsal["score"]  # its ranking-horizon score, from the rehearsal
    ranked = {entry["name"]: entry["score"] for entry in record.scores}
    assert scores["mpc"] == ranked["mpc"] and scores["nominal"] == ranked["nominal"]  # one scale
    # the gate decides on every candidate re-scored over its own horizon, the rules' scores reused from
    # the gate right after the ranking
    gate_scores = {c["name"]: c["gate_score"] for c in gate["candidates"]}
    assert gate["horizon"] == GATE_HORIZON and gate_scores == gate["scores"]
    assert gate_scores["mpc"] == gate["interim"]["scores"]["mpc"] != scores["mpc"]
    assert gate["choice"] == "mpc" and gate["best_rule"]["score"] == gate_scores["mpc"]
    assert gate["best_rule"]["score"] > gate["best_policy"]["score"]
    assert gate["fallback"]["name"] != "mpc"
    assert gate["fallback"]["score"] == gate_scores[gate["fallback"]["name"]]
    assert modes(replies) == ["buffering", "adapting", "nominal"]
    assert all(r.flying == "mpc" for r in replies[BUFFER:])

    # the best PPO policy found is consolidated with its twin evaluation; the rule goes on flying
    assert record.status == "completed" and record.chosen_policy_id is None
    if gate_scores["rehearsed nominal"] >= gate_scores["nominal"]:
        policy = store.get_policy(record.resulting_policy_id)
        assert policy.parent_id == library["nominal"]
        assert policy.training["twin"]["score"] == rehearsal["score"]
        assert policy.training["twin"]["gate_score"] == gate_scores["rehearsed nominal"]
        assert store.get_active_policy(controller.plant_id) == policy.id
    else:
        assert record.resulting_policy_id is None
    assert replies[-1].flying == "mpc" and controller.live_view()["flying"] == "mpc"


@pytest.mark.slow  # a rehearsal process's start-up (importing torch at nice +5) takes up to minutes here
def test_a_rehearsal_runs_in_its_own_process_while_the_rankings_best_controller_flies(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    # the start is only evaluated (PPO in a niced process on a loaded machine takes minutes)
    # (no twin learning rounds after it: tests/control/test_twin_learning.py runs those in the process;
    # no live monitor: its twin predictions of MPC's whole episodes, in this process, are not under test)
    hub = _twin_hub(hub_factory, lockstep=False, finetune_steps=10 * ROLLOUT, rehearsal_steps=NO_PPO,
                    rehearsal_wall_s=REHEARSAL_WALL_S, twin_learning_rounds=0, monitor_episodes=0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER)
    seen_status, seen_pids, interim, durations = set(), set(), [], []

    def observe(reply: StepReply, took: float) -> None:
        seen_pids.update(hub.rehearsals.rehearsing_pids)
        state = controller._adaptation.state if controller._adaptation is not None else None
        seen_status.add(state)
        if state == "rehearsing":
            interim.append(reply)
            durations.append(took)

    # the rehearsal may take its whole bound (and the grace before its process is killed); identification,
    # ranking and the gates, in this process, take the rest
    fly_the_fault(loop, timeout_s=REHEARSAL_WALL_S + rehearsal_worker.GRACE_S + IN_PROCESS_S,
                  pause_s=0.01, observe=observe)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    rehearsal = record.progress["rehearsal"]
    assert rehearsal["status"] == "done", rehearsal
    assert "rehearsing" in seen_status and len(interim) > 1
    assert seen_pids and os.getpid() not in seen_pids  # another process rehearsed
    # meanwhile the ranking's best controller (MPC on the twin) flew, and its steps count in the budget
    # (the first reply may predate the rehearsal: the state is read after the step)
    assert all(r.mode is Mode.RANKING and r.flying == "mpc" and r.policy_id is None for r in interim[1:])
    # (the transitions of the last replies complete after the rehearsal's record is written)
    assert len(interim) - 5 <= rehearsal["interim_steps"] <= len(interim) + 1
    assert record.progress["steps"] >= rehearsal["interim_steps"]
    assert max(durations[1:]) < 1.0  # a step never waits for the rehearsal (on a loaded 2-core machine)
    assert record.progress["gate"]["stage"] == "after rehearsal"
    assert not hub.rehearsals.rehearsing_pids and hub.rehearsals.running == 0


@pytest.mark.slow
def test_a_rehearsal_past_its_bound_is_killed_and_the_ranking_gates(
    store: LibraryStore, library: dict[str, int], hub_factory, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(rehearsal_worker, "GRACE_S", 0.0)
    hub = _twin_hub(hub_factory, lockstep=False, rehearsal_wall_s=0.3, finetune_steps=10 * ROLLOUT)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER)
    fly_the_fault(loop, timeout_s=120, pause_s=0.01)
    assert hub.flush(timeout=60)
    progress = store.get_adaptation(adaptation_id).progress
    assert progress["rehearsal"]["status"] == "timed out" and "0.3 s" in progress["rehearsal"]["error"]
    assert progress["gate"]["choice"] == "mpc" and "stage" not in progress["gate"]  # the ranking's gate
    assert controller.flying == "mpc"
    assert not hub.rehearsals.rehearsing_pids and hub.rehearsals.running == 0


def test_rehearsals_past_the_cap_are_skipped_and_recorded(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _twin_hub(hub_factory, max_rehearsals=0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + 5)
    assert hub.flush(timeout=60)
    progress = store.get_adaptation(adaptation_id).progress
    assert progress["rehearsal"]["status"] == "skipped"
    assert "FTC_MAX_REHEARSALS=0" in progress["rehearsal"]["reason"]
    assert progress["gate"]["choice"] == "mpc" and controller.flying == "mpc"


def test_without_live_exploration_the_gated_policy_flies_deterministically_and_nothing_learns_live(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    # MPC capped: the rehearsed policy ties the closed valves on the twin, and a PPO policy is preferred
    hub = _twin_hub(hub_factory, live_exploration=False, max_mpc_plants=0, rehearsal_steps=NO_PPO)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + ROLLOUT + 20)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    progress = record.progress
    assert progress["gate"]["choice"] == "rehearsed nominal" and progress["gate"]["kind"] == "policy"
    assert progress["updates"] == 0 and progress["curve"] == [] and progress["weights_version"] == 0
    flown = [r for r in replies if r.mode is Mode.ADAPTING]
    assert len(flown) == ROLLOUT and all(r.flying == "policy" for r in flown)
    assert all(r.policy_id == library["nominal"] for r in flown)  # the rehearsed policy's parent
    # the rehearsed policy is the best PPO policy found: stored with its twin evaluation, and active
    assert record.status == "completed" and record.chosen_policy_id == library["nominal"]
    policy = store.get_policy(record.resulting_policy_id)
    assert policy.parent_id == library["nominal"] and "score" in policy.training["twin"]
    assert replies[-1].mode is Mode.NOMINAL and replies[-1].policy_id == policy.id


def test_the_monitor_rolls_back_when_the_live_plant_does_clearly_worse_than_the_twin_predicts(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _twin_hub(hub_factory, live_exploration=False, max_mpc_plants=0, rehearsal_steps=0,
                    monitor_episodes=1, monitor_tolerance=0.2, finetune_steps=2 * ROLLOUT)
    healthy = hub.get(new_plant_id())
    healthy_loop, healthy_id = leak_fault(healthy)
    healthy_loop.run(BUFFER + 2 * ROLLOUT + 5)

    faulty = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(faulty)
    loop.run(BUFFER + 2)
    gated = faulty._adaptation.gate
    loop.inject(SEVERE)  # the twin does not know of it
    replies = loop.run(2 * ROLLOUT)
    assert hub.flush(timeout=60)

    healthy_monitor = store.get_adaptation(healthy_id).progress["monitor"]
    assert healthy_monitor["episodes"] and healthy_monitor["rollback"] is None
    assert not any(e["clearly_worse"] for e in healthy_monitor["episodes"])

    progress = store.get_adaptation(adaptation_id).progress
    monitor = progress["monitor"]
    rollback = monitor["rollback"]
    assert rollback is not None and rollback["from"] == gated["choice"] == "nominal"
    assert rollback["to"] == progress["gate"]["fallback"]["name"] != "nominal"
    # (episodes under the unknown fault end early: the record keeps the latest 20 only)
    assert len(rollback["live_returns"]) == 1
    assert rollback["live_returns"][0] < 0.8 * rollback["predicted_return"]
    assert monitor["flying"] == rollback["to"] and monitor["episodes"][-1]["flying"] == rollback["to"]
    after = rollback["after_steps"]
    flown = [r for r in replies if r.mode is Mode.ADAPTING]
    assert {r.policy_id for r in flown[after + 1:]} == {rollback["policy_id"]}
    assert {r.policy_id for r in flown[:after - 5]} == {library["nominal"]}


def test_the_runner_caps_its_slots_and_refuses_once_closed() -> None:
    runner = rehearsal_worker.RehearsalRunner(1)
    assert runner.acquire() and not runner.acquire() and runner.running == 1
    runner.release()
    assert runner.acquire()
    runner.release()
    runner.close()
    assert not runner.acquire() and runner.pids == []
    with pytest.raises(ValueError, match="slots must be >= 0"):
        rehearsal_worker.RehearsalRunner(-1)


@pytest.mark.parametrize("field, value", [("rehearsal_wall_s", 0.0), ("rehearsal_steps", -1),
                                          ("max_rehearsals", -1), ("monitor_episodes", -1),
                                          ("monitor_tolerance", float("nan"))])
def test_bad_rehearsal_and_monitor_settings_are_refused(field: str, value: float) -> None:
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match=field):
        Settings(**{field: value})

"""``FTC_REIDENTIFY_EVERY`` and twin learning while a deterministic policy flies (issue 13, point 4).

While a controller flies unchanged on a trusted twin (a rule the gate chose; a PPO policy without live
exploration), the fault is re-identified from the latest N live transitions every K live steps (in
lockstep: inside the step that completes the K-th); an explained fit becomes the twin (the monitor's
prediction is recomputed on it, the twin learning rounds gate on it), an unexplained one is recorded and
the twin kept. Without live exploration, the twin learning rounds also run while the gated PPO policy flies,
and a round's policy takes over when its gate score beats the flying policy's.

As in test_twin_learning.py, the test library's policies are untrained and MPC on the twin beats them, so a
rule flies unless a test adds a bonus to a candidate's gate score. The controller tests take 2-5 s on an
idle core (4-10 times that on the loaded 2-core machine: the gate scores MPC on the twin); the ones over
5 s (MPC's whole episodes on a new twin, the process outside lockstep) are marked slow.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

import service.reuse.identification as identification_module
from library_store import LibraryStore
from service.control.pipeline import LiveWindow, TwinGate, carry_unexcited, twin_changes
from service.control.plant import Mode
from service.reuse.identification import NOMINAL_THETA, PARAMETER_NAMES, Identification, theta_to_fault
from service.reuse.scorers import ScoreResult
from tests.control import BUFFER, ROLLOUT, fly_the_fault, leak_fault, new_plant_id
from tests.control.test_twin_learning import GATE_HORIZON, NO_PPO

#: the rehearsal starts from the nominal policy, as these tests were written (conftest.short_ranking)
pytestmark = pytest.mark.usefixtures("short_ranking")

#: the adaptation pipeline's controller tests run on SQLite only (the store's tests cover both backends)
DATABASE_BACKENDS = ("sqlite",)
#: K of these tests (live steps between re-identifications)
EVERY = 150
#: a leak the buffer never saw, in every tank: injected after the gate, the live window shows it
ANOTHER_LEAK = "leak[0,1,2,3,4,5]@0.002"


def _hub(hub_factory, **overrides: Any):
    values = {"adaptation": "twin", "finetune_steps": 2 * ROLLOUT, "rehearsal_steps": NO_PPO,
              "rehearsal_imitation": False, "seed": 3, "gate_horizon": GATE_HORIZON,
              "twin_learning_rounds": 0, "reidentify_every": EVERY, "monitor_episodes": 100}
    values.update(overrides)
    return hub_factory(**values)


def _bonus(monkeypatch: pytest.MonkeyPatch, bonuses: dict[str, float]) -> None:
    """A candidate whose name is a key of ``bonuses`` gains that much on its gate score."""
    real = TwinGate._score

    def boosted(self: TwinGate, candidates: Any) -> ScoreResult:
        result = real(self, candidates)
        bonus = [bonuses.get(c.name, 0.0) for c in candidates]
        intervals = None if result.intervals is None else [
            (low + b, high + b) for (low, high), b in zip(result.intervals, bonus, strict=True)]
        return ScoreResult(scores=[s + b for s, b in zip(result.scores, bonus, strict=True)],
                           intervals=intervals)

    monkeypatch.setattr(TwinGate, "_score", boosted)


@pytest.fixture
def refits_unexplained(monkeypatch: pytest.MonkeyPatch) -> None:
    """The buffer's identification as it is; every later one (a re-identification) says "unexplained"."""
    real = identification_module.identify
    calls = {"n": 0}

    def identify(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        result = real(*args, **kwargs)
        return result if calls["n"] == 1 else dataclasses.replace(result, explained=False)

    monkeypatch.setattr(identification_module, "identify", identify)


def _identification(theta: np.ndarray, sigma: float, unidentified: tuple[str, ...] = (),
                    samples: np.ndarray | None = None) -> Identification:
    return Identification(
        fault=theta_to_fault(theta), estimate=dict(zip(PARAMETER_NAMES, map(float, theta), strict=True)),
        uncertainty=dict.fromkeys(PARAMETER_NAMES, sigma), unidentified=unidentified, residuals={},
        explained=True, diagnosis_agrees=None,
        samples=np.tile(theta, (8, 1)) if samples is None else samples,
    )


# ------------------------------------------------------------------------------ the stage's parts
def test_the_live_window_keeps_the_latest_transitions() -> None:
    window = LiveWindow(3)
    for i in range(5):
        window.add(np.full(6, i), np.zeros(6), float(i), np.full(6, i + 1), False, 0.0, 0.1)
    buffer = window.buffer()
    assert len(buffer) == 3 and list(buffer.rewards) == [2.0, 3.0, 4.0]
    assert buffer.levels[0, 0] == 2.0 and buffer.next_levels[-1, 0] == 5.0


def test_a_change_is_a_structure_or_a_magnitude_beyond_the_uncertainty() -> None:
    leak = PARAMETER_NAMES.index("leak_1")
    theta = NOMINAL_THETA.copy()
    theta[leak] = 0.005
    current = _identification(theta, 1e-4)
    assert twin_changes(current, _identification(theta + 0.0, 1e-4)) == []
    close = theta.copy()
    close[leak] = 0.005 + 2e-4  # within 3 combined sigmas (4.2e-4)
    assert twin_changes(current, _identification(close, 1e-4)) == []
    far = theta.copy()
    far[leak] = 0.006
    assert twin_changes(current, _identification(far, 1e-4)) == ["leak_1"]
    other = theta.copy()
    other[PARAMETER_NAMES.index("pump_3")] = 0.5  # a new faulty parameter: another structure
    assert twin_changes(current, _identification(other, 1e-4)) == ["pump_3"]
    # what the new window did not excite is no change, whatever its estimate
    assert twin_changes(current, _identification(NOMINAL_THETA, 1e-4, unidentified=("leak_1",))) == []


def test_what_the_window_did_not_excite_is_carried_from_the_current_twin() -> None:
    vmin, leak = PARAMETER_NAMES.index("vmin_2"), PARAMETER_NAMES.index("leak_1")
    theta = NOMINAL_THETA.copy()
    theta[vmin], theta[leak] = 0.3, 0.005
    rng = np.random.default_rng(0)
    samples = np.tile(theta, (8, 1))
    samples[:, vmin] = 0.3 + 0.01 * rng.standard_normal(8)
    current = _identification(theta, 1e-4, unidentified=("vmin_4",), samples=samples)
    fitted = NOMINAL_THETA.copy()
    fitted[leak] = 0.007  # the window saw the leak grow, never the stuck valve (closed valves)
    new = _identification(fitted, 2e-4, unidentified=("vmin_2", "vmin_4"))
    merged, carried = carry_unexcited(new, current)
    assert carried == ["vmin_2"]  # vmin_4 was unidentified in both: it stays so
    assert merged.unidentified == ("vmin_4",)
    assert merged.estimate["vmin_2"] == 0.3 and merged.estimate["leak_1"] == 0.007
    assert merged.uncertainty["vmin_2"] == 1e-4 and merged.uncertainty["leak_1"] == 2e-4
    assert set(merged.samples[:, vmin]) <= set(samples[:, vmin])
    assert np.all(merged.samples[:, leak] == 0.007)
    assert {(c.kind, c.tanks) for c in merged.fault.components} == {("valve_stuck", (2,)), ("leak", (1,))}
    assert twin_changes(current, merged) == ["leak_1"]
    assert carry_unexcited(current, current) == (current, [])


# ------------------------------------------------------------------------------ in the controller
def test_the_twin_is_reidentified_every_k_live_steps_and_recorded(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    # (no monitor: nothing to predict, so a refit is the fit alone, a few seconds)
    hub = _hub(hub_factory, finetune_steps=ROLLOUT, monitor_episodes=0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + ROLLOUT + 5)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    progress = record.progress
    assert record.status == "completed" and progress["gate"]["choice"] == "mpc"
    entries = progress["reidentification"]
    # every K live steps of the budget, the last window of N live transitions (the budget's end: none)
    assert [e["after_steps"] for e in entries] == list(range(EVERY, ROLLOUT, EVERY))
    assert [e["n"] for e in entries] == list(range(1, len(entries) + 1))
    for entry in entries:
        assert entry["window_steps"] == BUFFER and entry["wall_s"] >= entry["fit_wall_s"] > 0
        assert "prediction_s" not in entry
        assert entry["status"] in ("replaced", "kept") and isinstance(entry["explained"], bool)
        assert isinstance(entry["changed"], bool) and "fault" in entry
    # the same fault as the buffer's: it explains the live window, and nothing changed
    assert all(e["explained"] and not e["changed"] for e in entries)
    assert {c["kind"] for e in entries for c in e["fault"]["components"]} == {"leak"}
    assert all(r.flying == "mpc" for r in replies if r.mode is Mode.ADAPTING)
    assert controller.mode is Mode.NOMINAL and controller._adaptation is None


@pytest.mark.slow  # MPC's whole episodes on the new twin: the monitor's prediction and the round's gate
def test_an_explained_new_fit_replaces_the_twin_and_the_monitors_prediction(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _hub(hub_factory, twin_learning_rounds=3, finetune_steps=2 * EVERY + 50)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + 2)
    adaptation = controller._adaptation
    state = adaptation.reidentification
    first_twin, first_prediction = state.twin, adaptation.monitor["predicted_return"]
    learning = adaptation.twin_learner
    first_gate = learning.twin_gate
    loop.inject(ANOTHER_LEAK)  # the plant changes after the gate: the live window shows it
    loop.run(EVERY)
    assert hub.flush(timeout=60)
    entry = store.get_adaptation(adaptation_id).progress["reidentification"][0]
    assert entry["explained"] and entry["changed"] and entry["status"] == "replaced"
    assert "leak_0" in entry["changed_parameters"] and entry["prediction_s"] > 0
    assert state.twin is not first_twin and state.twin.estimate["leak_0"] > 0.001
    # the monitor judges the next episodes against the new twin's prediction
    monitor = controller._adaptation.monitor
    assert entry["predicted_return"] == {"before": first_prediction, "after": monitor["predicted_return"]}
    assert monitor["predicted_return"] != first_prediction
    # the reward uses the new twin's parameters
    assert controller._reward_params == state.twin.fault.apply()
    loop.run(EVERY + 60)
    assert hub.flush(timeout=60)
    progress = store.get_adaptation(adaptation_id).progress
    assert progress["reidentification"][1]["after_steps"] == 2 * EVERY
    # the twin learning rounds after the replacement gate on the new twin: the same rules (the flying MPC
    # among them) scored again on it; those before it, on the first gate's scores
    rounds = progress["twin_learning"]["rounds"]
    before = [r for r in rounds if r["after_steps"] < EVERY]
    after = [r for r in rounds if r["after_steps"] > EVERY]
    assert after, rounds
    assert all(r["rule_score"] == progress["gate"]["scores"]["mpc"] for r in before)
    assert all(r["rule_score"] != progress["gate"]["scores"]["mpc"] for r in after)
    assert learning.twin_gate is not first_gate and learning.twin_gate.identification is not first_twin
    # MPC on the twin plans with the new twin from then on: the rounds' rule, and the MPC that flies
    names = [(rule.name, rule.kind) for rule in learning.twin_gate.rules]
    assert names == [(rule.name, rule.kind) for rule in first_gate.rules]
    new_twin = state.twin.fault.apply()
    for new, old in zip(learning.twin_gate.rules, first_gate.rules, strict=True):
        if new.name == "mpc":
            assert new is not old and old.policy.params != new.policy.params == new_twin
        else:
            assert new is old
    assert progress["reidentification"][0]["mpc_replanned"] is True
    flying = controller._adaptation.rule if controller._adaptation is not None else controller._rule
    assert flying.name == "mpc" and flying.policy.params == new_twin


def test_an_unexplained_fit_is_recorded_and_the_twin_kept(
    store: LibraryStore, library: dict[str, int], hub_factory, refits_unexplained: None
) -> None:
    # (no MPC to fly: what flies unchanged is all valves closed or an untrained policy's action)
    hub = _hub(hub_factory, live_exploration=False, max_mpc_plants=0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + 2)
    adaptation = controller._adaptation
    first_twin, prediction = adaptation.reidentification.twin, adaptation.monitor["predicted_return"]
    reward_params = controller._reward_params
    loop.inject(ANOTHER_LEAK)
    loop.run(2 * EVERY)
    assert hub.flush(timeout=60)
    entries = store.get_adaptation(adaptation_id).progress["reidentification"]
    assert len(entries) == 2
    assert all(not e["explained"] and e["status"] == "kept" and "predicted_return" not in e for e in entries)
    assert adaptation.reidentification.twin is first_twin
    assert adaptation.monitor["predicted_return"] == prediction and controller._reward_params == reward_params


def test_k_zero_never_reidentifies(store: LibraryStore, library: dict[str, int], hub_factory) -> None:
    hub = _hub(hub_factory, reidentify_every=0, live_exploration=False, max_mpc_plants=0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + 2 * EVERY)
    adaptation = controller._adaptation
    assert controller.mode is Mode.ADAPTING and adaptation.tuner is None  # it flies unchanged
    assert adaptation.reidentification is None
    assert hub.flush(timeout=60)
    assert "reidentification" not in store.get_adaptation(adaptation_id).progress


def test_a_policy_fine_tuned_live_is_not_reidentified(
    store: LibraryStore, library: dict[str, int], hub_factory, monkeypatch: pytest.MonkeyPatch
) -> None:
    _bonus(monkeypatch, {"rehearsed nominal": 1e4})  # the gate chooses the rehearsed policy
    hub = _hub(hub_factory, live_exploration=True, max_mpc_plants=0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + 2 * EVERY)
    adaptation = controller._adaptation
    assert adaptation.tuner is not None and adaptation.reidentification is None


# ------------------------------------------------------------ twin learning under a no-explore policy
def test_twin_learning_rounds_run_while_a_no_explore_policy_flies_and_one_takes_over(
    store: LibraryStore, library: dict[str, int], hub_factory, monkeypatch: pytest.MonkeyPatch
) -> None:
    _bonus(monkeypatch, {"rehearsed nominal": 1e4, "nominal, twin round 1": 2e4})
    # (no MPC to fly nor to fall back to: the predictions are cheap)
    hub = _hub(hub_factory, live_exploration=False, twin_learning_rounds=3, finetune_steps=ROLLOUT,
               reidentify_every=2 * EVERY, max_mpc_plants=0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + ROLLOUT + 5)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    progress = record.progress
    learning = progress["twin_learning"]
    assert learning["flying"] == "rehearsed nominal" and learning["rule"] is None
    assert learning["status"] == "took over" and len(learning["rounds"]) == 1
    entry = learning["rounds"][0]
    assert entry["flying"] == "rehearsed nominal" and entry["rule"] is None
    assert entry["twin_score"] > entry["flying_score"] and entry["choice"] == "nominal, twin round 1"
    took = learning["took_over"]
    assert took["from"] == "rehearsed nominal" and took["policy"] == "nominal, twin round 1"
    assert learning["flying_monitor"]["flying"] == "rehearsed nominal"
    assert progress["gate"]["stage"] == "twin learning round 1"
    assert progress["monitor"]["flying"] == "nominal, twin round 1"  # a new monitor for the new policy
    # deterministic actions throughout: no PPO on live data, the policy flew (the rehearsed one's parent)
    flown = [r for r in replies if r.mode is Mode.ADAPTING]
    assert len(flown) == ROLLOUT and all(r.flying == "policy" for r in flown)
    assert {r.policy_id for r in flown} == {library["nominal"]} and progress["updates"] == 0
    assert record.status == "completed"
    policy = store.get_policy(record.resulting_policy_id)
    assert policy.training["twin"]["twin_learning_round"] == 1 and policy.parent_id == library["nominal"]
    # the re-identification went on across the takeover (the monitor of the round's policy updated)
    assert took["after_steps"] < 2 * EVERY
    assert [e["after_steps"] for e in progress["reidentification"]] == [2 * EVERY]
    refit = progress["reidentification"][0]
    assert refit["status"] == "replaced"  # (the same fault: explained)
    assert refit["predicted_return"]["after"] == progress["monitor"]["predicted_return"]


@pytest.mark.slow
def test_a_no_explore_policy_that_stays_better_flies_on_after_the_rounds(
    store: LibraryStore, library: dict[str, int], hub_factory, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the rounds rehearse no PPO: each round's policy is the rehearsed one's weights, without its bonus
    _bonus(monkeypatch, {"rehearsed nominal": 1e4})
    hub = _hub(hub_factory, live_exploration=False, twin_learning_rounds=2, reidentify_every=0,
               finetune_steps=ROLLOUT, max_mpc_plants=0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + ROLLOUT + 5)
    assert hub.flush(timeout=60)
    progress = store.get_adaptation(adaptation_id).progress
    learning = progress["twin_learning"]
    assert learning["status"] == "policy kept" and learning["stopped_by"] == "rounds"
    assert learning["took_over"] is None and [r["round"] for r in learning["rounds"]] == [1, 2]
    assert all(r["twin_score"] < r["flying_score"] for r in learning["rounds"])
    assert progress["gate"]["stage"] == "after rehearsal"
    assert progress["monitor"]["flying"] == "rehearsed nominal"


def test_the_reidentify_setting_is_checked() -> None:
    from pydantic import ValidationError

    from service.settings import Settings

    assert Settings().reidentify_every == 2_000
    assert Settings(reidentify_every=0).reidentify_every == 0
    with pytest.raises(ValidationError, match="reidentify_every"):
        Settings(reidentify_every=-1)



@pytest.mark.slow
def test_outside_lockstep_a_reidentification_runs_in_a_worker_while_the_steps_go_on(
    store: LibraryStore, library: dict[str, int], hub_factory, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading
    import time

    from service.control.pipeline import ReidentifyStage

    release, started = threading.Event(), threading.Event()
    real = ReidentifyStage.run

    def held(self: ReidentifyStage, window: Any, twin: Any) -> Any:
        started.set()
        assert release.wait(120)
        return real(self, window, twin)

    monkeypatch.setattr(ReidentifyStage, "run", held)
    hub = _hub(hub_factory, lockstep=False, rehearsal_steps=0, monitor_episodes=0, finetune_steps=40 * EVERY)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    fly_the_fault(loop, timeout_s=300, pause_s=0.002)
    assert controller.mode is Mode.ADAPTING and controller.flying == "mpc"
    loop.run(EVERY + 10)  # (an episode's first step completes no transition)
    assert started.wait(30), (controller._adaptation.reidentification, controller._adaptation.steps)
    state = controller._adaptation.reidentification
    replies = loop.run(EVERY // 2)  # the steps do not wait for the re-identification
    assert state.running and all(r.mode is Mode.ADAPTING and r.flying == "mpc" for r in replies)
    release.set()
    deadline = time.monotonic() + 120
    while state.running and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not state.running and state.entries and state.entries[0]["after_steps"] == EVERY
    assert state.entries[0]["status"] in ("replaced", "kept")


@pytest.mark.slow
def test_a_restart_while_reidentifying_restarts_the_adaptation_and_the_count(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    plant_id = new_plant_id()
    first_hub = _hub(hub_factory, monitor_episodes=0)
    controller = first_hub.get(plant_id)
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + EVERY + 20)
    assert [e["after_steps"] for e in controller._adaptation.reidentification.entries] == [EVERY]
    first_hub.close()
    assert store.get_adaptation(adaptation_id).progress["reidentification"][0]["after_steps"] == EVERY

    hub = _hub(hub_factory, monitor_episodes=0)
    resumed = hub.get(plant_id, create=False)
    assert resumed.mode is Mode.BUFFERING and resumed.adaptation_id == adaptation_id
    assert resumed._adaptation.reidentification is None
    loop.controller = resumed
    loop.run(BUFFER + EVERY + 20)  # a new buffer, a new gate, then K live steps again
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.progress["restarts"] == 1
    assert [(e["n"], e["after_steps"]) for e in record.progress["reidentification"]] == [(1, EVERY)]

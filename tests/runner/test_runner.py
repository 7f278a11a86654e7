"""The runner against a real HTTP/WebSocket server (a small protocol-speaking app, see fake_controller)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from simulator.env import FuelTanksEnv
from simulator.faults import CATALOGUE
from simulator.runner import (
    FALLBACK_VALVES,
    ControllerRejectedError,
    PlantRunner,
    RunnerConfig,
    phase_summary,
    run_plants,
)
from simulator.scenario import parse_scenario
from simulator.telemetry import StepRecord, TelemetryWriter, csv_columns, plot_run, read_telemetry
from tests.runner.fake_controller import KEY, VALVES, FakeServer


@pytest.fixture
def server() -> Iterator[FakeServer]:
    fake = FakeServer()
    fake.start()
    yield fake
    fake.stop()


def config(server: FakeServer, **overrides: object) -> RunnerConfig:
    settings: dict = {
        "controller_url": server.url,
        "api_key": KEY,
        "deadline_s": 2.0,
        "backoff_initial_s": 0.05,
        "backoff_max_s": 0.2,
    }
    settings.update(overrides)
    return RunnerConfig(**settings)


LEAK = parse_scenario(
    {
        "name": "leak",
        "seed": 4,
        "steps": 400,
        "events": [{"step": 40, "fault": 9, "diagnosis": {"delay": 5}}],
    }
)


@pytest.mark.parametrize("transport", ["http", "ws"])
def test_steps_apply_the_controllers_valves_and_play_the_scenario(
    server: FakeServer, transport: str, tmp_path: Path
) -> None:
    with TelemetryWriter(tmp_path / "run.csv") as telemetry:
        result = PlantRunner(LEAK, "p1", config(server, transport=transport), telemetry=telemetry).run()

    assert result.steps == 400 and result.fallback_steps == 0
    assert all(record.valves == tuple(VALVES) for record in result.records)
    # the fault went into the plant at step 40, the diagnosis to the controller 5 steps later
    assert result.fault_steps == [40] and result.diagnosis_steps == [45]
    assert [r.fault_active for r in result.records[39:41]] == [False, True]
    (event,) = server.state.faults
    assert event["diagnosis"] == {"kind": "leak", "tanks": [0], "magnitude": pytest.approx(0.005)}
    # the controller's modes come back in the records, and its return to nominal ends the adaptation
    modes = [r.mode for r in result.records]
    assert {"buffering", "adapting"} <= set(modes) and modes[-1] == "nominal"
    assert result.adaptation_done_step is not None and result.adaptation_done_step > 45
    # every step's measurement reached the controller, in order, with the episode boundary flagged
    messages = [m for m in server.state.steps if m["plant_id"] == "p1"]
    seqs = [m["seq"] for m in messages]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert sum(m["truncated"] or m["terminated"] for m in messages) == len(result.episodes)
    # telemetry: one row per step with the reward the environment computed
    rows = read_telemetry(tmp_path / "run.csv")
    assert list(rows[0]) == csv_columns() and len(rows) == 400
    assert float(rows[10]["reward"]) == pytest.approx(result.records[10].reward)


def test_plant_replays_the_same_physics_as_the_environment(server: FakeServer) -> None:
    """The runner's levels are what FuelTanksEnv gives for the same seed, fault and valves."""
    result = PlantRunner(LEAK, "p1", config(server)).run()
    env = FuelTanksEnv()
    levels, _ = env.reset(seed=4)
    first_episode = [r for r in result.records if r.episode == 0]
    for record in first_episode:
        if record.step == 40:
            env.inject_fault(CATALOGUE[9])
        levels, reward, *_ = env.step(np.asarray(record.valves, dtype=np.int8))
        np.testing.assert_allclose(record.levels, levels, atol=1e-12)
        assert record.reward == pytest.approx(float(reward), abs=1e-12)


def test_episodes_summary_splits_before_and_after_the_fault(server: FakeServer) -> None:
    scenario = parse_scenario({"episodes": 3, "seed": 1, "events": [{"step": 100, "fault": 12}]})
    result = PlantRunner(scenario, "p1", config(server)).run()
    assert [e.phase for e in result.episodes] == ["fault onset", "after fault", "after fault"]
    assert sum(e.steps for e in result.episodes) == result.steps
    assert [e.first_step for e in result.episodes[1:]] == [e.last_step + 1 for e in result.episodes[:-1]]


def test_fault_at_an_episode_start_and_the_phases_of_the_story(server: FakeServer) -> None:
    """Whole episodes before the fault, under it until the adaptation ends, and after it."""
    server.state.buffer_steps, server.state.adapt_steps = 30, 100
    scenario = parse_scenario({"episodes": 5, "seed": 1, "events": [{"episode": 1, "fault": 9}]})
    result = PlantRunner(scenario, "p1", config(server)).run()
    onset = result.episodes[1].first_step
    assert result.fault_steps == [onset] and result.diagnosis_steps == [onset]
    assert [e.phase for e in result.episodes[:3]] == ["before fault", "after fault", "after fault"]
    done = result.adaptation_done_step
    assert done is not None
    phases = phase_summary(result)
    before = phases["before fault"]
    assert before.episodes == 1 and before.mean_return == pytest.approx(result.episodes[0].episode_return)
    first = result.episodes[0]
    assert before.mean_reward == pytest.approx(first.episode_return / first.steps)
    after = [e for e in result.episodes if e.first_step >= done]
    assert phases["after adaptation"].episodes == len(after) >= 1
    during = [e for e in result.episodes if e.first_step >= onset and e.last_step < done]
    assert phases["right after fault"].episodes == len(during)


def test_after_adaptation_runs_whole_episodes_past_the_adaptation(server: FakeServer) -> None:
    scenario = parse_scenario(
        {"after_adaptation": {"episodes": 1, "max_steps": 5000}, "events": [{"step": 10, "fault": 9}]}
    )
    result = PlantRunner(scenario, "p1", config(server)).run()
    done = result.adaptation_done_step
    assert done is not None
    done_episode = result.records[done].episode
    assert result.records[-1].episode == done_episode + 1
    assert result.records[-1].terminated or result.records[-1].truncated


def test_controller_stopped_mid_run_fallback_then_reconnect(server: FakeServer) -> None:
    """The controller goes away at step 60 and comes back later: fallback steps, then control again."""
    restarted = threading.Event()

    def outage(record: StepRecord) -> None:
        if record.step == 60:
            server.stop()  # synchronous: the next step finds nobody listening
            timer = threading.Timer(0.8, lambda: (server.start(), restarted.set()))
            timer.start()

    scenario = parse_scenario({"steps": 300, "seed": 2})
    runner = PlantRunner(scenario, "p1", config(server), on_step=outage)
    result = runner.run()

    assert restarted.is_set()
    assert result.steps == 300
    fallback = [r for r in result.records if r.fallback]
    assert fallback, "the outage should have produced fallback steps"
    assert all(r.valves == FALLBACK_VALVES and r.mode == "fallback" for r in fallback)
    # what flew: the fallback, else (the fake sends no flying, as an older controller) the policy it named
    assert all(r.flying == "fallback" for r in fallback)
    assert all(r.flying == "policy" for r in result.records if not r.fallback)
    assert fallback[0].step == 61
    assert result.fallback_steps == len(fallback)
    assert result.reconnects == 1
    # after the controller is back, the controller's valves apply again until the end
    assert not result.records[-1].fallback and result.records[-1].valves == tuple(VALVES)


def test_realtime_pace_is_kept_on_the_fallback(server: FakeServer) -> None:
    """With pacing, an absent controller does not stall the plant: each step falls back and time moves on."""
    server.stop()
    scenario = parse_scenario({"steps": 5})
    result = PlantRunner(scenario, "p1", config(server, realtime=50.0, deadline_s=0.5)).run()
    assert result.steps == 5 and result.fallback_steps == 5
    server.start()


def test_wrong_key_stops_the_run_with_a_clear_error(server: FakeServer) -> None:
    with pytest.raises(ControllerRejectedError, match="401.*API key"):
        PlantRunner(LEAK, "p1", config(server, api_key="nope")).run()
    with pytest.raises(ControllerRejectedError, match="API key"):
        PlantRunner(LEAK, "p1", config(server, api_key="nope", transport="ws")).run()


def test_several_plants_from_one_command(server: FakeServer, tmp_path: Path) -> None:
    scenario = parse_scenario({"steps": 120, "seed": 10, "events": [{"step": 30, "fault": 10}]})
    with TelemetryWriter(tmp_path / "fleet.csv") as telemetry:
        results = run_plants(scenario, ["a", "b", "c"], config(server), telemetry=telemetry)
    assert [r.plant_id for r in results] == ["a", "b", "c"]
    assert all(r.steps == 120 for r in results)
    # seeded apart: the plants start from different levels
    assert len({r.records[0].levels for r in results}) == 3
    rows = read_telemetry(tmp_path / "fleet.csv")
    assert sorted({row["plant_id"] for row in rows}) == ["a", "b", "c"] and len(rows) == 360
    assert {event["plant_id"] for event in server.state.faults} == {"a", "b", "c"}
    figure = plot_run([record for r in results for record in r.records], tmp_path / "fleet.png")
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="transport"):
        RunnerConfig(controller_url="http://x", transport="udp")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="realtime"):
        RunnerConfig(controller_url="http://x", realtime=-1)
    with pytest.raises(ValueError, match="controller URL"):
        RunnerConfig(controller_url="localhost:8000")


def test_a_diagnosis_of_several_components_is_sent_as_components(server: FakeServer) -> None:
    two = [
        {"kind": "leak", "tanks": [2], "magnitude": 0.004},
        {"kind": "valve_stuck", "tanks": [1], "magnitude": 0.5},
    ]
    scenario = parse_scenario(
        {
            "seed": 1,
            "steps": 30,
            "events": [
                {"step": 5, "fault": two, "diagnosis": {"delay": 2}},  # the true fault
                {"step": 10, "fault": two, "diagnosis": {"fault": "leaks-2"}},  # one component, the old form
            ],
        }
    )
    PlantRunner(scenario, "p1", config(server)).run()
    first, second = (event["diagnosis"] for event in server.state.faults)
    assert first == {
        "components": [
            {"kind": "valve_stuck", "tanks": [1], "magnitude": 0.5},
            {"kind": "leak", "tanks": [2], "magnitude": 0.004},
        ]
    }
    assert second == {"kind": "leak", "tanks": [1], "magnitude": 0.005}

"""Telemetry CSV: it rebuilds every transition of a run, and its reader refuses what it cannot rebuild."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from service.commands.simulate import run_standalone
from simulator.env import FuelTanksEnv
from simulator.runner import PlantRunner, RunnerConfig
from simulator.scenario import parse_scenario
from simulator.telemetry import (
    EXTRA_MODE_COLOURS,
    MODE_COLOURS,
    StepRecord,
    TelemetryError,
    TelemetryWriter,
    mode_colours,
    plot_run,
    read_telemetry,
    read_transitions,
    row_flying,
)
from tests.runner.fake_controller import KEY, FakeServer


@pytest.fixture
def server() -> Iterator[FakeServer]:
    fake = FakeServer()
    fake.start()
    yield fake
    fake.stop()


def _standalone_csv(path: Path, **kwargs: object) -> list:
    with TelemetryWriter(path) as writer:
        return run_standalone(telemetry=writer, **kwargs)  # type: ignore[arg-type]


def test_standalone_csv_rebuilds_every_transition_of_the_env(tmp_path: Path) -> None:
    summaries = _standalone_csv(tmp_path / "run.csv", fault=9, episodes=3, actions="random", seed=4)
    got = read_transitions(tmp_path / "run.csv")
    steps = sum(s.steps for s in summaries)
    assert len(got) == steps and got.steps.tolist() == list(range(steps))
    # replay the env's own trajectory: each episode's first transition starts at its reset levels
    env = FuelTanksEnv(fault=9)
    row = 0
    for episode, summary in enumerate(summaries):
        levels, _ = env.reset(seed=4 + episode)
        np.testing.assert_array_equal(got.levels[row], levels)
        for valves in summary.valves:
            next_levels, reward, terminated, truncated, info = env.step(valves)
            np.testing.assert_array_equal(got.levels[row], levels)
            np.testing.assert_array_equal(got.valves[row], valves)
            np.testing.assert_array_equal(got.next_levels[row], next_levels)  # full precision in the CSV
            assert got.rewards[row] == reward and got.supplied[row] == info["supplied"]
            assert got.dones[row] == float(terminated or truncated)
            assert got.episodes[row] == episode
            levels, row = next_levels, row + 1
    # noise-free: the true levels are the readings
    assert got.true_levels is not None and got.true_next_levels is not None
    np.testing.assert_array_equal(got.true_levels, got.levels)


def test_noisy_csv_holds_readings_and_true_levels(tmp_path: Path) -> None:
    sigma = 0.002
    (summary,) = _standalone_csv(tmp_path / "noisy.csv", fault=9, actions="open", seed=1, sensor_noise=sigma)
    got = read_transitions(tmp_path / "noisy.csv")
    np.testing.assert_array_equal(got.levels, summary.levels[:-1])
    np.testing.assert_array_equal(got.next_levels, summary.levels[1:])
    np.testing.assert_array_equal(got.true_levels, summary.true_levels[:-1])
    np.testing.assert_array_equal(got.true_next_levels, summary.true_levels[1:])
    assert 0.5 * sigma < np.std(got.next_levels - got.true_next_levels) < 1.5 * sigma
    # the chain of readings: what the plant read after a step is what the next step starts from
    np.testing.assert_array_equal(got.levels[1:], got.next_levels[:-1])


def test_runner_csv_sends_and_records_the_readings(server: FakeServer, tmp_path: Path) -> None:
    scenario = parse_scenario(
        {"seed": 2, "steps": 260, "sensor_noise": 0.003, "events": [{"step": 20, "fault": 9}]}
    )
    config = RunnerConfig(controller_url=server.url, api_key=KEY, deadline_s=2.0)
    with TelemetryWriter(tmp_path / "run.csv") as telemetry:
        result = PlantRunner(scenario, "p1", config, telemetry=telemetry).run()
    got = read_transitions(tmp_path / "run.csv", plant_id="p1")
    assert len(got) == 260 and len(result.episodes) >= 1  # crosses an episode boundary
    messages = [m for m in server.state.steps if m["plant_id"] == "p1"]
    # each step's valves were computed from the message whose levels are the transition's start, and
    # after an episode's end one more message reports the final levels
    sent = [m["levels"] for m in messages if not (m["terminated"] or m["truncated"])]
    np.testing.assert_array_equal(np.array(sent[:260]), got.levels)
    assert got.true_levels is not None and not np.array_equal(got.levels, got.true_levels)
    assert np.abs(got.next_levels - got.true_next_levels).max() < 0.03
    # replay: the true levels follow the plant under the recorded valves
    env = FuelTanksEnv()
    env.reset(options={"levels": got.true_levels[0]})
    for k in range(60):
        if k == 20:
            env.inject_fault(9)
        _, reward, *_ , info = env.step(got.valves[k].astype(np.int8))
        np.testing.assert_array_equal(info["true_levels"], got.true_next_levels[k])
        assert reward == got.rewards[k]


def _without_column(source: Path, target: Path, column: str) -> Path:
    """``source`` as a CSV written before ``column`` existed: the same rows, that column left out."""
    rows = read_telemetry(source)
    with target.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=[name for name in rows[0] if name != column])
        writer.writeheader()
        writer.writerows({name: value for name, value in row.items() if name != column} for row in rows)
    return target


@pytest.mark.parametrize("send_flying", [True, False], ids=["flying-sent", "older-controller"])
def test_flying_column_says_what_flew_and_old_csvs_still_read(
    server: FakeServer, tmp_path: Path, send_flying: bool
) -> None:
    server.state.rule, server.state.send_flying = "mpc", send_flying
    scenario = parse_scenario(
        {"seed": 2, "steps": 120, "events": [{"step": 10, "fault": 9, "diagnosis": {"delay": 2}}]}
    )
    config = RunnerConfig(controller_url=server.url, api_key=KEY, deadline_s=2.0)
    path = tmp_path / "run.csv"
    with TelemetryWriter(path) as telemetry:
        result = PlantRunner(scenario, "p1", config, telemetry=telemetry).run()
    rows = read_telemetry(path)
    header = list(rows[0])
    assert header[header.index("policy_id") + 1] == "flying"
    # the rule flies the adapting steps (no policy id): named when the controller says so, else unknown
    rule = "mpc" if send_flying else ""
    seen = {(row["mode"], row["policy_id"], row["flying"]) for row in rows}
    assert seen == {("nominal", "1", "policy"), ("buffering", "1", "policy"), ("adapting", "", rule),
                    ("nominal", "2", "policy")}
    assert [record.flying for record in result.records] == [row["flying"] for row in rows]
    assert [row_flying(row) for row in rows] == [row["flying"] for row in rows]

    # the same run as a CSV written before the column: it reads as before, flying inferred
    old = _without_column(path, tmp_path / "old.csv", "flying")
    assert "flying" not in read_telemetry(old)[0]
    new_transitions, old_transitions = read_transitions(path), read_transitions(old)
    for name in ("steps", "levels", "valves", "next_levels", "rewards", "dones", "true_next_levels"):
        np.testing.assert_array_equal(getattr(old_transitions, name), getattr(new_transitions, name))
    inferred = [row_flying(row) for row in read_telemetry(old)]
    assert inferred == [("policy" if row["policy_id"] else "") for row in rows]
    assert inferred.count("") == sum(row["mode"] == "adapting" for row in rows) > 0


def test_step_range_and_plants(tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    _standalone_csv(path, fault=13, episodes=2, actions="random", seed=0)
    whole = read_transitions(path)
    part = read_transitions(path, from_step=10, to_step=110)
    assert part.steps.tolist() == list(range(10, 110))
    np.testing.assert_array_equal(part.levels, whole.levels[10:110])
    with pytest.raises(TelemetryError, match=r"no steps of plant 'standalone' in \[50, 50\)"):
        read_transitions(path, from_step=50, to_step=50)
    # two plants in one file: the reader wants to be told which, and names them
    rows = read_telemetry(path)
    fleet = tmp_path / "fleet.csv"
    with fleet.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow(row)
            writer.writerow({**row, "plant_id": "b"})
    with pytest.raises(TelemetryError, match=r"several plants \(standalone, b\)"):
        read_transitions(fleet)
    np.testing.assert_array_equal(read_transitions(fleet, plant_id="b").next_levels, whole.next_levels)
    with pytest.raises(TelemetryError, match="no plant 'c'; the file holds standalone, b"):
        read_transitions(fleet, plant_id="c")


def test_reader_refuses_what_cannot_be_rebuilt(tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    _standalone_csv(path, fault=9, actions="closed", seed=0)
    rows = read_telemetry(path)
    columns = list(rows[0])

    def write(name: str, kept: list[dict], fieldnames: list[str] = columns) -> Path:
        out = tmp_path / name
        with out.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fieldnames, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(kept)
        return out

    gap = write("gap.csv", rows[:30] + rows[31:])
    with pytest.raises(TelemetryError, match="step 31 of plant 'standalone' follows a missing row"):
        read_transitions(gap)
    assert len(read_transitions(gap, to_step=30)) == 30  # the part before the gap is whole
    old = write("old.csv", rows, [c for c in columns if not c.startswith("reset_")])
    with pytest.raises(TelemetryError, match="no reset_level"):
        read_transitions(old)
    with pytest.raises(TelemetryError, match="missing columns"):
        read_transitions(write("bare.csv", rows, ["plant_id", "step"]))
    with pytest.raises(TelemetryError, match="cannot read"):
        read_transitions(tmp_path / "absent.csv")


def _record(step: int, mode: str) -> StepRecord:
    return StepRecord(
        plant_id="p", step=step, episode=0, t=step, levels=(0.5,) * 6, valves=(0,) * 6, reward=2.0,
        components={}, supplied=0.02, terminated=False, truncated=False, mode=mode, policy_id=None,
        fault="", fault_active=False, diagnosed=False, fallback=False, latency_ms=None,
    )


def test_figure_shades_the_identifying_mode_and_modes_it_does_not_know(tmp_path: Path) -> None:
    modes = ["nominal", "buffering", "identifying", "rehearsing", "ranking", "vetting", "adapting"]
    colours = mode_colours(modes)
    assert colours["identifying"] == MODE_COLOURS["identifying"]
    assert colours["rehearsing"] == EXTRA_MODE_COLOURS[0] and colours["vetting"] == EXTRA_MODE_COLOURS[1]
    assert len(set(colours.values())) == len(modes)
    records = [_record(step, modes[step // 10]) for step in range(70)]
    figure = plot_run(records, tmp_path / "modes.png")
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_flight_command_takes_the_sensor_noise_over_the_scenarios(server: FakeServer, tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from service.commands.simulate import register

    app = typer.Typer()
    register(app)
    app.command("noop", hidden=True)(lambda: None)
    scenario = tmp_path / "quiet.yaml"
    scenario.write_text("name: quiet\nseed: 1\nsteps: 120\nsensor_noise: 0.0\n")
    out = tmp_path / "flight.csv"
    flight = ["simulate", "--controller", server.url, "--plant-id", "p1", "--scenario", str(scenario),
              "--telemetry", str(out)]
    key = {"FTC_API_KEY": KEY}  # the key from the environment, as a user should pass it
    result = CliRunner().invoke(app, [*flight, "--sensor-noise", "0.004"], env=key)
    assert result.exit_code == 0, result.output
    assert "sensor noise 0.004 m" in result.output.splitlines()[0]
    got = read_transitions(out)
    assert len(got) == 120
    assert 0.003 < np.std(got.next_levels - got.true_next_levels) < 0.005
    # without the option the scenario's own (none) holds
    result = CliRunner().invoke(app, flight, env=key)
    assert result.exit_code == 0, result.output
    got = read_transitions(out)
    np.testing.assert_array_equal(got.next_levels, got.true_next_levels)

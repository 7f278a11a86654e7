"""Scenario files: what users write is read as they meant it, and mistakes are named by field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from simulator.faults import CATALOGUE, parse_fault
from simulator.scenario import ScenarioError, load_scenario, parse_scenario, resolve_fault

REPO = Path(__file__).resolve().parents[2]


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_yaml_scenario_with_fault_and_delayed_diagnosis(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "s.yaml",
        """
name: leak
seed: 3
episodes: 2
events:
  - step: 120
    fault: 9
    diagnosis: {delay: 7}
""",
    )
    scenario = load_scenario(path)
    event = scenario.events[0]
    assert scenario.episodes == 2 and scenario.seed == 3
    assert event.resolved_fault().name == CATALOGUE[9].name
    assert event.step == 120 and event.diagnosis_delay() == 7
    assert event.diagnosed_fault() == CATALOGUE[9]


def test_json_scenario_with_never_and_wrong_diagnosis(tmp_path: Path) -> None:
    document = {
        "steps": 500,
        "events": [
            {"step": 10, "fault": CATALOGUE[10].name, "diagnosis": "never"},
            {
                "step": 20,
                "fault": {"kind": "leak", "tanks": [4], "magnitude": 0.005},
                "diagnosis": {"delay": 0, "fault": 13},
            },
            {"step": 30, "fault": 12, "diagnosis": {"anonymous": True}},
        ],
    }
    scenario = load_scenario(write(tmp_path, "s.json", json.dumps(document)))
    never, wrong, anonymous = scenario.events
    assert never.diagnosis_delay() is None and never.diagnosed_fault() is None
    assert wrong.diagnosed_fault() == CATALOGUE[13]
    assert wrong.resolved_fault().key == CATALOGUE[11].key
    assert anonymous.diagnosis_delay() == 0 and anonymous.diagnosed_fault() is None


@pytest.mark.parametrize(
    ("text", "index"),
    [
        ("leak in tank 0", 9),
        ("Leak in tank 5", 12),
        ("pumps 2 and 3 at 10 %", 15),
        ("valves 1 and 3 stuck at 50 %", 5),
    ],
)
def test_faults_described_in_words(text: str, index: int) -> None:
    assert resolve_fault(text).key == CATALOGUE[index].key


@pytest.mark.parametrize(
    ("document", "field"),
    [
        ({"episodes": 0}, "episodes"),
        ({"episodes": 1, "events": [{"step": -1, "fault": 9}]}, "events.0.step"),
        ({"episodes": 1, "events": [{"step": 5, "fault": "no such fault"}]}, "events.0.fault"),
        ({"episodes": 1, "events": [{"step": 5, "fault": 99}]}, "events.0.fault"),
        (
            {"episodes": 1, "events": [{"step": 5, "fault": 9, "diagnosis": {"delay": -2}}]},
            "events.0.diagnosis.delay",
        ),
        ({"episodes": 1, "events": [{"step": 5, "fault": 9, "diagnosis": "later"}]}, "events.0.diagnosis"),
        ({"episodes": 1, "events": [{"step": 5, "fault": 9, "when": 3}]}, "events.0.when"),
        ({"episodes": 1, "initial_levels": [0.5] * 5}, "initial_levels"),
        ({"episodes": 1, "initial_levels": [0.5] * 5 + [1.5]}, "initial_levels"),
        ({"episodes": 1, "plants": ["a", "a"]}, "plants"),
        ({"episods": 1}, "episods"),
    ],
)
def test_bad_fields_are_named(document: dict, field: str) -> None:
    with pytest.raises(ScenarioError) as caught:
        parse_scenario(document, source="bad.yaml")
    message = str(caught.value)
    assert message.startswith("bad.yaml")
    assert field in caught.value.fields, message
    assert f"{field}:" in message


def test_fault_at_the_start_of_an_episode() -> None:
    scenario = parse_scenario({"episodes": 3, "events": [{"episode": 1, "fault": "leak in tank 4"}]})
    (event,) = scenario.events
    assert event.step is None and event.episode == 1 and event.resolved_fault() == CATALOGUE[11]


def test_fault_time_must_be_given_once() -> None:
    with pytest.raises(ScenarioError, match="exactly one of 'step' and 'episode'") as caught:
        parse_scenario({"episodes": 3, "events": [{"step": 5, "episode": 1, "fault": 9}]})
    assert caught.value.fields == ["events.0"]
    with pytest.raises(ScenarioError, match="exactly one of 'step' and 'episode'"):
        parse_scenario({"episodes": 3, "events": [{"fault": 9}]})


def test_diagnosis_may_name_several_components_in_any_fault_form() -> None:
    two = [
        {"kind": "leak", "tanks": [0], "magnitude": 0.005},
        {"kind": "pump", "tanks": [3], "magnitude": 0.1},
    ]
    # the true (injected) fault of two components is the diagnosis by default
    (event,) = parse_scenario({"episodes": 1, "events": [{"step": 1, "fault": two}]}).events
    assert event.diagnosed_fault() == parse_fault(two)
    # a wrong diagnosis in the {"components": [...]} form, or as a catalogue name, parses too
    wrong = {"components": [{"kind": "valve_stuck", "tanks": [1, 4], "magnitude": 0.25}, two[1]]}
    (event,) = parse_scenario(
        {"episodes": 1, "events": [{"step": 1, "fault": two, "diagnosis": {"fault": wrong}}]}
    ).events
    assert {c.kind for c in event.diagnosed_fault().components} == {"valve_stuck", "pump"}
    (event,) = parse_scenario(
        {"episodes": 1, "events": [{"step": 1, "fault": two, "diagnosis": {"fault": "valves25-1"}}]}
    ).events
    assert event.diagnosed_fault().name == "valves25-1"


def test_diagnosis_must_name_a_component() -> None:
    with pytest.raises(ScenarioError, match="at least one fault component") as caught:
        parse_scenario({"episodes": 1, "events": [{"step": 1, "fault": 9, "diagnosis": {"fault": 0}}]})
    assert caught.value.fields == ["events.0"]
    # the nominal plant injected, never diagnosed, is fine
    parse_scenario({"episodes": 1, "events": [{"step": 1, "fault": 0, "diagnosis": "never"}]})


def test_sensor_noise_field() -> None:
    assert parse_scenario({"episodes": 1}).sensor_noise == 0.0
    assert parse_scenario({"episodes": 1, "sensor_noise": 0.002}).sensor_noise == 0.002
    for bad in (-0.1, float("inf"), "loud"):
        with pytest.raises(ScenarioError) as caught:
            parse_scenario({"episodes": 1, "sensor_noise": bad})
        assert caught.value.fields == ["sensor_noise"]


def test_length_must_be_given_once() -> None:
    with pytest.raises(ScenarioError, match="exactly one of 'episodes', 'steps' or 'after_adaptation'"):
        parse_scenario({"episodes": 2, "steps": 100})
    with pytest.raises(ScenarioError, match="exactly one"):
        parse_scenario({"events": []})


def test_event_after_the_end_is_rejected() -> None:
    with pytest.raises(ScenarioError, match=r"events\.0\.step"):
        parse_scenario({"steps": 100, "events": [{"step": 100, "fault": 9}]})


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.yaml")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(write(tmp_path, "broken.yaml", "events: [\n"))
    with pytest.raises(ScenarioError, match="mapping"):
        load_scenario(write(tmp_path, "list.yaml", "- 1\n- 2\n"))


def test_shipped_scenarios_are_valid() -> None:
    files = sorted((REPO / "scenarios").glob("*.y*ml")) + sorted((REPO / "scenarios").glob("*.json"))
    assert files, "scenarios/ should hold example scenarios"
    for path in files:
        load_scenario(path)


def test_simulate_command_names_the_bad_field(tmp_path: Path) -> None:
    """``ftc simulate --controller ... --scenario bad.yaml`` exits 2 with the field in its message."""
    from typer.testing import CliRunner

    from service import cli

    if not any(command.name == "simulate" for command in cli.app.registered_commands):
        cli._build()
    bad = write(
        tmp_path, "bad.yaml", "episodes: 2\nevents:\n  - step: 5\n    fault: 9\n    diagnosis: {delay: -1}\n"
    )
    result = CliRunner().invoke(
        cli.app, ["simulate", "--controller", "http://127.0.0.1:9", "--plant-id", "p", "--scenario", str(bad)]
    )
    assert result.exit_code == 2
    assert "events.0.diagnosis.delay" in result.output

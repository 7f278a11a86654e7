"""``ftc identify`` end to end: a CSV from ``ftc simulate --telemetry`` in, the identified fault out."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from service.commands import identify, simulate
from simulator.faults import parse_fault
from simulator.telemetry import read_telemetry

app = typer.Typer()
simulate.register(app)
identify.register(app)


def _simulate(tmp_path: Path, *options: str) -> Path:
    out = tmp_path / "run.csv"
    result = CliRunner().invoke(app, ["simulate", *options, "--telemetry", str(out)])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def leak_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _simulate(tmp_path_factory.mktemp("leak"), "--fault", "leaks-1", "--episodes", "2", "--seed", "1")


def test_json_names_the_leak_in_the_right_tank(leak_csv: Path) -> None:
    result = CliRunner().invoke(app, ["identify", "--telemetry", str(leak_csv), "--json"])
    assert result.exit_code == 0, result.output
    answer = json.loads(result.output)
    keys = ["fault", "uncertainty", "unidentified", "residuals", "explained", "diagnosis_agrees"]
    assert list(answer) == keys
    (component,) = answer["fault"]["components"]
    assert component["kind"] == "leak" and component["tanks"] == [0]
    assert component["magnitude"] == pytest.approx(0.005, rel=0.02)
    assert parse_fault(answer["fault"]).key == parse_fault(component).key  # the form --fault takes
    assert answer["explained"] is True and answer["diagnosis_agrees"] is None
    assert answer["residuals"]["nominal"] > 10 * answer["residuals"]["identified"]
    # closed valves all along: no valve was excited, so none is guessed
    assert {f"vmin_{i}" for i in range(6)} <= set(answer["unidentified"])
    assert set(answer["uncertainty"]) >= {"leak_0", "pump_1"}


def test_a_diagnosis_the_data_contradicts_is_reported(leak_csv: Path) -> None:
    wrong = '{"kind": "leak", "tanks": [1], "magnitude": 0.005}'
    result = CliRunner().invoke(
        app, ["identify", "--telemetry", str(leak_csv), "--diagnosis", wrong, "--from-step", "0",
              "--to-step", "150", "--json"]
    )
    assert result.exit_code == 0, result.output
    answer = json.loads(result.output)
    assert answer["diagnosis_agrees"] is False
    assert [c["tanks"] for c in answer["fault"]["components"]] == [[0]]
    words = ["--diagnosis", "leak in tank 0"]  # a catalogue fault in words, as in scenario files
    table = CliRunner().invoke(app, ["identify", "--telemetry", str(leak_csv), *words])
    assert table.exit_code == 0, table.output
    assert "identified fault: leak 0.005" in table.output and "agrees with the data" in table.output
    assert "plant standalone: steps 0-" in table.output and "unidentified" in table.output


def test_noisy_readings_with_the_noise_level(tmp_path: Path) -> None:
    noisy = _simulate(tmp_path, "--fault", "pumps-2", "--actions", "random", "--sensor-noise", "0.002")
    arguments = ["identify", "--telemetry", str(noisy), "--sensor-noise", "0.002", "--json"]
    result = CliRunner().invoke(app, arguments)
    assert result.exit_code == 0, result.output
    answer = json.loads(result.output)
    assert answer["explained"] is True
    pumps = [c for c in answer["fault"]["components"] if c["kind"] == "pump"]
    assert [c["tanks"] for c in pumps] == [[2]]


def _one_error(arguments: list[str]) -> str:
    result = CliRunner().invoke(app, ["identify", *arguments])
    assert result.exit_code == 2, result.output
    (line,) = result.output.strip().splitlines()
    return line


def test_bad_input_is_one_line_and_exit_2(leak_csv: Path, tmp_path: Path) -> None:
    assert "cannot read" in _one_error(["--telemetry", str(tmp_path / "absent.csv")])
    assert "--diagnosis" in _one_error(["--telemetry", str(leak_csv), "--diagnosis", '{"kind": "leak"'])
    assert "no plant 'p2'" in _one_error(["--telemetry", str(leak_csv), "--plant-id", "p2"])
    assert "no steps" in _one_error(["--telemetry", str(leak_csv), "--from-step", "40", "--to-step", "40"])
    rows = read_telemetry(leak_csv)
    fleet = tmp_path / "fleet.csv"
    with fleet.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows + [{**row, "plant_id": "p2"} for row in rows])
    assert "several plants (standalone, p2)" in _one_error(["--telemetry", str(fleet)])


def test_a_csv_written_before_the_flying_column_identifies_the_same(leak_csv: Path, tmp_path: Path) -> None:
    rows = read_telemetry(leak_csv)
    assert "flying" in rows[0]
    old = tmp_path / "old.csv"
    with old.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[name for name in rows[0] if name != "flying"])
        writer.writeheader()
        writer.writerows({name: value for name, value in row.items() if name != "flying"} for row in rows)
    arguments = ["--to-step", "150", "--diagnosis", "leak in tank 0", "--json"]
    new_answer = CliRunner().invoke(app, ["identify", "--telemetry", str(leak_csv), *arguments])
    old_answer = CliRunner().invoke(app, ["identify", "--telemetry", str(old), *arguments])
    assert new_answer.exit_code == 0 and old_answer.exit_code == 0, old_answer.output
    assert json.loads(old_answer.output) == json.loads(new_answer.output)
    assert json.loads(old_answer.output)["diagnosis_agrees"] is True


def test_the_flight_summary_line_of_an_identification_record(leak_csv: Path) -> None:
    """``ftc simulate --controller`` prints the controller's identification record in one line; the record
    here is the real one (identify's to_dict through JSON, as the API sends it)."""
    import numpy as np

    from service.reuse.buffer import TransitionBuffer
    from service.reuse.identification import identify as run_identification
    from simulator.telemetry import read_transitions

    got = read_transitions(leak_csv, to_step=150)
    buffer = TransitionBuffer.from_arrays(
        got.levels, got.valves, got.rewards, got.next_levels, got.dones, np.zeros(len(got)), got.supplied
    )
    record = json.loads(json.dumps(run_identification(buffer, parse_fault("leaks-2")).to_dict()))
    line = simulate.format_identification_line(record)
    assert line is not None and line.startswith("identified leak 0.005 m^3/s in tank 0 (")
    assert "explained by the fault family" in line and "CONTRADICT the diagnosis" in line
    failed = simulate.format_identification_line({"error": "buffer empty"})
    assert failed == "identification failed: buffer empty"
    assert simulate.format_identification_line(None) is None

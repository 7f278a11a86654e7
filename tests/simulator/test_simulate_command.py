"""``ftc simulate`` standalone: the table, the figure and the errors a user sees."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from service.commands.simulate import register, run_standalone

app = typer.Typer()
register(app)
app.command("noop", hidden=True)(lambda: None)  # keep `simulate` a named sub-command


def test_table_and_plot(tmp_path: Path) -> None:
    out = tmp_path / "fig3.png"
    result = CliRunner().invoke(
        app, ["simulate", "--fault", "9", "--episodes", "2", "--actions", "random", "--seed", "4",
              "--plot", str(out)]
    )
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert "leaks-1" in lines[0]
    assert lines[1].split() == ["episode", "steps", "end", "return", "centre", "activity", "spread", "level",
                                "deficit"]
    assert len(lines[2].split()) == 9 and lines[3].split()[0] == "1"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table_sums_match_the_episode() -> None:
    (summary,) = run_standalone(fault="valves25-1", episodes=1, actions="open", seed=0)
    assert summary.episode_return == pytest.approx(float(np.sum(summary.rewards)), abs=1e-9)
    assert summary.component_sums["activity"] == summary.steps  # all valves open every step
    assert summary.levels.shape == (summary.steps + 1, 6)


def test_bad_input_exits_with_one_line() -> None:
    too_big = '{"kind": "leak", "tanks": [0], "magnitude": 3}'
    result = CliRunner().invoke(app, ["simulate", "--fault", too_big])
    assert result.exit_code == 2
    assert "magnitude" in result.output and "(0, 0.1]" in result.output
    result = CliRunner().invoke(app, ["simulate", "--actions", "sometimes"])
    assert result.exit_code == 2 and "closed, open, random" in result.output


def test_standalone_telemetry_is_written(tmp_path: Path) -> None:
    from simulator.telemetry import read_telemetry, read_transitions

    out = tmp_path / "run.csv"
    result = CliRunner().invoke(
        app, ["simulate", "--fault", "leaks-1", "--episodes", "2", "--seed", "3", "--telemetry", str(out),
              "--sensor-noise", "0.002"]
    )
    assert result.exit_code == 0, result.output
    assert "sensor noise 0.002 m" in result.output.splitlines()[0]
    assert f"telemetry written to {out}" in result.output
    steps = [int(line.split()[1]) for line in result.output.splitlines()[2:4]]
    rows = read_telemetry(out)
    assert len(rows) == sum(steps) and {row["fault"] for row in rows} == {"leaks-1"}
    assert {row["plant_id"] for row in rows} == {"standalone"}
    transitions = read_transitions(out)
    assert len(transitions) == sum(steps) and transitions.dones.sum() == 2
    assert not np.array_equal(transitions.levels, transitions.true_levels)  # the readings are noisy


@pytest.mark.parametrize(
    "given", [["--seed", "3"], ["--fault", "9", "--episodes", "2"], ["--actions", "open"]]
)
def test_standalone_options_with_a_controller_are_an_error(given: list[str], tmp_path: Path) -> None:
    scenario = tmp_path / "s.yaml"
    scenario.write_text("steps: 10\n")
    flight = ["simulate", "--controller", "http://127.0.0.1:9", "--scenario", str(scenario)]
    result = CliRunner().invoke(app, [*flight, *given])
    assert result.exit_code == 2
    (line,) = result.output.strip().splitlines()
    assert all(flag in line for flag in given if flag.startswith("--")) and "standalone" in line


def test_controller_options_on_a_standalone_run_are_an_error() -> None:
    result = CliRunner().invoke(app, ["simulate", "--realtime", "1", "--deadline", "3"])
    assert result.exit_code == 2
    assert result.output.strip() == "error: --realtime, --deadline apply with --controller only"
    # the key from the environment is no option given: the run goes on
    result = CliRunner().invoke(app, ["simulate"], env={"FTC_API_KEY": "k"})
    assert result.exit_code == 0, result.output


def test_a_key_on_the_command_line_warns_and_a_key_file_is_read(tmp_path: Path) -> None:
    """--api-key still works but says others can read it; --api-key-file is the quiet way."""
    from service.commands.simulate import _resolve_api_key

    # no scenario: the flight stops with an error before it connects
    flight = ["simulate", "--controller", "http://127.0.0.1:9", "--plant-id", "p1"]
    result = CliRunner().invoke(app, [*flight, "--api-key", "visible"])
    assert result.exit_code == 2
    assert "warning: a key given with --api-key is visible to other users" in result.output
    quiet = CliRunner().invoke(app, flight, env={"FTC_API_KEY": "from-env"})
    assert quiet.exit_code == 2 and "warning" not in quiet.output

    key_file = tmp_path / "api_key"
    key_file.write_text("from-file\n")
    assert _resolve_api_key(None, key_file) == "from-file"
    assert _resolve_api_key("given", key_file) == "given"  # --api-key / FTC_API_KEY come first
    missing = CliRunner().invoke(app, [*flight, "--api-key-file", str(tmp_path / "nope")])
    assert missing.exit_code == 2 and "error: --api-key-file:" in missing.output
    key_file.write_text("")
    with pytest.raises(OSError, match="empty"):
        _resolve_api_key(None, key_file)

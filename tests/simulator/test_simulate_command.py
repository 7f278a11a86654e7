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

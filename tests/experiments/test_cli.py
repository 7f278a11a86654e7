"""``ftc experiment``: user errors end with one line and a non-zero exit."""

from __future__ import annotations

from typer.testing import CliRunner

from service.commands.experiment import app

runner = CliRunner()


def test_unknown_scorer_is_refused_with_the_known_ones(tmp_path):
    result = runner.invoke(app, ["single-mode", "--scorers", "crystal-ball", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "crystal-ball" in result.output and "seed-return" in result.output


def test_unknown_target_is_refused(tmp_path):
    result = runner.invoke(app, ["novel", "--targets", "leaks-9", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "leaks-9" in result.output


def test_missing_library_says_how_to_get_one(tmp_path):
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    result = runner.invoke(
        app, ["single-mode", "--targets", "leaks-1", "--database-url", url, "--out", str(tmp_path / "out")]
    )
    assert result.exit_code == 2
    assert "ftc" in result.output
    assert not (tmp_path / "out" / "report.md").exists()


def test_the_three_commands_are_listed():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for name in ("single-mode", "novel", "all"):
        assert name in result.output

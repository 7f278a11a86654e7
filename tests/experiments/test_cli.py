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


def test_an_unknown_gate_policy_mode_is_refused_with_the_known_ones(tmp_path):
    result = runner.invoke(app, ["composite", "--composite-targets", "1", "--gate-policy-actions", "greedy",
                                 "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "greedy" in result.output and "as-flown" in result.output and "deterministic" in result.output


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


def test_composite_and_custom_take_every_shared_option(tmp_path, monkeypatch):
    import json

    from service.commands import experiment

    seen: list[tuple[tuple[str, ...], dict]] = []
    monkeypatch.setattr(experiment, "_run", lambda splits, **options: seen.append((splits, options)))
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps(["leaks-1", [{"kind": "leak", "tanks": [2], "magnitude": 0.03}]]))
    shared = ["--seeds", "3", "--method-seeds", "1", "--rehearsal-steps", "100", "--buffer-steps", "50",
              "--out", str(tmp_path)]
    assert runner.invoke(app, ["composite", "--composite-targets", "2", *shared]).exit_code == 0
    assert runner.invoke(app, ["custom", "--targets-file", str(targets), *shared]).exit_code == 0
    (composite_splits, composite), (custom_splits, custom) = seen
    assert composite_splits == ("composite",) and custom_splits == ("custom",)
    for options in (composite, custom):
        assert (options["seeds"], options["method_seeds"], options["rehearsal_steps"],
                options["buffer_steps"]) == (3, 1, 100, 50)
        assert options["targets"] is None and options["categories"] == experiment.ALL_CATEGORIES
    assert len(composite["composite"]) == 2 and "composite" not in custom
    assert len(custom["custom"]) == 2 and custom["custom"][0] == "leaks-1"


def test_composite_and_custom_refuse_the_catalogue_options(tmp_path):
    for command in (["composite"], ["custom", "--targets-file", str(tmp_path / "t.json")]):
        result = runner.invoke(app, [*command, "--categories", "leaks", "--out", str(tmp_path)])
        assert result.exit_code == 2 and "--categories" in result.output


def test_custom_with_an_unreadable_targets_file_says_why(tmp_path):
    bad = tmp_path / "targets.json"
    bad.write_text('[{"kind": "leak", "tanks": [9]}]')
    result = runner.invoke(app, ["custom", "--targets-file", str(bad), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and "error:" in result.output
    assert not (tmp_path / "out").exists()

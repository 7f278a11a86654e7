"""``ftc library`` and ``ftc db`` against a real database (the settings pick it from FTC_DATABASE_URL)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import PPO
from typer.testing import CliRunner

from library_store import LibraryStore
from service.commands import db as db_commands
from service.commands import library as library_commands
from tests.library_store.policies import actions, fuel_tanks_ppo, probe_levels

runner = CliRunner()


@pytest.fixture
def library_env(store: LibraryStore, database_url: str, monkeypatch: pytest.MonkeyPatch) -> LibraryStore:
    monkeypatch.setenv("FTC_DATABASE_URL", database_url)
    return store


def _library(*args: str):  # noqa: ANN202
    return runner.invoke(library_commands.app, list(args))


def test_import_list_show_export_retire(library_env: LibraryStore, tmp_path: Path) -> None:
    model = fuel_tanks_ppo(seed=11)
    source = tmp_path / "leaky.zip"
    model.save(source)

    imported = _library("import", str(source), "--fault", "leaks-1", "--name", "cli-leak")
    assert imported.exit_code == 0, imported.output
    policy = library_env.list_policies(name="cli-leak")[-1]
    assert policy.fault_name == "leaks-1" and policy.category == "leaks"

    listed = _library("ls", "--json")
    assert listed.exit_code == 0, listed.output
    rows = {row["id"]: row for row in json.loads(listed.output)}
    assert rows[policy.id]["name"] == "cli-leak" and rows[policy.id]["fault_name"] == "leaks-1"
    table = _library("ls", "--category", "leaks")
    assert table.exit_code == 0 and "cli-leak v" in table.output and "leaks-1" in table.output

    shown = _library("show", str(policy.id), "--json")
    assert shown.exit_code == 0, shown.output
    details = json.loads(shown.output)
    assert details["sha256"] == policy.sha256 and details["lineage"] == [policy.id]

    exported = tmp_path / "out" / "exported.zip"
    result = _library("export", str(policy.id), "-o", str(exported))
    assert result.exit_code == 0, result.output
    levels = probe_levels(seed=11)
    np.testing.assert_array_equal(actions(PPO.load(exported, device="cpu"), levels), actions(model, levels))

    retired = _library("retire", str(policy.id))
    assert retired.exit_code == 0, retired.output
    assert library_env.get_policy(policy.id).status == "retired"


@pytest.mark.parametrize(
    ("content", "fault", "message"),
    [
        (b"not a zip at all", "leaks-1", "not a zip archive"),
        (None, "no-such-fault", "invalid fault"),
    ],
    ids=["non-zip", "bad-fault"],
)
def test_rejected_import_exits_nonzero_and_writes_nothing(
    library_env: LibraryStore, tmp_path: Path, content: bytes | None, fault: str, message: str
) -> None:
    path = tmp_path / "candidate.zip"
    if content is None:
        fuel_tanks_ppo().save(path)
    else:
        path.write_bytes(content)
    result = _library("import", str(path), "--fault", fault, "--name", "cli-rejected")
    assert result.exit_code == 1
    assert message in result.output
    assert library_env.list_policies(name="cli-rejected") == []


def test_unknown_policy_is_one_line_error(library_env: LibraryStore) -> None:
    result = _library("show", "987654")
    assert result.exit_code == 1
    assert "policy 987654 does not exist" in result.output


def test_library_commands_refuse_a_database_not_at_head(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FTC_DATABASE_URL", f"sqlite:///{tmp_path / 'empty.db'}")
    result = _library("ls")
    assert result.exit_code == 1
    assert "ftc db upgrade" in result.output

    upgraded = runner.invoke(db_commands.app, ["upgrade"])
    assert upgraded.exit_code == 0, upgraded.output
    current = runner.invoke(db_commands.app, ["current"])
    assert current.exit_code == 0 and "at head" in current.output
    assert _library("ls").exit_code == 0

    down = runner.invoke(db_commands.app, ["downgrade", "base"])
    assert down.exit_code == 0, down.output
    assert "not at head" in runner.invoke(db_commands.app, ["current"]).output

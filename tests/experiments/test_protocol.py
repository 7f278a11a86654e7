"""The splits of the paper's protocol."""

from __future__ import annotations

import pytest

from service.experiments.protocol import EXTANT, catalogue_categories, make_trials

TABLE = {
    "valves25": ["valves25-1", "valves25-2", "valves25-3", "valves25-4"],
    "valves50": ["valves50-1", "valves50-2", "valves50-3", "valves50-4"],
    "leaks": ["leaks-1", "leaks-2", "leaks-3", "leaks-4"],
    "pumps": ["pumps-1", "pumps-2", "pumps-3", "pumps-4"],
}


def test_single_mode_leaves_one_out_within_each_category():
    trials = make_trials("single-mode", faults_by_category=TABLE)
    assert len(trials) == 16
    for trial in trials:
        assert trial.target not in trial.library
        assert set(trial.library) == set(TABLE[trial.category]) - {trial.target}
        assert trial.candidates[0] == EXTANT


def test_novel_library_never_holds_the_targets_category():
    trials = make_trials("novel", categories=("valves50", "leaks", "pumps"), faults_by_category=TABLE)
    assert len(trials) == 12
    for trial in trials:
        assert not set(trial.library) & set(TABLE[trial.category])
        assert len(trial.library) == 8


def test_targets_restrict_the_trials_and_bad_input_is_refused():
    trials = make_trials("single-mode", faults_by_category=TABLE, targets=["leaks-2", "pumps-1"])
    assert [t.target for t in trials] == ["leaks-2", "pumps-1"]
    with pytest.raises(ValueError, match="unknown split"):
        make_trials("sideways", faults_by_category=TABLE)
    with pytest.raises(ValueError, match="unknown categories"):
        make_trials("novel", categories=("wings",), faults_by_category=TABLE)
    with pytest.raises(ValueError, match="not faults"):
        make_trials("novel", faults_by_category=TABLE, targets=["leaks-9"])


def test_catalogue_has_four_categories_of_four():
    table = catalogue_categories()
    assert sorted(table) == ["leaks", "pumps", "valves25", "valves50"]
    assert all(len(names) == 4 for names in table.values())

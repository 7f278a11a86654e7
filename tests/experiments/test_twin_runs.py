"""``adapt`` runs (issue 13's pipelines in the experiments) and the composite, mismatch and custom splits.

Real parts: the plant, identification, the twin scorer, the gate, rehearsal and PPO with the one
configuration; a tiny library of untrained policies (tests/experiments/conftest.py), short budgets.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.experiments.cohort_runs import execute_cohort
from service.experiments.evaluation import adapt_run, runs_for
from service.experiments.fmatrix import ExperimentConfig, PolicySet, Run, adapt_tasks, run_hash
from service.experiments.protocol import FAMILY, composite_targets, custom_targets, make_trials
from service.experiments.twin_runs import execute_adapt
from simulator.faults import parse_fault

TABLE = {"leaks": ["leaks-1", "leaks-2"], "pumps": ["pumps-1", "pumps-2"]}
CATS = ("leaks", "pumps")
CONFIG = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0)


def test_composite_split_draws_seeded_targets_and_ranks_the_whole_catalogue() -> None:
    trials = make_trials("composite", categories=CATS, faults_by_category=TABLE)
    assert len(trials) == 20 and {t.category for t in trials} == {"composite"}
    assert [t.target for t in trials] == composite_targets()  # the same targets every time
    assert composite_targets(25)[:20] == composite_targets(20)  # a longer list extends a shorter one
    for trial in trials:
        assert trial.library == ("leaks-1", "leaks-2", "pumps-1", "pumps-2")
        assert parse_fault(trial.target).key == trial.target  # named by its key, which parses back
        assert not trial.mismatched


def test_mismatch_split_identifies_without_the_targets_kinds() -> None:
    trials = make_trials("mismatch", categories=CATS, faults_by_category=TABLE)
    novel = make_trials("novel", categories=CATS, faults_by_category=TABLE)
    assert [(t.target, t.library) for t in trials] == [(t.target, t.library) for t in novel]
    for trial in trials:
        kinds = {c.kind for c in parse_fault(trial.target).components}
        assert trial.mismatched and not kinds & set(trial.identify_kinds)
        assert set(trial.identify_kinds) | kinds == set(FAMILY)


def test_custom_split_takes_a_targets_file_and_refuses_bad_ones(tmp_path) -> None:
    good = tmp_path / "targets.json"
    good.write_text(json.dumps([
        "leaks-1", [{"kind": "leak", "tanks": [2], "magnitude": 0.004},
                    {"kind": "valve_stuck", "tanks": [4], "magnitude": 0.5}],
    ]))
    names = custom_targets(good)
    assert names == ["leaks-1", "leak[2]@0.004+valve_stuck[4]@0.5"]
    trials = make_trials("custom", categories=CATS, faults_by_category=TABLE, extra_targets=names)
    assert trials[0].library == ("leaks-2", "pumps-1", "pumps-2")  # a catalogue target is left out
    assert trials[1].library == ("leaks-1", "leaks-2", "pumps-1", "pumps-2")
    with pytest.raises(ValueError, match="custom split needs its targets"):
        make_trials("custom", categories=CATS, faults_by_category=TABLE)
    for text, message in (("{", "not JSON"), ("[]", "non-empty JSON list"), ('["nominal"]', "nominal"),
                          ('[{"kind": "leak", "tanks": [9], "magnitude": 0.004}]', "target 0")):
        bad = tmp_path / "bad.json"
        bad.write_text(text)
        with pytest.raises(ValueError, match=message):
            custom_targets(bad)
    with pytest.raises(ValueError, match="cannot read"):
        custom_targets(tmp_path / "missing.json")


def test_adapt_runs_key_on_their_library_and_settings_and_leave_other_keys_alone(tiny_library) -> None:
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["leaks-1"])[0]
    twin, mpc = adapt_run(trial, 0, "twin"), adapt_run(trial, 0, "mpc-twin")
    assert twin.library == ("leaks-2",) and mpc.library == ()  # MPC on the twin ranks nothing
    assert twin.label() != Run("adapt", "twin", "leaks-1", 0).label()
    other = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=100)
    assert run_hash(twin, CONFIG, tiny_library) != run_hash(twin, other, tiny_library)
    finetune = Run("finetune", "leaks-2", "leaks-1", 0)
    assert run_hash(finetune, CONFIG, tiny_library) == run_hash(finetune, other, tiny_library)
    with pytest.raises(ValueError, match="unknown adaptation"):
        Run("adapt", "sideways", "leaks-1", 0)
    with pytest.raises(ValueError, match="only adapt runs"):
        Run("finetune", "leaks-2", "leaks-1", 0, library=("leaks-2",))
    runs = runs_for([trial], [0, 1], ["mpc-twin", "twin"])
    tasks = adapt_tasks([r for r in runs if r.kind == "adapt"], buffers=1)
    assert len(tasks) == 2 and all(len({(r.target, r.seed) for r in task}) == 1 for task in tasks)


@pytest.mark.slow
def test_adapt_runs_fly_the_buffer_then_the_decision(tiny_library: PolicySet) -> None:
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["leaks-1"])[0]
    methods = ("mpc-twin", "twin-norehearsal", "twin", "twin-noexplore")
    runs = [adapt_run(trial, 0, m) for m in methods]
    results = dict(zip(methods, execute_adapt(runs, CONFIG, tiny_library.zips), strict=True))
    buffer = execute_cohort([Run("buffer", "nominal", "leaks-1", 0)], CONFIG, tiny_library.zips)[0]
    for method, result in results.items():
        assert result["reward"].shape == (CONFIG.span,)
        # the same buffer as every other learning run of (target, seed): the pipelines share it
        np.testing.assert_array_equal(result["reward"][: CONFIG.buffer_steps], buffer["reward"])
        decision = json.loads(str(result["decision"]))
        assert decision["identification"]["fault"] == parse_fault("leaks-1").key, method
        assert decision["identification"]["explained"] is True
    assert str(results["mpc-twin"]["flies"]) == "mpc" and not bool(results["mpc-twin"]["learns"])
    gate = json.loads(str(results["twin-norehearsal"]["decision"]))["gate"]
    assert set(gate["scores"]) == {"nominal", "leaks-2", "closed", "mpc"}
    assert str(results["twin-norehearsal"]["flies"]) == gate["choice"]
    twin = json.loads(str(results["twin"]["decision"]))
    assert twin["rehearsal"]["imitation_steps"] > 0
    assert twin["interim_steps"] == int(results["twin"]["interim_steps"])
    assert twin["interim_steps"] == int(np.ceil(twin["twin_steps"] / CONFIG.twin_rate))
    # without exploration the decision is the same; only the live phase differs (and only for a policy)
    assert json.loads(str(results["twin-noexplore"]["decision"])) == twin
    assert not bool(results["twin-noexplore"]["learns"])
    if str(results["twin"]["flies"]) == "mpc" and twin["interim"] == "mpc":  # one controller throughout
        np.testing.assert_array_equal(results["twin"]["reward"], results["mpc-twin"]["reward"])


@pytest.mark.slow
def test_a_gated_policy_without_rehearsal_is_the_finetune_run_of_that_policy(tiny_library) -> None:
    """With a margin that always prefers a policy, Twin (no rehearsal) fine-tunes the gate's policy
    online exactly as the F-matrix's finetune run of it does (same buffer, same streams)."""
    config = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, gate_margin=0.99)
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["pumps-1"])[0]
    result = execute_adapt([adapt_run(trial, 0, "twin-norehearsal")], config, tiny_library.zips)[0]
    assert bool(result["learns"])
    pick = str(result["flies"])
    finetune = execute_cohort([Run("finetune", pick, "pumps-1", 0)], config, tiny_library.zips)[0]
    np.testing.assert_allclose(result["reward"], finetune["reward"], rtol=0, atol=1e-5)


@pytest.mark.slow
def test_a_tiny_experiment_reports_the_twin_pipelines(tiny_library, tmp_path) -> None:
    from service.experiments import ExperimentPlan, run_experiment, write_report

    plan = ExperimentPlan(splits=("single-mode",), seeds=(0,), scorers=("twin",), categories=CATS,
                          targets=("leaks-1",), config=CONFIG, methods=("mpc-twin", "twin-norehearsal"))
    result = run_experiment(plan, tiny_library, tmp_path, workers=1, progress=False, faults_by_category=TABLE)
    report = write_report(result, tmp_path)["report"].read_text()
    assert "## The twin pipelines (issue 13)" in report
    for name in ("MPC (twin)", "Twin (no rehearsal)"):
        assert f"| single-mode/leaks | {name} |" in report
    unit = result.units[0]
    assert unit.adapted["MPC (twin)"]["flies"] == "mpc"
    selection = unit.selection["twin"]
    assert 0.0 <= selection["regret_normalised"] <= 1.0
    assert "spearman_true" in selection
    raw = json.loads((tmp_path / "results.json").read_text())
    assert raw["plan"]["methods"] == ["mpc-twin", "twin-norehearsal"]
    assert raw["units"][0]["adapted"]["MPC (twin)"]["decision"]["identification"]["explained"] is True

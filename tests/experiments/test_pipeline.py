"""A tiny experiment end to end: two targets, one seed, a short budget, a tiny library.

Real parts throughout: the plant, PPO with the one configuration, the scorers, the rules, the cache.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.experiments import (
    ExperimentConfig,
    ExperimentPlan,
    PolicySet,
    run_experiment,
    write_report,
)
from service.experiments.evaluation import ours, runs_for
from service.experiments.fmatrix import Run, RunCache, execute_run, load_results, run_hash

TABLE = {"leaks": ["leaks-1", "leaks-2"], "pumps": ["pumps-1", "pumps-2"]}
TARGETS = ("leaks-1", "pumps-1")
CONFIG = ExperimentConfig(budget=1_000, buffer_steps=100, zero_shot_episodes=1)


def _plan(seeds=(0,)) -> ExperimentPlan:
    return ExperimentPlan(seeds=seeds, categories=("leaks", "pumps"), targets=TARGETS, config=CONFIG)


@pytest.mark.slow
def test_tiny_experiment_produces_every_output_and_resumes(tiny_library, tmp_path):
    plan = _plan()
    result = run_experiment(plan, tiny_library, tmp_path, workers=1, progress=False, faults_by_category=TABLE)
    paths = write_report(result, tmp_path)

    # every output is there
    report = paths["report"].read_text()
    assert "| single-mode | leaks |" in report and "| novel | pumps |" in report
    assert "+0.41" in report and "-0.93" in report  # the paper's numbers beside ours
    figures = {p.name for p in (tmp_path / "figures").glob("*.png")}
    assert {"fig4_distances.png", "fig5_mds.png"} <= figures
    for split in ("single-mode", "novel"):
        for category in ("leaks", "pumps"):
            assert f"curves_{split}_{category}.png" in figures
    raw = json.loads(paths["results"].read_text())
    assert len(raw["units"]) == 4  # two splits x two targets x one seed
    assert raw["summary"]["single-mode/leaks"]["methods"]["Vanilla"]["auc"]["n"] == 1

    # the methods are lookups in the F-matrix, and the buffer's steps are part of every pick's budget
    cache = RunCache(tmp_path / "cache")
    results = load_results(runs_for(result.trials, plan.seeds), CONFIG, tiny_library, cache)
    for unit in result.units:
        target = unit.trial.target
        buffer = results[Run("buffer", "nominal", target, 0)]
        for name in unit.trial.candidates:
            curve = results[Run("finetune", name, target, 0)]["reward"]
            assert curve.shape == (CONFIG.span,) == (CONFIG.buffer_steps + CONFIG.budget,)
            np.testing.assert_array_equal(curve[: CONFIG.buffer_steps], buffer["reward"])
        for scorer, selection in unit.selection.items():
            assert unit.methods[ours(scorer)]["auc"] == pytest.approx(unit.candidate_auc[selection["pick"]])
            assert selection["regret"] >= 0.0
        assert unit.methods["Oracle"]["auc"] == pytest.approx(max(unit.candidate_auc.values()))
        library_aucs = [unit.candidate_auc[n] for n in unit.trial.library]
        assert unit.methods["Average"]["auc"] == pytest.approx(np.mean(library_aucs), rel=1e-6)
        assert unit.methods["Vanilla"]["diff_auc"] == 0.0
        # Vanilla is the pipeline that picks the extant policy
        assert unit.methods["Vanilla"]["auc"] == pytest.approx(unit.candidate_auc["nominal"])

    # a second invocation computes nothing and gives the same numbers
    again = run_experiment(plan, tiny_library, tmp_path, workers=1, progress=False, faults_by_category=TABLE)
    assert again.timing["computed"] == 0
    assert [json.dumps(u.to_dict()) for u in again.units] == [json.dumps(u.to_dict()) for u in result.units]

    # extending with a seed computes only that seed's runs (zero-shot returns are seed-independent)
    extended = run_experiment(_plan((0, 1)), tiny_library, tmp_path, workers=2, progress=False,
                              faults_by_category=TABLE)
    new_runs = [r for r in runs_for(extended.trials, (0, 1)) if r.seed == 1]
    assert extended.timing["computed"] == len(new_runs)
    assert len(extended.units) == 8


@pytest.mark.slow
def test_a_run_is_reproducible_from_its_seed(tiny_library):
    run = Run("finetune", "leaks-2", "leaks-1", 3)
    sb3 = ExperimentConfig(budget=1_000, buffer_steps=100, zero_shot_episodes=1, engine="sb3")
    first = execute_run(run, sb3, tiny_library.zips)
    second = execute_run(run, sb3, tiny_library.zips)
    for key in ("reward", "centre", "activity", "spread", "level", "deficit", "episode_end"):
        np.testing.assert_array_equal(first[key], second[key])


def test_cache_keys_follow_the_policies_and_the_configuration(tiny_library):
    run = Run("finetune", "leaks-2", "leaks-1", 0)
    digest = run_hash(run, CONFIG, tiny_library)
    assert run_hash(run, ExperimentConfig(budget=2_000, buffer_steps=100, zero_shot_episodes=1),
                    tiny_library) != digest
    changed = PolicySet(zips={**tiny_library.zips, "leaks-2": tiny_library.zips["pumps-2"]})
    assert run_hash(run, CONFIG, changed) != digest
    # a policy the run does not use does not change its key
    other = PolicySet(zips={**tiny_library.zips, "pumps-1": tiny_library.zips["pumps-2"]})
    assert run_hash(run, CONFIG, other) == digest


def test_a_learning_run_flies_one_plant_for_the_buffer_then_the_budget():
    with pytest.raises(ValueError, match="one plant"):
        ExperimentConfig(budget=1_000, buffer_steps=100, plants=10)
    with pytest.raises(ValueError, match="budget"):
        ExperimentConfig(budget=0, buffer_steps=500)
    assert ExperimentConfig(budget=500, buffer_steps=500, plants=0).span == 1_000  # 0: the old default


@pytest.mark.slow
def test_the_twin_scorer_ranks_from_the_buffer_alone_and_is_the_twin_rank_row(tiny_library, tmp_path):
    plan = ExperimentPlan(seeds=(0,), scorers=("seed-return", "twin"), categories=("leaks",),
                          targets=("leaks-1",), splits=("single-mode",), config=CONFIG)
    result = run_experiment(plan, tiny_library, tmp_path, workers=1, progress=False, faults_by_category=TABLE)
    (unit,) = result.units
    selection = unit.selection["twin"]
    assert selection["pick"] in unit.trial.candidates
    assert len(selection["scores"]) == len(unit.trial.candidates)
    # the pick is fine-tuned live like any other: its row is the pick's fine-tuning run
    assert unit.methods["Twin-rank"]["auc"] == pytest.approx(unit.candidate_auc[selection["pick"]])
    assert "Twin-rank" in write_report(result, tmp_path)["report"].read_text()

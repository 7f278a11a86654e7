"""F-matrix runs computed as cohorts: the same layout, stages and pairing as the controller's runs."""

from __future__ import annotations

import io

import numpy as np
import pytest

from service.experiments import ExperimentConfig, PolicySet
from service.experiments.cohort_runs import COHORT_KINDS, execute_cohort, plan_cohorts
from service.experiments.fmatrix import Run, RunCache, compute_runs, execute_run, load_results

CONFIG = ExperimentConfig(budget=1_000, buffer_steps=100, zero_shot_episodes=1)
CURVES = ("reward", "centre", "activity", "spread", "level", "deficit", "episode_end")


@pytest.fixture(scope="module")
def policies() -> PolicySet:
    from service.rl.training import make_ppo
    from service.rl.vecenv import FuelTanksVecEnv

    zips = {}
    for seed, name in enumerate(("nominal", "leaks-2", "pumps-2")):
        model = make_ppo(FuelTanksVecEnv(10, faults=name, seed=seed), seed=seed, initial_open_probability=0.3)
        blob = io.BytesIO()
        model.save(blob)
        zips[name] = blob.getvalue()
    return PolicySet(zips=zips)


def test_cohort_results_have_the_layout_of_single_runs(policies):
    runs = [Run("finetune", "leaks-2", "leaks-1", 0), Run("finetune", "pumps-2", "pumps-1", 1)]
    cohort = execute_cohort(runs, CONFIG, policies.zips)
    single = execute_run(runs[0], CONFIG, policies.zips)
    for key in CURVES:  # the buffer, then the budget: the span from the fault event
        assert cohort[0][key].shape == single[key].shape == (CONFIG.buffer_steps + CONFIG.budget,)
        assert cohort[0][key].dtype == single[key].dtype
    assert int(cohort[0]["n_envs"]) == int(single["n_envs"]) == 1
    assert not np.array_equal(cohort[0]["reward"], cohort[1]["reward"])  # two different plants
    buffer = execute_cohort([Run("buffer", "nominal", "leaks-1", 0)], CONFIG, policies.zips)[0]
    reference = execute_run(Run("buffer", "nominal", "leaks-1", 0), CONFIG, policies.zips)
    for key in ("buffer_levels", "buffer_valves", "buffer_rewards", "buffer_next_levels", "buffer_dones",
                "buffer_log_probs", "buffer_supplied"):
        assert buffer[key].shape == reference[key].shape, key
    # one stream of N consecutive transitions, ended only where the plant's episode ended
    np.testing.assert_array_equal(buffer["buffer_dones"], buffer["episode_end"].astype(np.float64))
    np.testing.assert_array_equal(buffer["buffer_levels"][1:], buffer["buffer_next_levels"][:-1])
    # the same initial levels as the controller's run (the plants are seeded alike)
    np.testing.assert_array_equal(buffer["buffer_levels"][0], reference["buffer_levels"][0])
    assert (buffer["buffer_supplied"] >= 0).all() and (reference["buffer_supplied"] >= 0).all()
    # log-probabilities are those of the sampled valves under the extant policy's Bernoullis
    assert (buffer["buffer_log_probs"] < 0).all()


def test_the_buffer_is_the_start_of_every_finetune_run_and_runs_ignore_their_cohort(policies):
    buffer = execute_cohort([Run("buffer", "nominal", "leaks-1", 2)], CONFIG, policies.zips)[0]
    alone = execute_cohort([Run("finetune", "leaks-2", "leaks-1", 2)], CONFIG, policies.zips)[0]
    crowd = execute_cohort([Run("finetune", "pumps-2", "pumps-1", 0),
                            Run("finetune", "leaks-2", "leaks-1", 2),
                            Run("finetune", "pumps-2", "leaks-1", 2)],
                           CONFIG, policies.zips)
    for result in (alone, crowd[1], crowd[2]):
        np.testing.assert_array_equal(result["reward"][: CONFIG.buffer_steps], buffer["reward"])
    for key in CURVES:
        np.testing.assert_allclose(alone[key], crowd[1][key], atol=1e-5, err_msg=key)
    # a different start learns differently after the buffer
    assert not np.allclose(crowd[2]["reward"][CONFIG.buffer_steps:], alone["reward"][CONFIG.buffer_steps:])


def test_a_cohort_run_is_reproducible_and_seeds_pair_methods(policies):
    runs = [Run("vanilla", "nominal", "pumps-1", 4), Run("scratch", "scratch", "pumps-1", 4)]
    first = [execute_cohort([r], CONFIG, policies.zips)[0] for r in runs]
    again = [execute_cohort([r], CONFIG, policies.zips)[0] for r in runs]
    for a, b in zip(first, again, strict=True):
        for key in CURVES:
            np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match="one kind"):
        execute_cohort(runs, CONFIG, policies.zips)


def test_cohorts_are_planned_by_kind_and_size():
    runs = [Run("finetune", f"s{i}", "leaks-1", 0) for i in range(5)] + [
        Run("vanilla", "nominal", "leaks-1", 0), Run("rule", "closed", "leaks-1", 0)]
    runs.append(Run("rule", "mpc", "leaks-1", 0))
    cohorts = plan_cohorts(runs, 2)
    assert [len(c) for c in cohorts] == [2, 2, 1, 1, 1, 1]  # rules grouped by rule
    assert all(len({r.kind for r in c}) == 1 and c[0].kind in COHORT_KINDS for c in cohorts)
    with pytest.raises(ValueError, match="cohort size"):
        plan_cohorts(runs, 0)
    with pytest.raises(ValueError, match="engine"):
        ExperimentConfig(budget=1_000, buffer_steps=100, engine="tf")


@pytest.mark.slow
def test_both_engines_fill_the_cache_and_keep_separate_entries(policies, tmp_path):
    runs = [Run("finetune", "leaks-2", "leaks-1", 0), Run("finetune", "pumps-2", "leaks-1", 0),
            Run("rule", "closed", "leaks-1", 0)]
    sb3 = ExperimentConfig(budget=1_000, buffer_steps=100, zero_shot_episodes=1, engine="sb3")
    cache = RunCache(tmp_path / "cache")
    timing = compute_runs(runs, CONFIG, policies, cache, workers=2, progress=False, cohort_size=2)
    assert timing["computed"] == 3
    assert compute_runs(runs, sb3, policies, cache, workers=1, progress=False)["computed"] == 3
    cohort_results = load_results(runs, CONFIG, policies, cache)
    sb3_results = load_results(runs, sb3, policies, cache)
    expected = execute_cohort(runs[:2], CONFIG, policies.zips)
    for run, result in zip(runs[:2], expected, strict=True):
        np.testing.assert_allclose(cohort_results[run]["reward"], result["reward"], atol=1e-5)
        assert int(cohort_results[run]["cohort_size"]) == 2
    one_by_one = execute_run(runs[0], sb3, policies.zips)
    np.testing.assert_array_equal(sb3_results[runs[0]]["reward"], one_by_one["reward"])
    # the rule does not learn: both engines give it the same result
    np.testing.assert_array_equal(cohort_results[runs[2]]["reward"], sb3_results[runs[2]]["reward"])


def test_rule_runs_flown_together_are_the_runs_flown_one_by_one(policies):
    short = ExperimentConfig(budget=200, buffer_steps=100, zero_shot_episodes=1)
    for rule in ("closed", "random", "mpc"):
        plants = (("leaks-1", 0), ("pumps-2", 1), ("leaks-1", 2))
        runs = [Run("rule", rule, target, seed) for target, seed in plants]
        together = execute_cohort(runs, short, policies.zips)
        for run, result in zip(runs, together, strict=True):
            alone = execute_run(run, short, policies.zips)
            for key in CURVES:
                np.testing.assert_array_equal(result[key], alone[key], err_msg=f"{rule} {run} {key}")
    with pytest.raises(ValueError, match="one rule"):
        execute_cohort([Run("rule", "closed", "leaks-1", 0), Run("rule", "mpc", "leaks-1", 0)], short, {})

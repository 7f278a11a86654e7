"""``ftc experiment ... --sensor-noise SIGMA``: every run's plants read their levels with that noise.

What is checked: the option reaches the configuration from every split command; at noise 0 every run's
cache key is the one it had before the option existed (digests computed with that code); a noisy run's
buffer differs from the noise-free one, its rewards are the plant's (the true levels') and finite, and
it is reproducible from its seed; the twin pipelines' identification assumes the runs' noise level.
Real parts: the plant, the PPO cohort, the rules, identification; a tiny library of untrained policies
(tests/experiments/conftest.py), short budgets.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from service.experiments.cohort_runs import execute_cohort
from service.experiments.fmatrix import ExperimentConfig, PolicySet, Run, execute_run, run_hash

SIGMA = 0.002
#: (without the fine-tuning check, which keys the learning twin pipelines since 2026-12-25: the keys
#: below are the ones from before it; tests/experiments/test_twin_runs.py checks what it keys)
CONFIG = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0,
                          finetune_check_every=0)
NOISY = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0,
                         sensor_noise=SIGMA, finetune_check_every=0)
#: Fixed policy bytes (a run's key hashes them), so the digests below do not depend on training.
KEY_POLICIES = PolicySet(zips={"nominal": b"extant policy", "leaks-2": b"candidate policy",
                               "pumps-1": b"another"})
#: Each run's cache key under CONFIG and KEY_POLICIES, computed with the code before --sensor-noise
#: existed (commit 9d946b7): the noise-free caches must stay valid. A change of the PPO configuration
#: or of CACHE_SCHEMA changes them legitimately (and voids every cache); the adapt runs' keys changed
#: when the gate's ``gate_policy_actions`` and then ``gate_objective`` joined their configuration, and
#: again when the twin scorer's settings did (``rank``, 2026-12-20): runs of an old gate or ranking are void.
KEYS_BEFORE_NOISE = {
    Run("buffer", "nominal", "leaks-1", 0): "e2d511cc6a7e9dca",
    Run("rule", "mpc", "leaks-1", 1): "74cd9ebcb5b5f8ab",
    Run("zero-shot", "leaks-2", "leaks-1", 0): "a68c22de62fde5b7",
    Run("finetune", "leaks-2", "leaks-1", 2): "a42dd8ccae406951",
    Run("scratch", "scratch", "leaks-1", 0): "d803e2523ee3f19c",
    # a rehearsed method's key also carries the rehearsal's defaults (since 2026-12-22, DAgger rounds), and
    # a twin pipeline's its untrusted fallback (since 2026-12-22: the scorer, FTC_UNTRUSTED_SCORER's
    # default, and the live gate's M and tolerance), and a gated one the gate's evidence width (since
    # 2026-12-25), and the live monitor of a trusted twin (since 2026-12-25, ``live_monitor``; without it
    # the key before, test_the_live_monitor_keys_only_the_runs_it_watches); MPC (twin) never falls back and
    # has no gate or monitor, its key is unchanged
    Run("adapt", "twin", "leaks-1", 0, ("leaks-2", "pumps-1")): "3fb5a6a42b06a13e",
    Run("adapt", "mpc-twin", "leaks-1", 0, (), ("pump",)): "4f7a9f149b16f75f",
}


@pytest.fixture(scope="module")
def tiny_library() -> PolicySet:
    """The extant policy and one candidate (untrained, the one PPO configuration): all these runs use."""
    import io

    from service.rl.training import make_ppo
    from service.rl.vecenv import FuelTanksVecEnv

    zips = {}
    for seed, name in enumerate(("nominal", "leaks-2")):
        model = make_ppo(FuelTanksVecEnv(10, faults=name, seed=seed), seed=seed)
        blob = io.BytesIO()
        model.save(blob)
        zips[name] = blob.getvalue()
    return PolicySet(zips=zips)


def test_every_split_command_takes_the_sensor_noise(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from service.commands import experiment

    seen: list[tuple[tuple[str, ...], dict[str, Any]]] = []
    monkeypatch.setattr(experiment, "_run", lambda splits, **options: seen.append((splits, options)))
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps(["leaks-1"]))
    commands = {"single-mode": [], "novel": [], "all": [], "mismatch": [],
                "composite": ["--composite-targets", "1"], "custom": ["--targets-file", str(targets)]}
    runner = CliRunner()
    for name, extra in commands.items():
        for noise, expected in ((["--sensor-noise", str(SIGMA)], SIGMA), ([], 0.0)):
            result = runner.invoke(experiment.app, [name, *extra, *noise, "--out", str(tmp_path)])
            assert result.exit_code == 0, (name, result.output)
            splits, options = seen.pop()
            assert options["sensor_noise"] == expected, name
        refused = runner.invoke(experiment.app, [name, *extra, "--sensor-noise", "-0.001",
                                                 "--out", str(tmp_path)])
        assert refused.exit_code == 2 and "--sensor-noise" in refused.output, name
    assert not seen


def test_run_takes_the_noise_into_its_configuration(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``_run`` builds the configuration with the noise (the plan reaches run_experiment with it)."""
    import service.experiments as experiments
    from service.commands import experiment

    plans: list[Any] = []

    class Stop(Exception):
        pass

    def capture(plan: Any, *args: Any, **kwargs: Any) -> None:
        plans.append(plan)
        raise Stop

    monkeypatch.setattr(experiment, "_policies", lambda *args: KEY_POLICIES)
    monkeypatch.setattr(experiments, "run_experiment", capture)
    options = dict(seeds=1, steps=600, scorers="seed-return", workers=1, ray_address=None, out=tmp_path,
                   categories="leaks", targets="leaks-1", buffer_steps=200, database_url=None,
                   train_missing=0, mpc_horizon=10, plants=0, progress=False)
    with pytest.raises(Stop):
        experiment._run(("single-mode",), **options, sensor_noise=SIGMA)
    assert plans[-1].config.sensor_noise == SIGMA
    with pytest.raises(Stop):
        experiment._run(("single-mode",), **options)
    assert plans[-1].config == ExperimentConfig(budget=600, buffer_steps=200)


def test_noise_free_keys_are_the_keys_before_the_option_and_noise_keys_every_run() -> None:
    explicit = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0,
                                sensor_noise=0.0, finetune_check_every=0)
    other = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0,
                             sensor_noise=0.005, finetune_check_every=0)
    noisy_keys = set()
    for run, before in KEYS_BEFORE_NOISE.items():
        assert run_hash(run, CONFIG, KEY_POLICIES) == before, run
        assert run_hash(run, explicit, KEY_POLICIES) == before, run
        noisy = run_hash(run, NOISY, KEY_POLICIES)
        assert noisy != before and noisy != run_hash(run, other, KEY_POLICIES), run
        noisy_keys.add(noisy)
    assert len(noisy_keys) == len(KEYS_BEFORE_NOISE)
    assert "sensor_noise" not in CONFIG.fingerprint() and NOISY.fingerprint()["sensor_noise"] == SIGMA


def test_the_live_monitor_keys_only_the_runs_it_watches() -> None:
    """``--no-live-monitor`` gives the keys before the option; MPC (twin), which the controller's pipeline
    does not fly, and every other kind of run keep theirs either way."""
    import dataclasses

    unwatched = dataclasses.replace(CONFIG, live_monitor=False)
    twin = Run("adapt", "twin", "leaks-1", 0, ("leaks-2", "pumps-1"))
    assert run_hash(twin, unwatched, KEY_POLICIES) == "a49077fba2fe3b62"  # the key before the monitor
    for run, key in KEYS_BEFORE_NOISE.items():
        if run != twin:
            assert run_hash(run, unwatched, KEY_POLICIES) == key == run_hash(run, CONFIG, KEY_POLICIES), run
    assert "live_monitor" not in CONFIG.fingerprint()


@pytest.mark.parametrize("sigma", [-0.001, float("nan"), float("inf"), 0.2, True])
def test_a_bad_noise_level_is_refused(sigma: object) -> None:
    with pytest.raises(ValueError, match="sensor_noise"):
        ExperimentConfig(sensor_noise=sigma)  # type: ignore[arg-type]


def test_a_noisy_buffer_differs_and_is_reproducible_with_the_plants_rewards(tiny_library: PolicySet) -> None:
    run = Run("buffer", "nominal", "leaks-1", 3)
    clean = execute_cohort([run], CONFIG, tiny_library.zips)[0]
    noisy = execute_cohort([run], NOISY, tiny_library.zips)[0]
    again = execute_cohort([run], NOISY, tiny_library.zips)[0]
    other_seed = execute_cohort([Run("buffer", "nominal", "leaks-1", 4)], NOISY, tiny_library.zips)[0]
    for key in clean:
        if key != "seconds":
            np.testing.assert_array_equal(noisy[key], again[key], err_msg=key)  # same seed, same bits
    assert not np.array_equal(noisy["buffer_levels"], clean["buffer_levels"])
    assert not np.array_equal(noisy["buffer_levels"], other_seed["buffer_levels"])
    # the readings differ from the true levels by the noise: the first reading is the reset's (the
    # same true levels as the noise-free plant's), off by a few sigma at most
    first = noisy["buffer_levels"][0] - clean["buffer_levels"][0]
    assert 0 < np.abs(first).max() < 6 * SIGMA
    for result in (noisy, other_seed):
        assert np.isfinite(result["reward"]).all() and np.isfinite(result["buffer_rewards"]).all()
        assert (result["buffer_levels"] >= 0).all()
        # the buffer stays one stream of transitions: within an episode a reading is the next
        # transition's start
        within = result["buffer_dones"][:-1] == 0
        np.testing.assert_array_equal(result["buffer_levels"][1:][within],
                                      result["buffer_next_levels"][:-1][within])


def test_rules_act_on_the_readings_and_are_rewarded_on_the_true_levels() -> None:
    """Closed and random valves ignore the readings, so the noise leaves their curves (the true levels'
    rewards) exactly as they were; MPC plans from the readings, so its curve changes; both engines
    agree."""
    mpc = Run("rule", "mpc", "leaks-1", 0)
    short = ExperimentConfig(budget=100, buffer_steps=50)
    short_noisy = ExperimentConfig(budget=100, buffer_steps=50, sensor_noise=SIGMA)
    for blind in ("closed", "random"):
        run = Run("rule", blind, "leaks-1", 0)
        (clean,), (noisy,) = (execute_cohort([run], c, {}) for c in (short, short_noisy))
        np.testing.assert_array_equal(noisy["reward"], clean["reward"])
    (clean_mpc,), (noisy_mpc,) = (execute_cohort([mpc], c, {}) for c in (short, short_noisy))
    assert not np.array_equal(noisy_mpc["reward"], clean_mpc["reward"])
    assert np.isfinite(noisy_mpc["reward"]).all()
    single = execute_run(mpc, short_noisy, {})  # the sb3 engine's rule run: the same plant, the same noise
    np.testing.assert_allclose(single["reward"], noisy_mpc["reward"], rtol=0, atol=1e-5)


def test_a_noisy_learning_run_learns_from_the_readings_and_is_reproducible(
        tiny_library: PolicySet, monkeypatch: pytest.MonkeyPatch) -> None:
    import service.experiments.cohort_runs as cohort_runs
    from service.rl.cohort import PPOCohort
    from simulator.plant import step_batch
    from simulator.reward import compute_reward

    cohorts: list[PPOCohort] = []

    class Watched(PPOCohort):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            cohorts.append(self)

    monkeypatch.setattr(cohort_runs, "PPOCohort", Watched)
    run = Run("vanilla", "nominal", "pumps-1", 1)
    noisy, again = (execute_cohort([run], NOISY, tiny_library.zips)[0] for _ in range(2))
    np.testing.assert_array_equal(noisy["reward"], again["reward"])
    assert np.isfinite(noisy["reward"]).all() and noisy["reward"].shape == (NOISY.span,)
    plants = cohorts[0].plants
    assert (plants.sensor_noise == SIGMA).all()
    # what PPO observes is the readings, not the true levels
    observed, _ = cohorts[0].state()
    np.testing.assert_array_equal(observed, plants.measured)
    assert 0 < np.abs(observed - plants.levels).max() < 6 * SIGMA
    # the plant's reward is the true levels' (the readings' would differ)
    before = plants.levels.copy()
    valves = np.ones((1, 1, 6), dtype=np.float32)
    out = cohorts[0].step_plants(valves)
    assert not out["done_rows"].size  # (this seed's episode goes on)
    after = step_batch(before, valves.reshape(1, 6), plants.params)  # the true levels
    actions = valves.reshape(1, 6)
    expected, _ = compute_reward(np.asarray(after.levels), actions, after.supplied, plants.params)
    np.testing.assert_allclose(out["reward"], expected)
    np.testing.assert_array_equal(out["true_levels"], after.levels)


@pytest.mark.slow
def test_the_controllers_buffer_reads_with_the_noise(tiny_library: PolicySet) -> None:
    """The ``sb3`` engine's buffer run (the lockstep controller flying FuelTanksEnv): the readings are
    noisy, seeded like the cohort engine's plant (the same first reading), and reproducible."""
    from dataclasses import replace

    run = Run("buffer", "nominal", "leaks-1", 3)
    sb3, sb3_noisy = replace(CONFIG, engine="sb3"), replace(NOISY, engine="sb3")
    clean = execute_run(run, sb3, tiny_library.zips)
    noisy, again = (execute_run(run, sb3_noisy, tiny_library.zips) for _ in range(2))
    cohort = execute_cohort([run], NOISY, tiny_library.zips)[0]
    np.testing.assert_array_equal(noisy["buffer_levels"], again["buffer_levels"])
    assert not np.array_equal(noisy["buffer_levels"], clean["buffer_levels"])
    np.testing.assert_array_equal(noisy["buffer_levels"][0], cohort["buffer_levels"][0])
    assert np.isfinite(noisy["reward"]).all()


def test_zero_shot_runs_read_with_the_noise(tiny_library: PolicySet) -> None:
    from service.experiments.fmatrix import ZERO_SHOT_SEED, load_model
    from service.rl.training import evaluate

    run = Run("zero-shot", "leaks-2", "leaks-1", 0)
    noisy = execute_run(run, NOISY, tiny_library.zips)["returns"]
    model = load_model(tiny_library.zips["leaks-2"])
    expected = evaluate(model, "leaks-1", episodes=1, seed=ZERO_SHOT_SEED, sensor_noise=SIGMA)["returns"]
    np.testing.assert_array_equal(noisy, expected)
    np.testing.assert_array_equal(execute_run(run, NOISY, tiny_library.zips)["returns"], noisy)
    assert np.isfinite(noisy).all()


def test_the_identification_settings_take_the_noise(monkeypatch: pytest.MonkeyPatch) -> None:
    import service.reuse.identification as identification
    from service.experiments.twin_runs import IDENTIFY_SEED, identification_settings, identify_buffer

    assert identification_settings().sensor_noise == 0.0
    assert identification_settings(("leak",), SIGMA).sensor_noise == SIGMA
    assert identification_settings(("leak",), SIGMA).kinds == ("leak",)
    assert identification_settings((), SIGMA) == identification.IdentificationSettings(sensor_noise=SIGMA)
    calls: list[tuple[Any, Any, Any, int]] = []
    monkeypatch.setattr(identification, "identify", lambda buffer, diagnosis, settings, seed:
                        calls.append((buffer, diagnosis, settings, seed)))
    identify_buffer("buffer", ("pump",), SIGMA)
    (buffer, diagnosis, settings, seed), = calls
    assert (buffer, diagnosis, seed) == ("buffer", None, IDENTIFY_SEED)
    assert settings.sensor_noise == SIGMA and settings.kinds == ("pump",)


@pytest.mark.slow
def test_an_adapt_runs_identification_assumes_the_runs_noise(tiny_library: PolicySet,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import service.reuse.identification as identification
    from service.experiments.evaluation import adapt_run
    from service.experiments.protocol import make_trials
    from service.experiments.twin_runs import execute_adapt

    real = identification.identify
    noise_levels: list[float] = []

    def identify(buffer: Any, diagnosis: Any, settings: Any, seed: int = 0) -> Any:
        noise_levels.append(settings.sensor_noise)
        return real(buffer, diagnosis, settings, seed=seed)

    monkeypatch.setattr(identification, "identify", identify)
    table = {"leaks": ["leaks-1", "leaks-2"], "pumps": ["pumps-1", "pumps-2"]}
    trial = make_trials("single-mode", categories=("leaks", "pumps"), faults_by_category=table,
                        targets=["leaks-1"])[0]
    run = adapt_run(trial, 0, "mpc-twin")
    result = execute_adapt([run], NOISY, tiny_library.zips)[0]
    assert noise_levels == [SIGMA]
    decision = json.loads(str(result["decision"]))
    assert decision["identification"]["sensor_noise"] == SIGMA
    # the adapt run's buffer is the noisy buffer run's (the same plant, the same noise)
    buffer = execute_cohort([Run("buffer", "nominal", "leaks-1", 0)], NOISY, tiny_library.zips)[0]
    np.testing.assert_array_equal(result["reward"][:NOISY.buffer_steps], buffer["reward"])
    assert np.isfinite(result["reward"]).all()
    again = execute_adapt([run], NOISY, tiny_library.zips)[0]
    np.testing.assert_array_equal(again["reward"], result["reward"])
    clean = execute_adapt([run], CONFIG, tiny_library.zips)[0]
    assert "sensor_noise" not in json.loads(str(clean["decision"]))["identification"]
    assert noise_levels == [SIGMA, SIGMA, 0.0]


@pytest.mark.slow
def test_a_noisy_experiment_reports_its_noise(tiny_library: PolicySet, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    import service.experiments.twin_runs as twin_runs
    from service.experiments import ExperimentPlan, run_experiment, write_report

    real = twin_runs.identify_buffer
    noise_levels: list[float] = []

    def identify_buffer(buffer: Any, kinds: Any = (), sensor_noise: float = 0.0) -> Any:
        noise_levels.append(sensor_noise)
        return real(buffer, kinds, sensor_noise)

    monkeypatch.setattr(twin_runs, "identify_buffer", identify_buffer)
    table = {"leaks": ["leaks-1", "leaks-2"], "pumps": ["pumps-1", "pumps-2"]}
    plan = ExperimentPlan(splits=("single-mode",), seeds=(0,), scorers=("twin",),
                          categories=("leaks", "pumps"), targets=("leaks-1",), config=NOISY,
                          methods=("mpc-twin",))
    result = run_experiment(plan, tiny_library, tmp_path, workers=1, progress=False, faults_by_category=table)
    assert noise_levels == [SIGMA, SIGMA]  # the adapt run's identification, then the Twin-rank row's
    report = write_report(result, tmp_path)["report"].read_text()
    assert f"- sensor noise: level sensors with noise sigma = {SIGMA:g} m" in report
    assert f"from the buffer alone with level sensors with noise sigma = {SIGMA:g} m" in report
    assert "noise-free" not in report
    raw = json.loads((tmp_path / "results.json").read_text())
    assert raw["plan"]["sensor_noise"] == SIGMA and raw["plan"]["config"]["sensor_noise"] == SIGMA


def test_the_report_names_the_noise_level() -> None:
    from service.experiments.report import sensor_noise_text

    assert sensor_noise_text(0.0) == "noise-free sensors, sigma = 0 m"
    assert "sigma = 0.002 m" in sensor_noise_text(SIGMA) and "noise-free" not in sensor_noise_text(SIGMA)

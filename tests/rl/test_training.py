"""The one PPO configuration, evaluation against the rule baselines, and library training."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import VecMonitor
from typer.testing import CliRunner

from service.reuse.rules import ClosedValves, ModelPredictive, RandomValves, make_rule
from service.rl.training import (
    PPO_CONFIG,
    REWARD_SCALE,
    VALIDATION_SEED,
    ScaledReward,
    TrainJob,
    config_hash,
    evaluate,
    library_faults,
    make_ppo,
    scale_reward,
    train_many,
    train_policy,
)
from service.rl.vecenv import FuelTanksVecEnv


def test_make_ppo_builds_the_one_configuration() -> None:
    model = make_ppo(FuelTanksVecEnv(PPO_CONFIG["n_envs"], seed=0), seed=0)
    assert model.n_steps * model.n_envs == 500
    assert (model.gamma, model.gae_lambda, model.ent_coef, model.n_epochs) == (0.99, 1.0, 0.01, 10)
    assert model.clip_range(1.0) == pytest.approx(0.2)
    actor, critic = model.policy.mlp_extractor.policy_net, model.policy.mlp_extractor.value_net
    assert [m.out_features for m in actor if hasattr(m, "out_features")] == [96, 96]
    assert [m.out_features for m in critic if hasattr(m, "out_features")] == [96, 96]
    assert type(actor[1]).__name__ == "Tanh"
    # a single env gets the whole 500-step rollout
    assert make_ppo(FuelTanksVecEnv(1, seed=0), seed=0).n_steps == 500
    with pytest.raises(ValueError, match="unknown PPO settings"):
        make_ppo(FuelTanksVecEnv(1, seed=0), seed=0, learning_rat=1e-3)


def test_a_fresh_policy_starts_with_its_valves_closed() -> None:
    env = FuelTanksVecEnv(PPO_CONFIG["n_envs"], seed=0)
    model = make_ppo(env, seed=0)
    levels = env.reset()
    with torch.no_grad():
        probs = model.policy.get_distribution(model.policy.obs_to_tensor(levels)[0]).distribution.probs
    np.testing.assert_allclose(probs.numpy(), PPO_CONFIG["initial_open_probability"], atol=0.01)
    actions, _ = model.predict(levels, deterministic=True)
    assert not actions.any()
    # without the prior SB3's initialisation opens each valve with probability 1/2
    plain = make_ppo(env, seed=0, initial_open_probability=None)
    with torch.no_grad():
        plain_probs = plain.policy.get_distribution(plain.policy.obs_to_tensor(levels)[0]).distribution.probs
    np.testing.assert_allclose(plain_probs.numpy(), 0.5, atol=0.01)
    with pytest.raises(ValueError, match="initial_open_probability"):
        make_ppo(env, seed=0, initial_open_probability=1.0)


def test_a_stored_policy_keeps_its_weights_when_loaded() -> None:
    from library_store.serialization import load_ppo, model_to_bytes

    trained = make_ppo(FuelTanksVecEnv(2, seed=0), seed=0, initial_open_probability=0.5)
    loaded = load_ppo(model_to_bytes(trained))
    np.testing.assert_array_equal(loaded.policy.action_net.bias.detach().numpy(), 0.0)


def test_rewards_reach_ppo_scaled_while_episode_returns_stay_in_plant_units() -> None:
    raw = VecMonitor(FuelTanksVecEnv(2, seed=3))
    scaled = ScaledReward(VecMonitor(FuelTanksVecEnv(2, seed=3)), REWARD_SCALE)
    raw.reset()
    scaled.reset()
    closed = np.zeros((2, 6), dtype=np.int8)
    for _ in range(400):
        _, r_raw, _, info_raw = raw.step(closed)
        _, r_scaled, _, info_scaled = scaled.step(closed)
        np.testing.assert_allclose(r_scaled, r_raw * REWARD_SCALE)
        np.testing.assert_allclose(scale_reward(r_raw), r_scaled)
        for a, b in zip(info_raw, info_scaled, strict=True):
            if "episode" in a:
                assert b["episode"]["r"] == pytest.approx(a["episode"]["r"])
                assert a["episode"]["r"] > 100  # plant units, not scaled


def test_evaluation_is_seeded_and_ranks_the_rules_as_expected() -> None:
    closed = evaluate(ClosedValves(), None, episodes=3, seed=5)
    assert closed == evaluate(ClosedValves(), None, episodes=3, seed=5)
    assert closed["returns"] != evaluate(ClosedValves(), None, episodes=3, seed=6)["returns"]
    random = evaluate(RandomValves(seed=0), None, episodes=3, seed=5)
    assert random["mean_return"] < closed["mean_return"]
    assert set(closed["components"]) >= {"centre", "activity", "spread", "level", "deficit"}
    assert closed["components"]["activity"] == 0.0
    with pytest.raises(ValueError, match="closed"):
        make_rule("open-everything")


def test_model_predictive_reference_beats_closed_valves_on_a_leak() -> None:
    closed = evaluate(ClosedValves(), "leaks-1", episodes=2, seed=1)
    mpc = evaluate(ModelPredictive("leaks-1", horizon=5), "leaks-1", episodes=2, seed=1)
    assert mpc["mean_return"] > closed["mean_return"] + 10


def test_library_faults_always_start_with_nominal() -> None:
    assert [f.name for f in library_faults("all")][:2] == ["nominal", "valves25-1"]
    assert len(library_faults("all")) == 17
    expected = ["nominal"] + [f"valves50-{i}" for i in range(1, 5)]
    assert [f.name for f in library_faults("valves50")] == expected
    assert [f.name for f in library_faults("0,5,9")] == ["nominal", "valves50-1", "leaks-1"]
    with pytest.raises(ValueError, match="category"):
        library_faults("0,banana")


def test_config_hash_depends_on_configuration_and_budget() -> None:
    assert config_hash() == config_hash(dict(PPO_CONFIG))
    assert config_hash(steps=40_000) != config_hash(steps=80_000)
    assert config_hash({**PPO_CONFIG, "learning_rate": 1.0}) != config_hash()
    job = TrainJob(fault="leaks-1", seed=0, steps=1000)
    assert job.name == "leaks-1" and job.hyperparameters()["config_hash"] == job.config_hash


@pytest.mark.slow
def test_short_training_improves_on_the_untrained_policy() -> None:
    # on a leak, where closed valves (the untrained policy's deterministic action) lose a lot
    untrained = make_ppo(FuelTanksVecEnv(PPO_CONFIG["n_envs"], faults="leaks-1", seed=0), seed=0)
    before = evaluate(untrained, "leaks-1", episodes=5)
    model, summary = train_policy("leaks-1", steps=20_000, seed=0, evaluate_episodes=5)
    after = evaluate(model, "leaks-1", episodes=5)
    assert after["mean_return"] > before["mean_return"] + 5
    assert summary["evaluation"]["mean_return"] == pytest.approx(after["mean_return"])
    assert summary["steps"] >= 20_000 and summary["curve"]
    assert summary["fault"] == "leaks-1"
    # the model holds the checkpoint that was best on the validation episodes
    selection = summary["selection"]
    assert 0 < selection["step"] <= summary["steps"]
    assert selection["validation_return"] == max(v for _, v in selection["history"])
    validation = evaluate(model, "leaks-1", episodes=PPO_CONFIG["select_episodes"], seed=VALIDATION_SEED)
    assert validation["mean_return"] == pytest.approx(selection["validation_return"])


@pytest.mark.slow
def test_local_workers_train_each_job_once() -> None:
    jobs = [TrainJob(fault=0, seed=0, steps=1000), TrainJob(fault="pumps-1", seed=1, steps=1000)]
    seen: list[int] = []
    results = dict(train_many(jobs, workers=2, on_progress=lambda i, s: seen.append(i)))
    assert sorted(results) == [0, 1]
    assert results[1].summary["fault"] == "pumps-1" and results[1].summary["seed"] == 1
    assert results[0].artifact[:2] == b"PK"  # an SB3 zip
    assert set(seen) <= {0, 1}


@pytest.mark.slow
def test_ftc_train_stores_policies_and_skips_them_next_time(tmp_path, monkeypatch) -> None:
    from library_store import LibraryStore
    from library_store.migrate import upgrade
    from service.cli import _build, app

    url = f"sqlite:///{tmp_path / 'library.db'}"
    upgrade(url)
    monkeypatch.setenv("FTC_DATABASE_URL", url)
    monkeypatch.setenv("FTC_DATA_DIR", str(tmp_path))
    _build()
    runner = CliRunner()
    first = runner.invoke(app, ["train", "--faults", "9", "--steps", "1000", "--workers", "1"])
    assert first.exit_code == 0, first.output
    with LibraryStore.open(url) as store:
        records = store.list_policies()
        assert sorted(r.fault_key for r in records) == sorted(["nominal", library_faults("9")[1].key])
        assert all(r.hyperparameters["config_hash"] for r in records)
        assert all(r.training["evaluation"]["episodes"] >= 5 for r in records)
    second = runner.invoke(app, ["train", "--faults", "9", "--steps", "1000", "--workers", "1"])
    assert second.exit_code == 0 and "nothing to train" in second.output
    bad = runner.invoke(app, ["train", "--faults", "nonsense"])
    assert bad.exit_code == 2 and "category" in bad.output

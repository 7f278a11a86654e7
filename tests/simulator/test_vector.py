"""The batched environments: N plants in one numpy call behave exactly as N single environments."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

import simulator  # noqa: F401
from service.rl.vecenv import FuelTanksVecEnv
from simulator.env import FuelTanksEnv, make_vector_env
from simulator.faults import CATALOGUE

from .conftest import random_fault

FAULTS = [0, 9, 13, 5]


def _singles(seed: int) -> list[FuelTanksEnv]:
    envs = [FuelTanksEnv(fault=f, max_episode_steps=40) for f in FAULTS]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    return envs


def test_sb3_vecenv_equals_single_envs_with_autoreset() -> None:
    vec = FuelTanksVecEnv(len(FAULTS), faults=FAULTS, seed=11, max_episode_steps=40)
    obs = vec.reset()
    singles = _singles(11)
    np.testing.assert_array_equal(obs, [env.levels for env in singles])
    rng = np.random.default_rng(0)
    dones_seen = 0
    for _ in range(100):  # crosses the 40-step horizon twice
        actions = rng.integers(0, 2, (len(FAULTS), 6))
        obs, rewards, dones, infos = vec.step(actions)
        for i, env in enumerate(singles):
            s_obs, s_reward, s_term, s_trunc, s_info = env.step(actions[i])
            assert rewards[i] == pytest.approx(s_reward, abs=1e-12)
            assert dones[i] == (s_term or s_trunc)
            assert infos[i]["components"] == pytest.approx(s_info["components"], abs=1e-12)
            assert infos[i]["fault"] == CATALOGUE[FAULTS[i]].name
            if dones[i]:
                dones_seen += 1
                np.testing.assert_allclose(infos[i]["terminal_observation"], s_obs, atol=1e-15)
                assert infos[i]["TimeLimit.truncated"] == (s_trunc and not s_term)
                s_obs, _ = env.reset()
            np.testing.assert_allclose(obs[i], s_obs, atol=1e-15)
    assert dones_seen >= 2 * len(FAULTS)


def test_batched_plant_equals_single_plants_on_random_faults() -> None:
    rng = np.random.default_rng(3)
    faults = [random_fault(rng) for _ in range(16)]
    vec = FuelTanksVecEnv(16, faults=faults, seed=0, step_infos=False)
    vec.reset()
    singles = [FuelTanksEnv(fault=f) for f in faults]
    for i, env in enumerate(singles):
        env.reset(seed=i)
    for _ in range(80):
        actions = rng.integers(0, 2, (16, 6))
        obs, rewards, dones, _ = vec.step(actions)
        for i, env in enumerate(singles):
            s_obs, s_reward, s_term, s_trunc, _ = env.step(actions[i])
            if s_term or s_trunc:
                s_obs, _ = env.reset()
            np.testing.assert_array_equal(obs[i], s_obs)
            assert rewards[i] == pytest.approx(s_reward, abs=1e-12)


def test_vecenv_inject_fault_options_and_attributes() -> None:
    vec = FuelTanksVecEnv(3, seed=0)
    vec.set_options({"levels": [0.5] * 6, "fault": 9})
    obs = vec.reset()
    np.testing.assert_array_equal(obs, np.full((3, 6), 0.5))
    assert [f.name for f in vec.get_attr("fault")] == ["leaks-1"] * 3
    vec.reset()
    assert [f.name for f in vec.get_attr("fault")] == ["nominal"] * 3  # options are used once
    levels = vec.get_attr("levels")
    vec.env_method("inject_fault", 13, indices=[1])
    assert [f.name for f in vec.get_attr("fault")] == ["nominal", "pumps-1", "nominal"]
    np.testing.assert_array_equal(vec.get_attr("levels"), levels)
    with pytest.raises(AttributeError, match="known"):
        vec.get_attr("gravity")
    with pytest.raises(ValueError, match="one fault per plant"):
        FuelTanksVecEnv(3, faults=[0, 1])


def test_gymnasium_vector_env_same_step_autoreset() -> None:
    env = make_vector_env(4, faults=FAULTS, seed=11, max_episode_steps=40)
    assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, info = env.reset()
    singles = _singles(11)
    np.testing.assert_array_equal(obs, [s.levels for s in singles])
    rng = np.random.default_rng(0)
    for _ in range(45):
        actions = rng.integers(0, 2, (4, 6))
        obs, rewards, terminations, truncations, infos = env.step(actions)
        assert infos["components"]["level"].shape == (4,)
        for i, single in enumerate(singles):
            s_obs, s_reward, s_term, s_trunc, _ = single.step(actions[i])
            assert rewards[i] == pytest.approx(s_reward, abs=1e-12)
            if s_term or s_trunc:
                assert infos["_final_obs"][i]
                np.testing.assert_array_equal(infos["final_obs"][i], s_obs)
                s_obs, _ = single.reset()
            np.testing.assert_array_equal(obs[i], s_obs)
    via_make = gym.make_vec("FuelTanks-v0", num_envs=2, vectorization_mode="vector_entry_point")
    assert via_make.reset(seed=0)[0].shape == (2, 6)


@pytest.mark.slow
def test_ppo_trains_on_the_vecenv() -> None:
    torch.set_num_threads(1)
    vec = FuelTanksVecEnv(8, faults=9, seed=0)
    model = PPO("MlpPolicy", vec, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=512)
    action, _ = model.predict(np.full(6, 0.9), deterministic=True)
    assert action.shape == (6,)

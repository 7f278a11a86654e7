"""Sensor noise: the observation is the sensors' reading, the plant and the reward stay the true ones."""

from __future__ import annotations

import numpy as np
import pytest

from service.rl.vecenv import FuelTanksVecEnv
from simulator.env import FuelTanksEnv
from simulator.vector import make_vector_env

FAULTS = [0, 9, 13, 5]


def _trajectory(env: FuelTanksEnv, seed: int, steps: int, episode_options: dict | None = None) -> dict:
    """Observations, true levels and rewards of ``steps`` random-valve steps over episodes."""
    actions = np.random.default_rng(seed).integers(0, 2, (steps, 6)).astype(np.int8)
    obs, info = env.reset(seed=seed, options=episode_options)
    out: dict[str, list] = {"obs": [obs], "true": [info["true_levels"]], "rewards": []}
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        out["obs"].append(obs)
        out["true"].append(info["true_levels"])
        out["rewards"].append(reward)
        if terminated or truncated:
            obs, info = env.reset(options=episode_options)
            out["obs"].append(obs)
            out["true"].append(info["true_levels"])
    return {name: np.array(values) for name, values in out.items()}


def test_zero_noise_is_the_noise_free_plant_bit_for_bit() -> None:
    plain = _trajectory(FuelTanksEnv(fault=9, max_episode_steps=60), seed=3, steps=200)
    zero = _trajectory(FuelTanksEnv(fault=9, max_episode_steps=60, sensor_noise=0.0), seed=3, steps=200)
    option = _trajectory(FuelTanksEnv(fault=9, max_episode_steps=60), 3, 200, {"sensor_noise": 0.0})
    for other in (zero, option):
        for name in ("obs", "true", "rewards"):
            np.testing.assert_array_equal(plain[name], other[name])
    np.testing.assert_array_equal(plain["obs"], plain["true"])


def test_noise_changes_the_readings_only() -> None:
    """Same seed with and without noise: the same true levels and rewards (the noise has its own stream
    and the plant integrates the true levels), readings off by about sigma."""
    sigma = 0.002
    plain = _trajectory(FuelTanksEnv(fault=9, max_episode_steps=60), seed=5, steps=600)
    noisy = _trajectory(FuelTanksEnv(fault=9, max_episode_steps=60, sensor_noise=sigma), seed=5, steps=600)
    np.testing.assert_array_equal(noisy["true"], plain["true"])
    np.testing.assert_array_equal(noisy["rewards"], plain["rewards"])
    error = noisy["obs"] - noisy["true"]
    inside = (noisy["true"] > 5 * sigma) & (noisy["true"] < 1.0 - 5 * sigma)  # away from the clipping
    assert inside.sum() > 2000
    assert np.std(error[inside]) == pytest.approx(sigma, rel=0.1)
    assert abs(np.mean(error[inside])) < 3 * sigma / np.sqrt(inside.sum())
    assert np.all((noisy["obs"] >= 0.0) & (noisy["obs"] <= 1.0))


def test_noise_is_seeded_and_clipped_to_the_tank() -> None:
    first = _trajectory(FuelTanksEnv(sensor_noise=0.01), seed=7, steps=50)
    again = _trajectory(FuelTanksEnv(sensor_noise=0.01), seed=7, steps=50)
    other = _trajectory(FuelTanksEnv(sensor_noise=0.01), seed=8, steps=50)
    np.testing.assert_array_equal(first["obs"], again["obs"])
    assert not np.array_equal(first["obs"] - first["true"], other["obs"] - other["true"])
    env = FuelTanksEnv()
    obs, info = env.reset(seed=0, options={"levels": [0.0, 0.0, 0.0, 1.0, 1.0, 1.0], "sensor_noise": 0.05})
    np.testing.assert_array_equal(info["true_levels"], [0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    assert np.all(obs[:3] >= 0.0) and np.all(obs[3:] <= 1.0) and not np.array_equal(obs, info["true_levels"])


def test_reset_option_lasts_one_episode_and_bad_values_are_named() -> None:
    env = FuelTanksEnv()
    env.reset(seed=0, options={"sensor_noise": 0.01})
    assert env.sensor_noise == 0.01
    obs, info = env.reset()
    assert env.sensor_noise == 0.0
    np.testing.assert_array_equal(obs, info["true_levels"])
    for bad in (-0.001, float("nan"), "loud"):
        with pytest.raises(ValueError, match="sensor_noise"):
            env.reset(options={"sensor_noise": bad})
    with pytest.raises(ValueError, match="sensor_noise"):
        FuelTanksEnv(sensor_noise=-1.0)


def test_batched_plants_read_the_same_noise_as_single_plants() -> None:
    """Plant i seeded s + i reads exactly what FuelTanksEnv seeded s + i reads, across autoresets."""
    sigma = 0.003
    vec = FuelTanksVecEnv(len(FAULTS), faults=FAULTS, seed=11, max_episode_steps=40, sensor_noise=sigma)
    obs = vec.reset()
    singles = [FuelTanksEnv(fault=f, max_episode_steps=40, sensor_noise=sigma) for f in FAULTS]
    first = [env.reset(seed=11 + i)[0] for i, env in enumerate(singles)]
    np.testing.assert_array_equal(obs, first)
    rng = np.random.default_rng(0)
    dones_seen = 0
    for _ in range(150):  # more readings than one noise block (NOISE_BLOCK = 64) per plant
        actions = rng.integers(0, 2, (len(FAULTS), 6))
        obs, rewards, dones, infos = vec.step(actions)
        for i, env in enumerate(singles):
            s_obs, s_reward, s_term, s_trunc, s_info = env.step(actions[i])
            assert rewards[i] == pytest.approx(s_reward, abs=1e-12)  # batch and scalar sums
            np.testing.assert_array_equal(infos[i]["true_levels"], s_info["true_levels"])
            if dones[i]:
                dones_seen += 1
                np.testing.assert_array_equal(infos[i]["terminal_observation"], s_obs)
                s_obs, _ = env.reset()
            np.testing.assert_array_equal(obs[i], s_obs)
    assert dones_seen >= 2 * len(FAULTS)


def test_gymnasium_vector_env_takes_the_noise_as_a_reset_option() -> None:
    env = make_vector_env(3, seed=2)
    obs, info = env.reset(options={"sensor_noise": [0.0, 0.01, 0.02]})
    np.testing.assert_array_equal(obs[0], info["true_levels"][0])
    assert not np.array_equal(obs[1:], info["true_levels"][1:])
    obs, _, _, _, infos = env.step(np.zeros((3, 6), dtype=np.int8))
    error = obs - infos["true_levels"]
    assert np.all(error[0] == 0.0) and np.all(error[1:] != 0.0)
    obs, info = env.reset()  # options are used once
    np.testing.assert_array_equal(obs, info["true_levels"])
    with pytest.raises(ValueError, match="3 values"):
        env.reset(options={"sensor_noise": [0.01, 0.01]})

"""FuelTanks-v0 as users drive it: checkers, seeding, options, faults mid-episode, episode end, render."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import simulator  # noqa: F401
from simulator.env import FuelTanksEnv
from simulator.faults import CATALOGUE, FaultSpecError
from simulator.reward import COMPONENTS


def test_gymnasium_and_sb3_checkers_pass_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(gym.make("FuelTanks-v0", fault=9).unwrapped)
        sb3_check_env(FuelTanksEnv(fault=13), warn=True)


def test_spaces_and_registration() -> None:
    env = gym.make("FuelTanks-v0")
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (6,), np.float64)
    assert env.action_space == gym.spaces.MultiBinary(6)
    assert env.spec is not None and env.spec.max_episode_steps == 300


def _episode(env: gym.Env, seed: int, actions: np.ndarray) -> list[tuple]:
    obs, _ = env.reset(seed=seed)
    trace = [tuple(obs)]
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        trace.append((*obs, reward, terminated, truncated))
        if terminated or truncated:
            break
    return trace


def test_same_seed_same_episode_and_different_seed_different_start() -> None:
    actions = np.random.default_rng(0).integers(0, 2, (300, 6))
    a = _episode(gym.make("FuelTanks-v0", fault=5), 7, actions)
    b = _episode(gym.make("FuelTanks-v0", fault=5), 7, actions)
    c = _episode(gym.make("FuelTanks-v0", fault=5), 8, actions)
    assert a == b and a[0] != c[0]
    start = np.array(a[0])
    assert np.all(start >= 0.8) and np.all(start <= 1.0)


def test_info_carries_components_supplied_leaked_and_fault() -> None:
    env = gym.make("FuelTanks-v0")
    env.reset(seed=0, options={"fault": "leaks-2"})
    _, reward, _, _, info = env.step(np.zeros(6, dtype=np.int8))
    assert set(info["components"]) == set(COMPONENTS)
    assert info["fault"] == "leaks-2" and info["leaked"] == pytest.approx(0.005)
    assert info["supplied"] == pytest.approx(0.02) and info["components"]["deficit"] == 0.0
    c = info["components"]
    assert reward == pytest.approx(c["level"] + 1 - abs(c["centre"]) + c["spread"] / 2 - c["activity"] / 4)


def test_reset_fault_option_lasts_one_episode_and_inject_keeps_levels() -> None:
    env = FuelTanksEnv(fault=0)
    env.reset(seed=1, options={"fault": 9})
    assert env.fault is CATALOGUE[9]
    env.reset(seed=1)
    assert env.fault is CATALOGUE[0]
    for _ in range(10):
        env.step(np.ones(6, dtype=np.int8))
    before = env.levels
    fault = env.inject_fault({"kind": "valve_stuck", "tanks": [2], "magnitude": 0.5})
    assert env.fault is fault and env.params.vmin[2] == 0.5
    np.testing.assert_array_equal(env.levels, before)
    assert env.elapsed_steps == 10
    _, _, _, _, info = env.step(np.zeros(6, dtype=np.int8))
    assert info["components"]["activity"] == pytest.approx(0.5 / 6)


def test_bad_reset_options_are_rejected_with_the_allowed_values() -> None:
    env = FuelTanksEnv()
    with pytest.raises(ValueError, match="levels"):
        env.reset(options={"levels": [0.5] * 5})
    with pytest.raises(ValueError, match=r"\[0, H\]"):
        env.reset(options={"levels": [0.5] * 5 + [1.5]})
    with pytest.raises(ValueError, match="allowed: levels, fault"):
        env.reset(options={"level": [0.5] * 6})
    with pytest.raises(FaultSpecError) as caught:
        env.reset(options={"fault": {"kind": "leak", "tanks": [9], "magnitude": 0.01}})
    assert caught.value.field == "tanks"


def _run_closed(env: gym.Env) -> tuple[int, bool, bool]:
    env.reset(options={"levels": [1.0] * 6})
    steps, truncated, terminated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = env.step(np.zeros(6, dtype=np.int8))
        steps += 1
    return steps, terminated, truncated


def test_episode_ends_by_300_steps_and_truncates_at_the_horizon() -> None:
    # full tanks hold exactly 300 steps of demand: the plant runs dry on the horizon
    steps, terminated, truncated = _run_closed(gym.make("FuelTanks-v0"))
    assert 299 <= steps <= 300 and (terminated or truncated)
    steps, terminated, truncated = _run_closed(FuelTanksEnv(max_episode_steps=50))
    assert (steps, terminated, truncated) == (50, False, True)


def test_termination_when_a_wing_runs_dry() -> None:
    env = FuelTanksEnv()
    env.reset(options={"levels": [0.0, 0.0, 0.025, 0.5, 0.5, 0.5]})
    ends = []
    for _ in range(3):
        _, _, terminated, _, info = env.step(np.zeros(6, dtype=np.int8))
        ends.append(terminated)
    # the left wing holds 0.025 m: 0.015 after one step, 0.005 (< 0.01) after two
    assert ends[:2] == [False, True]
    assert info["components"]["deficit"] > 0.0


def test_rgb_array_render_shows_a_frame() -> None:
    env = gym.make("FuelTanks-v0", render_mode="rgb_array", fault=1)
    env.reset(seed=0)
    env.step(np.array([1, 0, 1, 0, 1, 0], dtype=np.int8))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 10  # not a blank canvas
    with pytest.raises(ValueError, match="render_mode"):
        FuelTanksEnv(render_mode="human")

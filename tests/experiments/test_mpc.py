"""The model-predictive reference: it searches the 64 patterns correctly and beats closed valves."""

from __future__ import annotations

import numpy as np
import pytest

from service.reuse.experiments.mpc import VALVE_PATTERNS, MpcController
from simulator.faults import parse_fault
from simulator.plant import step
from simulator.reward import compute_reward_scalar


def _episode_return(params, choose, levels) -> float:
    x = tuple(levels)
    total = 0.0
    for _ in range(300):
        valves = choose(np.array(x))
        result = step(np.array(x), np.asarray(valves), params)
        x = result.levels
        reward, _ = compute_reward_scalar(list(x), list(valves), result.supplied, params)
        total += reward
        if sum(x[:3]) < 0.01 or sum(x[3:]) < 0.01:
            break
    return total


def test_patterns_are_all_64_distinct_valve_settings():
    assert VALVE_PATTERNS.shape == (64, 6)
    assert len({tuple(p) for p in VALVE_PATTERNS}) == 64
    assert VALVE_PATTERNS[0].sum() == 0 and VALVE_PATTERNS[1].tolist() == [1, 0, 0, 0, 0, 0]


def test_predicted_return_of_a_pattern_is_the_simulated_reward_sum():
    params = parse_fault("leaks-2").apply()
    controller = MpcController(params, horizon=4)
    levels = np.array([0.9, 0.8, 0.95, 0.85, 0.99, 0.82])
    predicted = controller.predicted_returns(levels)
    k = 37
    x, expected = levels, 0.0
    for _ in range(4):
        result = step(x, VALVE_PATTERNS[k], params)
        x = np.array(result.levels)
        reward, _ = compute_reward_scalar(list(x), list(VALVE_PATTERNS[k]), result.supplied, params)
        expected += reward
    assert predicted[k] == pytest.approx(expected, abs=1e-9)
    assert controller.act(levels).tolist() == VALVE_PATTERNS[int(np.argmax(predicted))].tolist()


@pytest.mark.parametrize("fault", ["leaks-1", "pumps-3", "valves50-1"])
def test_mpc_earns_more_than_closed_valves_over_an_episode(fault):
    params = parse_fault(fault).apply()
    levels = 1.0 - 0.2 * np.random.default_rng(0).random(6)
    controller = MpcController(params, horizon=5)
    closed = _episode_return(params, lambda x: np.zeros(6, dtype=np.int8), levels)
    mpc = _episode_return(params, controller.act, levels)
    assert mpc > closed


def test_bad_horizon_is_refused():
    with pytest.raises(ValueError, match="horizon"):
        MpcController(parse_fault("nominal").apply(), horizon=0)

"""The MPC's look-ahead gives the bits of its definition: the plain step_batch and reward loop."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.faults import CATALOGUE, parse_fault
from simulator.lookahead import PatternLookahead, plain_returns
from simulator.plant import VALVE_PATTERNS, BatchParams, PlantParams

from .conftest import random_fault, random_levels


def _batch(plants: list[PlantParams], states: np.ndarray) -> tuple[BatchParams, np.ndarray, np.ndarray]:
    """Every state with every pattern, each state on its own plant (state-major rows)."""
    p = len(VALVE_PATTERNS)
    params = BatchParams.stack([plant for plant in plants for _ in range(p)])
    return params, np.repeat(states, p, axis=0), np.tile(VALVE_PATTERNS, (len(states), 1))


@pytest.mark.parametrize("seed", range(5))
def test_lookahead_equals_the_plain_loop_on_random_faults(seed: int) -> None:
    rng = np.random.default_rng(seed)
    plants = [random_fault(rng).apply() for _ in range(12)]
    states = random_levels(rng, 12)
    params, levels, patterns = _batch(plants, states)
    for horizon, hold in ((10, 1), (6, 3), (1, 1)):
        expected = plain_returns(levels, patterns, params, horizon, hold, 0.99)
        got = PatternLookahead(params, patterns).returns(levels, horizon, hold, 0.99)
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("index", [0, 1, 5, 9, 13, 16])
def test_lookahead_equals_the_plain_loop_on_one_plant(index: int) -> None:
    """One plant for every row (the MPC of one catalogue fault); the closed phase skips the transfer
    unless two valves are stuck (then fuel moves between them)."""
    plant = CATALOGUE[index].apply()
    rng = np.random.default_rng(index)
    states = random_levels(rng, 20)
    params, levels, patterns = _batch([plant] * len(states), states)
    lookahead = PatternLookahead(params, patterns)
    assert lookahead.closed_transfer == (np.count_nonzero(plant.vmin > 0) > 1)
    expected = plain_returns(levels, patterns, params, 10, 1, 0.99)
    np.testing.assert_array_equal(lookahead.returns(levels, 10, 1, 0.99), expected)
    # reused: a second call from other states gives the same bits as the plain loop too
    other = np.repeat(random_levels(rng, 20), len(VALVE_PATTERNS), axis=0)
    np.testing.assert_array_equal(
        lookahead.returns(other, 10, 1, 0.99), plain_returns(other, patterns, params, 10, 1, 0.99)
    )


def test_patterns_must_match_the_batch() -> None:
    params = BatchParams.repeat(PlantParams(), 64)
    with pytest.raises(ValueError, match="patterns must have shape"):
        PatternLookahead(params, VALVE_PATTERNS[:10])


@pytest.mark.parametrize("stuck", [(2,), (0, 4)])
def test_one_stuck_valve_moves_no_fuel_and_two_do(stuck: tuple[int, ...]) -> None:
    """The skipped transfer is exact: with one stuck valve the closed phase equals the plain loop, and
    with two it is not skipped."""
    fault = {"kind": "valve_stuck", "tanks": list(stuck), "magnitude": 0.4}
    plant = parse_fault(fault).apply()
    states = random_levels(np.random.default_rng(7), 16)
    params, levels, patterns = _batch([plant] * len(states), states)
    lookahead = PatternLookahead(params, patterns)
    assert lookahead.closed_transfer == (len(stuck) > 1)
    np.testing.assert_array_equal(lookahead.returns(levels, 10, 1, 0.99),
                                  plain_returns(levels, patterns, params, 10, 1, 0.99))


@pytest.mark.parametrize("seed", range(3))
def test_the_internal_layout_reward_equals_compute_reward(seed: int) -> None:
    """FedReward on levels in the batched step's layout gives compute_reward's bits, also for tanks of
    other heights and areas than the spec's (every look-ahead above has unit areas)."""
    from simulator.plant import FEED_ORDER
    from simulator.reward import FedReward, compute_reward

    rng = np.random.default_rng(seed)
    plants = [random_fault(rng).apply().replace(area=rng.uniform(0.5, 2.0, 6),
                                                height=rng.uniform(0.5, 2.0, 6)) for _ in range(40)]
    params = BatchParams.stack(plants)
    levels = random_levels(rng, 40) * params.height
    levels[::7, 3] = 0.0  # an empty tank
    valves = rng.integers(0, 2, size=(40, 6))
    supplied = rng.uniform(0.0, 0.03, 40)
    reward = FedReward(params)
    fed = np.ascontiguousarray(levels.T[list(FEED_ORDER)])
    expected, _ = compute_reward(levels, valves, supplied, params)
    np.testing.assert_array_equal(reward(fed, reward.activity(valves), supplied), expected)

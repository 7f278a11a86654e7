"""The dynamics: scalar path == batched path, fuel conservation, bounds, parameter containers."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.faults import CATALOGUE
from simulator.plant import NOMINAL_PARAMS, BatchParams, PlantParams, step, step_batch

from .conftest import random_fault, random_levels


def _random_batch(seed: int, n: int) -> tuple[list[PlantParams], BatchParams, np.ndarray]:
    rng = np.random.default_rng(seed)
    params = [random_fault(rng).apply() for _ in range(n)]
    return params, BatchParams.stack(params), random_levels(rng, n)


@pytest.mark.parametrize("seed", range(4))
def test_scalar_step_equals_batched_step(seed: int) -> None:
    params, batch, levels = _random_batch(seed, 60)
    rng = np.random.default_rng(100 + seed)
    singles = [tuple(row) for row in levels]
    for _ in range(120):
        valves = rng.integers(0, 2, size=levels.shape)
        result = step_batch(levels, valves, batch)
        for i, p in enumerate(params):
            single = step(singles[i], valves[i], p)
            np.testing.assert_allclose(single.levels, result.levels[i], rtol=0, atol=1e-15)
            assert abs(single.supplied - result.supplied[i]) < 1e-15
            assert abs(single.leaked - result.leaked[i]) < 1e-15
            singles[i] = single.levels
        levels = result.levels


@pytest.mark.parametrize("seed", range(6))
def test_fuel_is_conserved_and_levels_stay_within_bounds(seed: int) -> None:
    _, batch, levels = _random_batch(seed, 400)
    rng = np.random.default_rng(seed)
    for _ in range(300):
        valves = rng.integers(0, 2, size=levels.shape)
        result = step_batch(levels, valves, batch)
        before = (levels * batch.area).sum(axis=1)
        after = (result.levels * batch.area).sum(axis=1)
        np.testing.assert_allclose(after - before, -result.supplied - result.leaked, rtol=0, atol=1e-12)
        assert result.levels.min() >= 0.0
        assert np.all(result.levels <= batch.height)
        assert result.leaked.min() >= 0.0
        levels = result.levels


def test_nominal_plant_with_closed_valves_only_feeds_the_engines() -> None:
    levels = np.full(6, 0.5)
    result = step(levels, [0] * 6, NOMINAL_PARAMS)
    # the inner tanks feed their engines (0.01 m^3/s each); nothing else moves
    assert result.levels == pytest.approx((0.5, 0.5, 0.49, 0.49, 0.5, 0.5), abs=1e-15)
    assert result.supplied == pytest.approx(0.02, abs=1e-15)
    assert result.leaked == 0.0


def test_open_valves_move_fuel_from_the_fullest_tank_to_the_others() -> None:
    levels = (0.2, 0.2, 0.9, 0.9, 0.2, 0.2)
    result = step(levels, [1, 0, 0, 0, 0, 0], NOMINAL_PARAMS)  # one open valve: no transfer
    assert result.levels[0] == pytest.approx(0.2, abs=1e-15)
    result = step(levels, [1, 0, 1, 0, 0, 0], NOMINAL_PARAMS)
    assert result.levels[0] > 0.2  # the outer tank receives from the full inner tank
    assert result.levels[2] < 0.9 - 0.01


def test_a_leak_never_takes_more_than_its_tank_holds() -> None:
    params = CATALOGUE[9].apply()  # leak 0.005 m^3/s in tank 0, whose pump the left wing does not reach
    levels: tuple[float, ...] = (0.003, 0.5, 0.5, 0.5, 0.5, 0.5)
    total_leaked = 0.0
    for _ in range(40):
        result = step(levels, [0] * 6, params)
        assert 0.0 <= result.levels[0] < levels[0]
        assert result.leaked == pytest.approx(levels[0] - result.levels[0], abs=1e-15)
        total_leaked += result.leaked
        levels = result.levels  # type: ignore[assignment]
    # Heun averages the emptying evaluation with the empty one, so the tank halves each step
    assert levels[0] < 1e-12
    assert total_leaked == pytest.approx(0.003, abs=1e-12)


def test_batch_params_containers() -> None:
    faults = [CATALOGUE[i].apply() for i in (0, 9, 13)]
    batch = BatchParams.stack(faults)
    assert batch.n == 3 and batch.vmin.shape == (3, 6) and batch.engine_demand.shape == (3, 2)
    assert batch.row(1) == faults[1]
    assert batch.take([2]).row(0) == faults[2]
    repeated = BatchParams.repeat(faults[1], 4)
    assert repeated.n == 4 and all(repeated.row(i) == faults[1] for i in range(4))
    with pytest.raises(ValueError, match="shape"):
        PlantParams(vmin=np.zeros(5))
    with pytest.raises(ValueError, match="levels"):
        step_batch(np.zeros((2, 5)), np.zeros((2, 5)), batch)
    assert NOMINAL_PARAMS.vmin.flags.writeable is False

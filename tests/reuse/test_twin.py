"""The twin: batched roll-outs of PPO policies and rules that match the environment's episodes."""

from __future__ import annotations

import numpy as np
import pytest

from service.reuse.identification import IdentificationSettings, identify
from service.reuse.rules import ClosedValves
from service.reuse.twin import Twin, start_levels
from service.rl.training import evaluate
from simulator.faults import CATALOGUE, parse_fault
from simulator.plant import NOMINAL_PARAMS
from tests.reuse import constant_policy, make_model
from tests.reuse.test_identification import random_valve_buffer


@pytest.mark.parametrize("fault", [CATALOGUE[i] for i in (0, 6, 9, 15)], ids=lambda f: f.name)
def test_a_perfect_twin_gives_the_environments_returns(fault) -> None:
    ppo = make_model(seed=3)  # a real SB3 policy with the plant's spaces
    rule = ClosedValves()
    returns = Twin.from_fault(fault).returns([ppo, rule, ppo.policy], start_levels(range(4)))
    assert returns.shape == (3, 1, 4)
    for row, controller in ((0, ppo), (1, rule)):
        expected = evaluate(controller, fault=fault, episodes=4, seed=0)["returns"]
        np.testing.assert_allclose(returns[row, 0], expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(returns[2], returns[0])  # a model or its policy: the same actor


def test_each_plant_uses_its_own_parameters() -> None:
    leak = parse_fault({"kind": "leak", "tanks": [0], "magnitude": 0.02})
    opened = constant_policy([0.9] * 6, 0.0)  # deterministic: every valve open
    twin = Twin([NOMINAL_PARAMS, leak.apply()])
    starts = start_levels([5, 6])
    both = twin.returns([opened], starts)
    alone = [Twin.from_fault(f).returns([opened], starts)[0, 0] for f in (CATALOGUE[0], leak)]
    np.testing.assert_allclose(both[0, 0], alone[0], atol=1e-12)
    np.testing.assert_allclose(both[0, 1], alone[1], atol=1e-12)
    assert np.all(both[0, 1] < both[0, 0])  # the leak shortens the flight


def test_episodes_end_when_a_wing_runs_dry_and_at_the_horizon() -> None:
    rule = ClosedValves()
    almost_dry = np.array([[0.003, 0.003, 0.003, 0.5, 0.5, 0.5]])
    one_step = Twin.from_fault(0).returns([rule], almost_dry)
    from simulator.plant import step
    from simulator.reward import compute_reward_scalar

    out = step(almost_dry[0], [0] * 6, NOMINAL_PARAMS)
    reward, _ = compute_reward_scalar(out.levels, [0] * 6, out.supplied, NOMINAL_PARAMS)
    assert one_step[0, 0, 0] == pytest.approx(reward)  # terminated after the first step
    short = Twin.from_fault(0).returns([rule], start_levels([1]), horizon=5)
    long = Twin.from_fault(0).returns([rule], start_levels([1]), horizon=300)
    assert 0 < short[0, 0, 0] < long[0, 0, 0]


def test_a_rule_is_not_asked_for_valves_after_its_own_episodes_ended() -> None:
    """MPC's plans are most of a ranking's cost and its episodes often end before a library policy's:
    the roll-out stops asking a rule once all its episodes ended, and its returns stay what they are
    alone."""
    calls = []

    class CountingClosed(ClosedValves):
        def act(self, levels: np.ndarray) -> np.ndarray:
            calls.append(len(levels))
            return super().act(levels)

    twin = Twin.from_fault("leak[1]@0.006")
    starts = start_levels(range(2))
    rule = CountingClosed()
    alone = twin.returns([rule], starts)
    asked_alone = len(calls)
    opened = constant_policy([0.9] * 6, 0.0)  # every valve open: on this leak it flies longer
    calls.clear()
    both = twin.returns([opened, rule], starts, objective="rate")
    lasted_open = both[0] / twin.returns([opened], starts)[0]  # rate x horizon / return = 300 / steps
    assert np.all(lasted_open < 300 / asked_alone)  # the policy's episodes outlast the rule's
    assert len(calls) == asked_alone
    calls.clear()
    np.testing.assert_array_equal(twin.returns([opened, rule], starts)[1], alone[0])


def test_a_twin_of_an_identification_predicts_the_true_plants_returns() -> None:
    fault = CATALOGUE[10]
    noise = 0.002
    from tests.reuse.test_identification import measured

    ident = identify(measured(random_valve_buffer(fault.apply(), seed=8), noise, seed=8),
                     settings=IdentificationSettings(sensor_noise=noise))
    controllers = [ClosedValves(), constant_policy([0.2, 0.9, 0.2, 0.9, 0.2, 0.9], 0.0)]
    starts = start_levels(range(3))
    true = Twin.from_fault(fault).returns(controllers, starts).mean(axis=(1, 2))
    point = Twin.from_identification(ident, samples=0)
    posterior = Twin.from_identification(ident, samples=6, seed=1)
    assert point.samples == 1 and posterior.samples == 6
    np.testing.assert_allclose(point.returns(controllers, starts).mean(axis=(1, 2)), true, rtol=0.01)
    sampled = posterior.returns(controllers, starts)
    assert sampled.shape == (2, 6, 3)
    np.testing.assert_allclose(sampled.mean(axis=(1, 2)), true, rtol=0.02)


def test_a_twin_needs_a_plant() -> None:
    with pytest.raises(ValueError, match="at least one plant"):
        Twin([])
    assert Twin.from_fault(0).returns([], start_levels([0])).shape == (0, 1, 1)


class _AllOpen:
    name = "open"

    def act(self, levels: np.ndarray) -> np.ndarray:
        return np.ones(np.asarray(levels).reshape(-1, 6).shape, dtype=np.int8)


def test_the_rate_objective_is_the_return_per_step_lasted_times_the_horizon() -> None:
    # on this composite fault both rules' episodes end early (a wing dry) before 300 steps: a live plant
    # would start a new episode then, so what a controller earns over a budget is its rate
    twin = Twin.from_fault("leak[1]@0.00588+leak[3]@0.00228+pump[5]@0.3166")
    starts = start_levels(range(2))
    controllers = [ClosedValves(), _AllOpen()]
    returns = twin.returns(controllers, starts, 300)
    rates = twin.returns(controllers, starts, 300, objective="rate")
    assert np.all(rates > returns)  # the episodes ended early: the rate counts only the steps they lasted
    # the steps each lasted, from the environment: rate = return / lasted * horizon
    from simulator.env import FuelTanksEnv

    for c, controller in enumerate(controllers):
        for k, levels in enumerate(starts):
            env = FuelTanksEnv(fault="leak[1]@0.00588+leak[3]@0.00228+pump[5]@0.3166")
            obs, _ = env.reset(options={"levels": levels})
            total, lasted, done = 0.0, 0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(controller.act(obs.reshape(1, -1))[0])
                total, lasted, done = total + reward, lasted + 1, terminated or truncated
            assert lasted < 300
            assert returns[c, 0, k] == pytest.approx(total, rel=1e-9)
            assert rates[c, 0, k] == pytest.approx(total / lasted * 300, rel=1e-9)
    # episodes that last the whole horizon: the rate is the return
    short = twin.returns(controllers, starts, 20), twin.returns(controllers, starts, 20, objective="rate")
    np.testing.assert_allclose(short[0], short[1])
    with pytest.raises(ValueError, match="objective"):
        twin.returns(controllers, starts, 20, objective="profit")

"""Rehearsal on the twin: per-plant posterior plants, the step and wall bounds, a bad start improves, and
what comes out is an SB3 policy of the project's spaces."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from library_store.serialization import (
    check_signature,
    expected_spaces,
    inspect_artifact,
    load_ppo,
    model_to_bytes,
    signature_of,
)
from service.control.rehearsal import RehearsalSettings, StateDictActor, imitate, rehearse, teacher_states
from service.reuse.buffer import collect_buffer
from service.reuse.identification import PARAMETER_NAMES, Identification, fault_to_theta
from service.reuse.rules import ModelPredictive
from service.reuse.twin import Twin
from service.rl.cohort import CohortRun, PPOCohort, fresh_weights
from simulator.faults import parse_fault

#: A deliberately bad start: every valve open with probability 0.6 (deterministically all open).
OPEN_PRIOR = 0.6


def perfect_identification(fault: object, thetas: np.ndarray | None = None) -> Identification:
    """An identification that knows ``fault`` (every posterior sample is the fault), or whose posterior
    samples are the given parameter vectors."""
    fault = parse_fault(fault)
    theta = fault_to_theta(fault)
    samples = np.tile(theta, (4, 1)) if thetas is None else np.asarray(thetas, dtype=np.float64)
    return Identification(
        fault=fault, estimate={n: float(theta[p]) for p, n in enumerate(PARAMETER_NAMES)},
        uncertainty={n: 0.0 for n in PARAMETER_NAMES}, unidentified=(), residuals={}, explained=True,
        diagnosis_agrees=None, samples=samples,
    )


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_posterior_draws_reach_the_plants_of_one_run() -> None:
    thetas = np.tile(fault_to_theta(None), (2, 1))
    thetas[0, 6 + 1], thetas[1, 6 + 1] = 0.002, 0.02  # two leaks of tank 1
    identification = perfect_identification("leaks-2", thetas)
    draws = Twin.from_identification(identification, samples=2, seed=0).params
    cohort = PPOCohort([CohortRun(identification.fault, 0, plant_params=draws)], n_envs=2)
    cohort.reset()
    start = cohort.state()[0]
    out = cohort.step_plants(np.zeros((1, 2, 6), dtype=np.float32))
    drop = start[:, 1] - out["obs"][:, 1]
    np.testing.assert_allclose(np.sort(drop), [0.002, 0.02], atol=1e-12)  # each plant its own leak
    assert sorted(out["leaked"]) == pytest.approx([0.002, 0.02])


def test_the_step_bound_counts_every_learner_in_whole_rollouts() -> None:
    identification = perfect_identification("pumps-2")
    settings = RehearsalSettings(steps=2_600, plants=5, samples=2, eval_horizon=20, select_every=0,
                                 wall_s=1e6, imitation=False)
    result = rehearse([None, fresh_weights(3, [96, 96], 0.3)], identification, settings)
    assert result.learners == 2 and result.steps_per_learner == 1_000 and result.steps == 2_000
    assert result.updates == 2 and result.stopped_by == "steps"
    assert result.steps <= settings.steps
    assert [h["stage"] for h in result.history] == ["start", "start", "ppo", "ppo"]
    assert result.after.low >= result.before.low  # never below the best start on its twin
    assert result.to_dict()["steps"] == 2_000


def test_the_wall_bound_is_checked_between_rollouts() -> None:
    identification = perfect_identification("valves50-1")
    settings = RehearsalSettings(steps=100_000, plants=5, samples=1, eval_horizon=10, select_every=0,
                                 wall_s=0.0, imitation=False)
    ticks = itertools.count()
    stopped = rehearse(None, identification, settings, clock=lambda: float(next(ticks)))
    assert stopped.updates == 0 and stopped.steps == 0 and stopped.stopped_by == "wall"
    assert stopped.checkpoint == 0 and stopped.after == stopped.before  # the start itself comes back
    # a fake clock of 1 s per reading: about three rollouts fit in 10 s, never the 200 the steps allow
    ticks = itertools.count()
    bounded = rehearse(None, identification, RehearsalSettings(**{**settings.__dict__, "wall_s": 10.0}),
                       clock=lambda: float(next(ticks)))
    assert bounded.stopped_by == "wall" and 1 <= bounded.updates <= 5
    assert bounded.steps == bounded.updates * 500


def test_rehearsing_a_bad_start_on_a_perfect_twin_improves_its_twin_return() -> None:
    identification = perfect_identification("leaks-1")
    bad = fresh_weights(0, [96, 96], OPEN_PRIOR)
    settings = RehearsalSettings(steps=2_000, plants=10, samples=2, select_every=1_000, wall_s=1e6,
                                 imitation=False)  # PPO's own contribution
    result = rehearse(bad, identification, settings)
    assert result.improved and result.after.mean > result.before.mean + 5.0
    assert result.checkpoint > 0 and result.history[0]["stage"] == "start"
    # the kept checkpoint's twin evaluation is what its deterministic actions score on the twin
    twin = Twin.from_identification(identification, samples=settings.samples, seed=settings.seed + 1)
    again = twin.returns([result.model], result.start_levels, settings.eval_horizon).mean()
    assert again == pytest.approx(result.after.mean, abs=1e-6)
    kept = StateDictActor(result.policy_state).act(result.start_levels)
    predicted, _ = result.model.predict(result.start_levels, deterministic=True)
    np.testing.assert_array_equal(kept, predicted)


def test_imitation_copies_the_mpc_teacher_on_the_twin_plants() -> None:
    identification = perfect_identification("leaks-1")
    settings = RehearsalSettings(plants=4, imitation_steps=60, imitation_epochs=30)
    plants = Twin.from_identification(identification, samples=4, seed=0).params
    starts = np.random.default_rng(0).uniform(0.1, 0.6, (4, 6))  # part-drained: MPC moves fuel from there
    levels, valves = teacher_states(identification, plants, starts, settings)
    assert levels.shape == valves.shape == (240, 6) and valves.mean() > 0.1
    np.testing.assert_array_equal(levels[:4], starts)
    cohort = PPOCohort([CohortRun(identification.fault, 0)], n_envs=4)

    def agreement() -> float:
        return float((StateDictActor(cohort.state_dict(0)).act(levels) == valves).mean())

    before = agreement()
    imitate(cohort, levels, valves, settings)
    assert agreement() > before + 0.05  # before: all closed, right where MPC keeps a valve closed


def test_a_dagger_round_has_mpc_label_the_states_each_clone_reaches() -> None:
    identification = perfect_identification("leaks-1")
    settings = RehearsalSettings(plants=3, imitation_steps=40)
    plants = Twin.from_identification(identification, samples=3, seed=0).params
    starts = np.random.default_rng(1).uniform(0.1, 0.6, (3, 6))
    teacher_levels, _ = teacher_states(identification, plants, starts, settings)
    # two learners: one keeps every valve closed, one opens every valve
    cohort = PPOCohort([CohortRun(identification.fault, 0, fresh_weights(0, [96, 96], 0.1)),
                        CohortRun(identification.fault, 1, fresh_weights(1, [96, 96], 0.9))], n_envs=3)
    levels, labels = teacher_states(identification, plants, starts, settings, student=cohort)
    assert levels.shape == labels.shape == (40 * 2 * 3, 6)
    np.testing.assert_array_equal(levels[:6], np.vstack([starts, starts]))  # each clone's own copy
    mpc = ModelPredictive(identification.fault, horizon=settings.mpc_horizon)
    np.testing.assert_array_equal(labels, mpc.act(levels))  # MPC's valves where the clones went
    closed, opened = levels.reshape(40, 2, 3, 6)[:, 0], levels.reshape(40, 2, 3, 6)[:, 1]
    assert not np.array_equal(closed, opened)  # the clones, not MPC, chose where the plants went
    assert not np.array_equal(closed.reshape(-1, 6), teacher_levels)


@pytest.mark.slow
def test_dagger_rounds_bring_the_clone_closer_to_mpc_on_the_twin() -> None:
    """On a leak with a stuck valve (docs/performance.md, "Rehearsal on the twin") a clone of MPC's own
    states falls short of MPC; cloning again where the clone goes closes most of the gap."""
    identification = perfect_identification("leak[1,3]@0.00998+valve_stuck[0]@0.4353")
    twin = Twin.from_identification(identification, samples=1, seed=0)
    starts = np.random.default_rng(2).uniform(0.3, 0.9, (4, 6))
    mpc = float(twin.returns([ModelPredictive(identification.fault)], starts).mean())
    returns = {}
    for rounds in (1, 4):
        settings = RehearsalSettings(steps=0, plants=10, samples=1, imitation_rounds=rounds, wall_s=1e6)
        result = rehearse(None, identification, settings)
        returns[rounds] = float(twin.returns([result.model], starts).mean())
        assert result.imitation_steps == rounds * settings.imitation_steps * settings.plants
    assert returns[4] > returns[1] and mpc - returns[4] < 0.5 * (mpc - returns[1])


def test_the_result_is_an_sb3_policy_of_the_project_spaces_and_starts_from_the_buffer() -> None:
    start = PPOCohort([CohortRun(None, 0)]).to_sb3(0)
    buffer = collect_buffer(start, "valves25-1", steps=60, seed=2)
    settings = RehearsalSettings(steps=500, plants=10, samples=2, eval_horizon=30, eval_starts=3,
                                 imitation=True, imitation_steps=20, imitation_epochs=2, imitation_rounds=2,
                                 wall_s=1e6)
    result = rehearse(start, perfect_identification("valves25-1"), settings, buffer=buffer)
    np.testing.assert_array_equal(result.start_levels[-1], buffer.levels[-1])  # the most recent state
    assert result.imitation_steps == 2 * 20 * 10 and result.steps == 500  # both rounds' twin steps
    observation, action = expected_spaces()
    assert result.model.observation_space == observation and result.model.action_space == action
    content = model_to_bytes(result.model)
    check_signature(inspect_artifact(content).spaces, signature_of(observation, action))
    loaded = load_ppo(content)
    for name, tensor in result.policy_state.items():
        np.testing.assert_array_equal(loaded.policy.state_dict()[name].numpy(), tensor.numpy())
    with pytest.raises(ValueError, match="not a policy of the one configuration"):
        rehearse({"action_net.bias": torch.zeros(6)}, perfect_identification("valves25-1"), settings)

"""The PPO cohort: SB3's algorithm for many runs at once, run by run the same as SB3 and as each other."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger

from service.rl.cohort import CohortRollout, CohortRun, PPOCohort, fresh_weights
from service.rl.training import (
    PPO_CONFIG,
    REWARD_SCALE,
    VALIDATION_SEED,
    TrainJob,
    evaluate,
    make_ppo,
    plan_tasks,
    train_cohort,
    train_many,
)
from service.rl.vecenv import FuelTanksVecEnv


class _Nothing(BaseCallback):
    def _on_step(self) -> bool:
        return True


def _sb3_rollout(fault: object, seed: int):
    """An SB3 PPO with the one configuration, its initial weights, and one rollout it collected."""
    model = make_ppo(FuelTanksVecEnv(PPO_CONFIG["n_envs"], faults=fault, seed=seed), seed=seed)
    model.set_logger(Logger(folder=None, output_formats=[]))
    initial = {k: v.clone() for k, v in model.policy.state_dict().items()}
    callback = _Nothing()
    callback.init_callback(model)
    model._setup_learn(500, None)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    return model, initial


def _as_cohort_rollout(buffers: list[RolloutBuffer]) -> CohortRollout:
    def stack(name: str) -> torch.Tensor:
        return torch.stack([torch.as_tensor(getattr(b, name), dtype=torch.float32) for b in buffers])

    rollout = CohortRollout(stack("observations"), stack("actions"), stack("rewards"),
                            stack("episode_starts"), stack("values"), stack("log_probs"),
                            last_values=None, last_dones=None)  # type: ignore[arg-type]
    rollout.returns, rollout.advantages = stack("returns"), stack("advantages")
    return rollout


def test_one_update_equals_sb3_train_on_the_same_rollout_and_minibatch_order() -> None:
    torch.set_num_threads(1)
    first, first_initial = _sb3_rollout("leaks-1", 3)
    second, second_initial = _sb3_rollout("pumps-2", 4)
    cohort = PPOCohort([CohortRun("leaks-1", 3, first_initial), CohortRun("pumps-2", 4, second_initial)])
    rollout = _as_cohort_rollout([first.rollout_buffer, second.rollout_buffer])
    # SB3 draws each epoch's permutation from the global numpy generator
    orders = []
    for seed in (11, 12):
        np.random.seed(seed)
        orders.append([np.random.permutation(500) for _ in range(PPO_CONFIG["n_epochs"])])
    permutations = np.stack([np.stack([orders[0][e], orders[1][e]]) for e in range(PPO_CONFIG["n_epochs"])])
    cohort.update(rollout, permutations)
    for run, (model, seed, initial) in enumerate(((first, 11, first_initial), (second, 12, second_initial))):
        np.random.seed(seed)
        model.train()
        expected = model.policy.state_dict()
        for name, tensor in cohort.state_dict(run).items():
            moved = (expected[name] - initial[name]).abs().max().item()
            assert moved > 1e-4 or name == "action_net.bias"  # the update really changed the weights
            np.testing.assert_allclose(tensor.numpy(), expected[name].numpy(), atol=2e-6, err_msg=name)


def test_returns_and_advantages_are_sb3s() -> None:
    rng = np.random.default_rng(0)
    T, E = 50, 10
    rewards = rng.normal(size=(T, E)).astype(np.float32)
    values = rng.normal(size=(T, E)).astype(np.float32)
    starts = (rng.random((T, E)) < 0.05).astype(np.float32)
    last_values = rng.normal(size=E).astype(np.float32)
    last_dones = (rng.random(E) < 0.3)
    buffer = RolloutBuffer(T, FuelTanksVecEnv(1).observation_space, FuelTanksVecEnv(1).action_space,
                           gamma=0.99, gae_lambda=1.0, n_envs=E)
    buffer.rewards, buffer.values, buffer.episode_starts = rewards.copy(), values.copy(), starts.copy()
    buffer.compute_returns_and_advantage(torch.as_tensor(last_values), last_dones)
    cohort = PPOCohort([CohortRun(None, 0)])
    t = torch.as_tensor
    rollout = CohortRollout(t(np.zeros((1, T, E, 6))), t(np.zeros((1, T, E, 6))), t(rewards[None]),
                            t(starts[None]),
                            t(values[None]), t(np.zeros((1, T, E))), t(last_values[None]),
                            t(last_dones[None].astype(np.float32)))
    cohort.compute_returns(rollout)
    np.testing.assert_allclose(rollout.advantages[0].numpy(), buffer.advantages, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rollout.returns[0].numpy(), buffer.returns, rtol=1e-5, atol=1e-5)


def test_plants_follow_the_vec_env_and_time_limits_are_bootstrapped() -> None:
    cohort = PPOCohort([CohortRun("valves50-1", 5), CohortRun(None, 9)], max_episode_steps=7)
    cohort.reset()
    first = FuelTanksVecEnv(10, faults="valves50-1", seed=5).reset()
    np.testing.assert_array_equal(cohort.state()[0][:10], first)
    np.testing.assert_array_equal(cohort.state()[0][10:], FuelTanksVecEnv(10, seed=9).reset())
    raw: list[np.ndarray] = []
    timeouts: list[tuple[int, int, np.ndarray]] = []

    def on_step(out: dict) -> None:
        raw.append(out["reward"].copy())
        done = out["done_rows"]
        timed_out = out["truncated"][done] & ~out["terminated"][done]
        for row, levels in zip(done[timed_out], out["final_levels"][timed_out], strict=True):
            timeouts.append((len(raw) - 1, row, levels))

    rollout = cohort.collect(on_step)
    assert timeouts, "a 7-step horizon must time out within a 50-step rollout"
    expected = np.stack(raw).astype(np.float32) * REWARD_SCALE  # (T, R*E)
    with torch.no_grad():
        for step, row, levels in timeouts:
            r, i = divmod(int(row), cohort.n_envs)
            value = cohort.values(torch.as_tensor(np.tile(levels, (2, 1, 1)), dtype=torch.float32))[r, 0]
            expected[step, row] += cohort.gamma * float(value)
    got = rollout.rewards.permute(1, 0, 2).reshape(cohort.n_steps, -1).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    # an episode start follows every end
    starts = rollout.episode_starts.permute(1, 0, 2).reshape(cohort.n_steps, -1).numpy()
    for step, row, _ in timeouts:
        if step + 1 < cohort.n_steps:
            assert starts[step + 1, row] == 1.0


def test_a_run_does_not_depend_on_its_cohort() -> None:
    torch.set_num_threads(1)
    alone = PPOCohort([CohortRun("leaks-2", 1)])
    together = PPOCohort([CohortRun("pumps-1", 0), CohortRun("leaks-2", 1), CohortRun(None, 2)])
    for cohort in (alone, together):
        cohort.learn(1000)
    a, b = alone.state_dict(0), together.state_dict(1)
    for name in a:
        np.testing.assert_allclose(a[name].numpy(), b[name].numpy(), atol=1e-5, err_msg=name)
    np.testing.assert_allclose(alone.state()[0], together.state()[0][10:20])



def test_a_fixed_run_flies_its_controller_and_leaves_the_others_alone() -> None:
    """A live gate's rollback in a learning cohort: from the step it is fixed, the run's valves are its
    controller's (here: every valve closed, given the levels it sees); the other runs' rollouts are the
    ones they collect without it."""
    torch.set_num_threads(1)
    runs = [CohortRun("leaks-2", 1), CohortRun("pumps-1", 0)]
    free, fixed = PPOCohort(runs, n_envs=2), PPOCohort(runs, n_envs=2)
    seen: list[np.ndarray] = []

    def closed(levels: np.ndarray) -> np.ndarray:
        seen.append(levels.copy())
        return np.zeros((2, 6), dtype=np.float32)

    fixed.fixed[1] = closed
    a, b = free.collect(), fixed.collect()
    assert not torch.any(b.actions[1]) and torch.any(a.actions[1])  # the free run opens valves
    np.testing.assert_array_equal(a.actions[0].numpy(), b.actions[0].numpy())
    np.testing.assert_array_equal(a.rewards[0].numpy(), b.rewards[0].numpy())
    assert len(seen) == fixed.n_steps
    np.testing.assert_allclose(np.stack(seen), b.levels[1].numpy(), atol=1e-6)  # the run's own levels
def test_per_plant_parameters_reach_the_plants_and_last_across_resets() -> None:
    from simulator.faults import parse_fault

    leaky = parse_fault("leaks-2").apply()  # leak in tank 1
    per_plant = [leaky if i % 2 else None for i in range(4)]
    cohort = PPOCohort([CohortRun(None, 3, plant_params=per_plant), CohortRun(None, 4)], n_envs=4,
                       max_episode_steps=5)
    np.testing.assert_array_equal(cohort.plants.params.leak[:, 1], [0, 0.005, 0, 0.005, 0, 0, 0, 0])
    cohort.reset()
    start = cohort.state()[0]
    seen: list[dict] = []
    closed = np.zeros((2, 4, 6), dtype=np.float32)
    for _ in range(12):  # two resets of the 5-step episodes on the way
        seen.append(cohort.step_plants(closed))
    leaked = np.sum([out["leaked"] for out in seen], axis=0)
    assert np.all(leaked[[1, 3]] > 0.02) and np.all(leaked[[0, 2, 4, 5, 6, 7]] == 0.0)
    # valves closed, tank 2 feeding the left engine: tank 1 holds on the nominal plants, leaks on the others
    drop = start[:4, 1] - seen[0]["obs"][:4, 1]
    np.testing.assert_allclose(drop, [0.0, 0.005, 0.0, 0.005], atol=1e-12)
    assert cohort.plants.params.leak[1, 1] == 0.005  # kept by the resets
    with pytest.raises(ValueError, match="one entry per plant"):
        PPOCohort([CohortRun(None, 0, plant_params=[leaky])], n_envs=4)


def test_fresh_weights_are_closed_by_default_and_leave_as_an_sb3_policy() -> None:
    weights = fresh_weights(0, [96, 96], 0.08)
    w = weights["mlp_extractor.policy_net.2.weight"]
    np.testing.assert_allclose((w @ w.T).numpy(), 2.0 * np.eye(96), atol=1e-4)  # orthogonal, gain sqrt(2)
    cohort = PPOCohort([CohortRun("leaks-3", 0), CohortRun(None, 1)])
    levels = FuelTanksVecEnv(10, faults="leaks-3", seed=0).reset()
    model = cohort.to_sb3(0)
    actions, _ = model.predict(levels, deterministic=True)
    assert not actions.any()
    with torch.no_grad():
        probs = model.policy.get_distribution(model.policy.obs_to_tensor(levels)[0]).distribution.probs
        both = torch.as_tensor(np.stack([levels, levels]), dtype=torch.float32)
        mine = torch.sigmoid(cohort.logits(both))[0]
    np.testing.assert_allclose(probs.numpy(), mine.numpy(), atol=1e-6)
    np.testing.assert_allclose(mine.numpy(), 0.08, atol=0.01)
    with pytest.raises(ValueError, match="initial_open_probability"):
        fresh_weights(0, [96, 96], 1.5)
    with pytest.raises(ValueError, match="unknown PPO settings"):
        PPOCohort([CohortRun(None, 0)], config={"learning_rat": 1e-3})
    with pytest.raises(ValueError, match="at least one run"):
        PPOCohort([])


def test_batched_evaluation_is_the_evaluation_of_the_sb3_policy() -> None:
    cohort = PPOCohort([CohortRun("pumps-3", 0), CohortRun("valves25-2", 1)])
    cohort.learn(2000)
    mine = cohort.evaluate(3, VALIDATION_SEED)
    for run, fault in enumerate(("pumps-3", "valves25-2")):
        reference = evaluate(cohort.to_sb3(run), fault, episodes=3, seed=VALIDATION_SEED)["mean_return"]
        assert mine[run] == pytest.approx(reference, abs=1e-6)


@pytest.mark.slow
def test_cohort_training_learns_and_selects_the_best_checkpoint() -> None:
    untrained = PPOCohort([CohortRun("leaks-1", 0)]).to_sb3(0)
    before = evaluate(untrained, "leaks-1", episodes=5)["mean_return"]
    # 20,000 steps on a leak: about one seed in three gets past closed valves (SB3 alike: 3 of 8 each)
    trained = train_cohort([("leaks-1", seed) for seed in range(8)], steps=20_000, config={"restarts": 1},
                           evaluate_episodes=5)
    after = [evaluate(model, "leaks-1", episodes=5)["mean_return"] for model, _ in trained]
    assert max(after) > before + 5
    for (model, summary), value in zip(trained, after, strict=True):
        assert summary["evaluation"]["mean_return"] == pytest.approx(value)
        assert summary["engine"] == "cohort" and summary["cohort_size"] == 8 and summary["curve"]
        selection = summary["selection"]
        assert selection["validation_return"] == max(v for _, v in selection["history"])
        validation = evaluate(model, "leaks-1", episodes=PPO_CONFIG["select_episodes"], seed=VALIDATION_SEED)
        assert validation["mean_return"] == pytest.approx(selection["validation_return"], abs=1e-6)


@pytest.mark.slow
def test_restarts_keep_the_run_best_on_the_validation_episodes() -> None:
    [(model, summary), (_, other)] = train_cohort([("pumps-4", 1), (None, 2)], steps=1_000,
                                                  config={"restarts": 3, "select_every": 500})
    assert summary["cohort_size"] == 6 and other["fault"] == "nominal" and other["seed"] == 2
    restarts = summary["restarts"]
    assert [r["run_seed"] for r in restarts] == [1, 1_000_004, 2_000_007]
    chosen = [r for r in restarts if r["chosen"]]
    assert len(chosen) == 1
    assert chosen[0]["validation_return"] == max(r["validation_return"] for r in restarts)
    validation = evaluate(model, "pumps-4", episodes=PPO_CONFIG["select_episodes"], seed=VALIDATION_SEED)
    assert validation["mean_return"] == pytest.approx(chosen[0]["validation_return"], abs=1e-6)
    assert summary["seed"] == 1  # the job's seed, whichever restart won


def test_jobs_are_planned_as_one_cohort_per_worker_and_sb3_jobs_alone() -> None:
    jobs = [TrainJob(fault=i, seed=0, steps=1000) for i in range(5)] + [
        TrainJob(fault=2, seed=0, steps=1000, engine="sb3"), TrainJob(fault=3, seed=0, steps=2000)]
    tasks = plan_tasks(jobs, workers=2)
    cohorts = [t.indices for t in tasks if t.jobs[0].engine == "cohort"]
    assert sorted(i for c in cohorts for i in c) == [0, 1, 2, 3, 4, 6]
    assert sorted(map(len, cohorts)) == [1, 2, 3]  # the 2,000-step job cannot share a cohort
    assert (5,) in [t.indices for t in tasks if t.jobs[0].engine == "sb3"]
    assert jobs[0].config_hash != TrainJob(fault=0, seed=0, steps=1000, engine="sb3").config_hash
    with pytest.raises(ValueError, match="engine"):
        TrainJob(fault=0, seed=0, steps=1000, engine="tf")


@pytest.mark.slow
def test_local_workers_train_cohorts() -> None:
    jobs = [TrainJob(fault=f, seed=s, steps=1000) for f, s in ((0, 0), ("pumps-1", 1), ("leaks-4", 2))]
    seen: list[int] = []
    results = dict(train_many(jobs, workers=2, on_progress=lambda i, s: seen.append(i)))
    assert sorted(results) == [0, 1, 2]
    assert [results[i].summary["fault"] for i in range(3)] == ["nominal", "pumps-1", "leaks-4"]
    restarts = PPO_CONFIG["restarts"]  # a cohort holds every restart of its jobs
    assert {results[i].summary["cohort_size"] for i in range(3)} == {restarts, 2 * restarts}
    assert all(results[i].artifact[:2] == b"PK" for i in range(3))
    assert set(seen) == {0, 1, 2}

"""Online fine-tuning: streamed transitions give SB3's own PPO update, and control never waits for it."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from library_store import serialization
from service import metrics
from service.rl.learner_process import LearnerProcess, LearnerProcessError
from service.rl.online import BehaviourPolicy, OnlineFineTuner, _Learner, _Rollout
from simulator.env import FuelTanksEnv

# A fault that empties both wings in 12-14 steps, and a time limit close to that: the stream holds
# both terminations (no bootstrap) and time-limit truncations (bootstrap from the terminal levels).
DRAINING_LEAK = {"kind": "leak", "tanks": [0, 1, 2, 3, 4, 5], "magnitude": 0.1}
TIME_LIMIT = 13


def _env() -> FuelTanksEnv:
    return FuelTanksEnv(fault=DRAINING_LEAK, max_episode_steps=TIME_LIMIT)


def _model(seed: int, n_steps: int = 64) -> PPO:
    """A small PPO of the library's shape, with a progress-dependent learning rate."""
    return PPO(
        "MlpPolicy",
        DummyVecEnv([_env]),
        n_steps=n_steps,
        batch_size=32,
        n_epochs=3,
        gae_lambda=1.0,
        ent_coef=0.01,
        learning_rate=lambda progress: 1e-3 * progress,
        seed=seed,
        device="cpu",
        policy_kwargs={"net_arch": {"pi": [32, 32], "vf": [32, 32]}, "activation_fn": nn.Tanh},
    )


def _stream(model: PPO, tuner: OnlineFineTuner, steps: int) -> dict[str, int]:
    """Drive the model's own VecEnv through the tuner, as the controller would from a live plant."""
    env = model.get_env()
    obs = env.reset()
    counts = {"terminated": 0, "truncated": 0}
    for _ in range(steps):
        decision = tuner.act(obs[0])
        new_obs, rewards, dones, infos = env.step(decision.action.reshape(1, 6))
        truncated = bool(infos[0].get("TimeLimit.truncated", False))
        terminated = bool(dones[0]) and not truncated
        next_levels = infos[0]["terminal_observation"] if dones[0] else new_obs[0]
        tuner.observe(obs[0], decision, rewards[0], next_levels, terminated, truncated)
        counts["terminated"] += terminated
        counts["truncated"] += truncated
        obs = new_obs
    return counts


def _parameters(model: PPO) -> dict[str, torch.Tensor]:
    return {name: tensor.clone() for name, tensor in model.policy.state_dict().items()}


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_lockstep_updates_equal_sb3_learn_bit_for_bit() -> None:
    """Three rollouts fed one transition at a time give exactly the parameters of ``learn()``."""
    n_steps, rollouts, seed = 64, 3, 11
    reference = _model(seed, n_steps)
    reference.learn(total_timesteps=n_steps * rollouts)

    model = _model(seed, n_steps)
    before = _parameters(model)
    tuner = OnlineFineTuner(model, lockstep=True, total_timesteps=n_steps * rollouts)
    counts = _stream(model, tuner, n_steps * rollouts)

    assert counts["terminated"] > 0 and counts["truncated"] > 0, counts
    assert tuner.updates == rollouts and tuner.version == rollouts
    expected, got = _parameters(reference), _parameters(model)
    assert any(not torch.equal(before[name], got[name]) for name in got), "nothing was learned"
    for name in expected:
        assert torch.equal(expected[name], got[name]), name
    expected_adam = reference.policy.optimizer.state_dict()["state"]
    got_adam = model.policy.optimizer.state_dict()["state"]
    for index in expected_adam:
        assert torch.equal(expected_adam[index]["exp_avg"], got_adam[index]["exp_avg"])


def test_each_transition_carries_the_weights_version_that_chose_it() -> None:
    model = _model(seed=3, n_steps=32)
    tuner = OnlineFineTuner(model, lockstep=True)
    first = tuner.behaviour
    levels = np.full(6, 0.9)
    assert tuner.act(levels).version == 0
    reports = []
    for _ in range(2):
        for _ in range(32):
            decision = tuner.act(levels)
            report = tuner.observe(levels, decision, 1.0, levels - 0.01, False, False)
        reports.append(report)
    assert [r.version for r in reports] == [1, 2]
    assert [r.rollout_versions for r in reports] == [(0, 0), (1, 1)]
    assert tuner.act(levels).version == 2
    # a published copy is never changed afterwards: the first one still has the initial weights
    assert tuner.behaviour is not first
    with torch.no_grad():
        obs = torch.as_tensor(levels.reshape(1, 6))
        old_value = first.policy.predict_values(obs)
        new_value = tuner.behaviour.policy.predict_values(obs)
        assert not torch.equal(old_value, new_value)
        assert torch.equal(old_value, BehaviourPolicy(_model(seed=3, n_steps=32)).policy.predict_values(obs))


def test_the_learner_process_publishes_updates_while_control_goes_on() -> None:
    model = _model(seed=5, n_steps=32)
    release = threading.Event()
    tuner = OnlineFineTuner(model, lockstep=False, on_update=lambda _report: release.wait(30))
    assert tuner.learner_pid is not None and tuner.learner_pid != os.getpid()
    levels = np.full(6, 0.9)
    for _ in range(32):
        tuner.observe(levels, tuner.act(levels), 1.0, levels - 0.01, False, False)
    # the first update is in the learner process, or held by on_update: steps are still answered
    decisions = [tuner.act(levels) for _ in range(10)]
    assert {d.version for d in decisions} <= {0, 1}
    release.set()
    assert tuner.wait_idle(timeout=60)
    assert tuner.error is None
    assert tuner.updates == 1 and tuner.version == 1
    assert tuner.act(levels).version == 1
    tuner.close()


def test_a_learner_that_falls_behind_drops_rollouts_and_counts_them() -> None:
    model = _model(seed=6, n_steps=32)
    release = threading.Event()
    tuner = OnlineFineTuner(
        model, lockstep=False, max_pending_rollouts=1, on_update=lambda _report: release.wait(30)
    )
    levels = np.full(6, 0.9)
    dropped_before = metrics.REGISTRY.get_sample_value("ftc_dropped_transitions_total")
    for _ in range(4):
        for _ in range(32):
            tuner.observe(levels, tuner.act(levels), 1.0, levels - 0.01, False, False)
    # rollout 0 is being trained on (its report is held), rollout 1 waits: rollouts 2 and 3 are dropped
    assert tuner.dropped_transitions == 64
    assert metrics.REGISTRY.get_sample_value("ftc_dropped_transitions_total") - dropped_before == 64
    release.set()
    assert tuner.wait_idle(timeout=60)
    assert tuner.updates == 2
    tuner.close()


def test_the_learner_process_gives_the_in_process_update_and_the_server_gets_its_state() -> None:
    """What the learner process trains is what ``_Learner`` trains in-process on the same rollout, and
    ``tuner.model`` then holds exactly those weights, that Adam state and those counters."""
    n_steps = 32
    model = _model(seed=12, n_steps=n_steps)
    before = _parameters(model)
    tuner = OnlineFineTuner(model, lockstep=False)
    rng = np.random.default_rng(3)
    rows = [rng.uniform(0.0, 1.0, size=6) for _ in range(n_steps)]
    decisions = []
    for levels in rows:
        decision = tuner.act(levels)
        decisions.append(decision)
        tuner.observe(levels, decision, 0.5, levels - 0.01, False, False)
    assert tuner.wait_idle(timeout=60) and tuner.error is None and tuner.updates == 1

    # the same rollout, trained in this process on the archive the tuner sent (seeded as the learner is)
    reference_model = serialization.load_ppo(serialization.model_to_bytes(_model(seed=12, n_steps=n_steps)))
    learner = _Learner(
        reference_model, n_steps, total_timesteps=None, exact=False, seed=12, keep_versions=3, policy_id=None
    )
    rollout = _Rollout(
        levels=np.asarray(rows, dtype=np.float64),
        actions=np.asarray([d.action for d in decisions], dtype=np.float32),
        rewards=np.full(n_steps, 0.5),
        episode_starts=np.arange(n_steps) == 0,
        values=np.asarray([d.value for d in decisions], dtype=np.float32),
        log_probs=np.asarray([d.log_prob for d in decisions], dtype=np.float32),
        versions=np.zeros(n_steps, dtype=np.int64),
        last_levels=rows[-1] - 0.01,
        last_done=False,
        timesteps=n_steps,
    )
    report = learner.update(rollout, reevaluate=True)
    assert report.version == tuner.version == 1
    expected, got = _parameters(reference_model), _parameters(tuner.model)
    assert any(not torch.equal(expected[name], before[name]) for name in expected), "nothing was learned"
    for name in expected:
        assert torch.equal(expected[name], got[name]), name
    expected_adam = reference_model.policy.optimizer.state_dict()["state"]
    got_adam = tuner.model.policy.optimizer.state_dict()["state"]
    for index in expected_adam:
        for key in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(expected_adam[index][key], got_adam[index][key]), (index, key)
    assert tuner.model.num_timesteps == n_steps and tuner.model._n_updates == reference_model._n_updates
    # the behaviour copy answering now carries the same weights
    levels = rows[0]
    assert (
        tuner.behaviour.act(levels, deterministic=True).value
        == BehaviourPolicy(reference_model, exact=False).act(levels, deterministic=True).value
    )
    tuner.close()


def test_the_learner_stores_the_torch_policys_values_and_log_probs() -> None:
    """Fast-path steps reach SB3's rollout buffer with what the torch policy computes for them."""
    n_steps = 32
    model = _model(seed=10, n_steps=n_steps)
    learner = _Learner(
        model, n_steps, total_timesteps=None, exact=False, seed=10, keep_versions=3, policy_id=None
    )
    reference = BehaviourPolicy(model, exact=True)
    rng = np.random.default_rng(2)
    levels = rng.uniform(0.0, 1.0, size=(n_steps, 6))
    decisions = [learner.behaviour.act(row) for row in levels]
    rollout = _Rollout(
        levels=levels,
        actions=np.asarray([d.action for d in decisions], dtype=np.float32),
        rewards=np.ones(n_steps),
        episode_starts=np.arange(n_steps) == 0,
        values=np.asarray([d.value for d in decisions], dtype=np.float32),
        log_probs=np.asarray([d.log_prob for d in decisions], dtype=np.float32),
        versions=np.zeros(n_steps, dtype=np.int64),
        last_levels=levels[-1] - 0.01,
        timesteps=n_steps,
    )
    learner.update(rollout, reevaluate=True)
    buffer = model.rollout_buffer
    obs, actions = buffer.observations.reshape(n_steps, 6), buffer.actions.reshape(n_steps, 6)
    values, log_probs = reference.evaluate(obs, actions)
    assert np.array_equal(buffer.values.reshape(n_steps), values)
    assert np.array_equal(buffer.log_probs.reshape(n_steps), log_probs)


def test_a_learner_process_that_dies_fails_its_tuner_without_blocking_it() -> None:
    model = _model(seed=13, n_steps=32)
    tuner = OnlineFineTuner(model, lockstep=False)
    levels = np.full(6, 0.9)
    for _ in range(32):
        tuner.observe(levels, tuner.act(levels), 1.0, levels - 0.01, False, False)
    assert tuner.wait_idle(timeout=60) and tuner.updates == 1
    os.kill(tuner.learner_pid, signal.SIGKILL)
    assert tuner.join(timeout=60)  # the receiver saw the pipe close
    assert isinstance(tuner.error, LearnerProcessError) and "exited unexpectedly" in str(tuner.error)
    assert tuner.act(levels).version == 1  # the last weights still answer
    with pytest.raises(RuntimeError, match="the PPO learner failed"):
        tuner.observe(levels, tuner.act(levels), 1.0, levels - 0.01, False, False)
    assert tuner.wait_idle(timeout=1)
    tuner.close()


def test_an_update_that_fails_in_the_learner_process_is_reported_to_its_channel_only() -> None:
    process = LearnerProcess(name="ftc-learner-test")
    received: list[tuple[str, object]] = []
    done = threading.Event()

    def handler(kind: str, payload: object) -> None:
        received.append((kind, payload))
        done.set()

    try:
        config = {"n_steps": 32, "total_timesteps": None, "keep_versions": 3, "seed": 0, "policy_id": None}
        process.open(handler, b"not an SB3 archive", config)
        assert done.wait(60)
        kind, error = received[0]
        assert kind == "error" and isinstance(error, LearnerProcessError)
        assert "could not load the archive" in str(error)
        assert process.alive  # the process itself goes on serving other channels
        tuner = OnlineFineTuner(_model(seed=14, n_steps=32), lockstep=False, learner=process)
        levels = np.full(6, 0.9)
        for _ in range(32):
            tuner.observe(levels, tuner.act(levels), 1.0, levels - 0.01, False, False)
        assert tuner.wait_idle(timeout=60) and tuner.error is None and tuner.updates == 1
        tuner.close()
        assert tuner.join(timeout=60)
    finally:
        process.stop()
    assert not process.alive


def test_the_exact_behaviour_copy_gives_sb3_forward_bit_for_bit() -> None:
    """Same seed, same measurements: the lean torch path samples, values and scores as ``policy.forward``."""
    model = _model(seed=8)
    behaviour = BehaviourPolicy(model, exact=True)
    levels = np.random.default_rng(0).uniform(0.0, 1.0, size=(50, 6))
    torch.manual_seed(123)
    ours = [behaviour.act(row) for row in levels]
    torch.manual_seed(123)
    for row, decision in zip(levels, ours, strict=True):
        with torch.no_grad():
            actions, values, log_probs = model.policy(torch.as_tensor(row.reshape(1, 6)))
        assert np.array_equal(decision.action, actions.numpy().reshape(6))
        assert decision.value == float(values[0, 0]) and decision.log_prob == float(log_probs[0])
    deterministic = [behaviour.act(row, deterministic=True).valves for row in levels]
    expected, _ = model.predict(levels, deterministic=True)
    assert np.array_equal(np.asarray(deterministic), expected.astype(np.int8))


def test_the_fast_behaviour_copy_agrees_with_torch_and_its_seed_reproduces_it() -> None:
    model = _model(seed=9)
    exact = BehaviourPolicy(model, exact=True)
    levels = np.random.default_rng(1).uniform(0.0, 1.0, size=(200, 6))
    fast = [BehaviourPolicy(model, exact=False, seed=4) for _ in range(2)]
    first = [fast[0].act(row) for row in levels]
    second = [fast[1].act(row) for row in levels]
    assert [d.valves.tolist() for d in first] == [d.valves.tolist() for d in second]
    actions = np.asarray([d.action for d in first])
    values, log_probs = exact.evaluate(levels, actions)
    np.testing.assert_allclose([d.value for d in first], values, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([d.log_prob for d in first], log_probs, rtol=1e-5, atol=1e-6)
    # the open frequency follows the policy's probabilities (a sampler, not a fixed answer)
    assert 0 < actions.sum() < actions.size
    expected, _ = model.predict(levels, deterministic=True)
    got = np.asarray([fast[0].act(row, deterministic=True).valves for row in levels])
    assert np.array_equal(got, expected.astype(np.int8))


def test_an_unscored_fast_step_takes_the_same_action_and_leaves_value_and_log_prob_out() -> None:
    model = _model(seed=15)
    scored, unscored = (BehaviourPolicy(model, exact=False, seed=5) for _ in range(2))
    levels = np.random.default_rng(4).uniform(0.0, 1.0, size=(100, 6))
    for deterministic in (True, False):
        for row in levels:
            full = scored.act(row, deterministic)
            lean = unscored.act(row, deterministic, score=False)
            assert np.array_equal(full.valves, lean.valves) and np.array_equal(full.action, lean.action)
            assert np.isfinite(full.value) and np.isfinite(full.log_prob)
            assert np.isnan(lean.value) and np.isnan(lean.log_prob)


def test_the_learner_process_writes_the_archive_of_the_updates_asked_for() -> None:
    """With ``archive_every`` the checkpoint's SB3 archive comes from the learner process, and it holds
    the weights and Adam state the serving process has for that update."""
    tuner = OnlineFineTuner(_model(seed=16, n_steps=32), lockstep=False, archive_every=2, archive_offset=1)
    levels = np.full(6, 0.9)
    for _ in range(32):
        tuner.observe(levels, tuner.act(levels), 1.0, levels - 0.01, False, False)
    assert tuner.wait_idle(timeout=60) and tuner.error is None and tuner.updates == 1
    assert tuner._archive is not None and tuner._archive[0] == 1  # update 1 + offset 1 is a multiple of 2
    archived = serialization.load_ppo(tuner.model_bytes())
    for name, tensor in _parameters(tuner.model).items():
        assert torch.equal(_parameters(archived)[name], tensor), name
    adam, archived_adam = tuner.model.policy.optimizer.state_dict(), archived.policy.optimizer.state_dict()
    for index, state in adam["state"].items():
        assert torch.equal(state["exp_avg_sq"], archived_adam["state"][index]["exp_avg_sq"])
    assert archived.num_timesteps == 32
    for _ in range(32):
        tuner.observe(levels, tuner.act(levels), 1.0, levels - 0.01, False, False)
    assert tuner.wait_idle(timeout=60) and tuner.updates == 2
    assert tuner._archive is None  # update 2 was not asked for: model_bytes serializes here
    local = serialization.load_ppo(tuner.model_bytes())
    assert all(torch.equal(t, _parameters(tuner.model)[n]) for n, t in _parameters(local).items())
    tuner.close()


def test_a_copy_rebuilt_from_weights_answers_as_a_full_copy_without_copying_the_module() -> None:
    """What the serving process publishes after each update: the weights a learner sent, in small chains
    (no deep copy of the torch module in the receiver thread); actions, values and log-probabilities
    are those of a full copy of a policy carrying the same weights."""
    old, new = _model(seed=16), _model(seed=17)
    weights = {name: tensor.numpy().copy() for name, tensor in new.policy.state_dict().items()}
    levels = np.random.default_rng(6).uniform(0.0, 1.0, size=(100, 6))
    for exact in (False, True):
        rebuilt = BehaviourPolicy(old, exact=exact, seed=3).with_weights(weights, version=5)
        reference = BehaviourPolicy(new, 5, exact=exact, seed=3)
        assert rebuilt.version == 5 and rebuilt._policy is None  # the module is not copied
        torch.manual_seed(0)
        got = [rebuilt.act(row) for row in levels]
        torch.manual_seed(0)
        expected = [reference.act(row) for row in levels]
        for a, b in zip(got, expected, strict=True):
            assert np.array_equal(a.action, b.action) and a.value == b.value and a.log_prob == b.log_prob
        with torch.no_grad():
            sb3_value = new.policy.predict_values(new.policy.obs_to_tensor(levels[0])[0])[0][0]
        assert float(rebuilt.value(levels[0])[0]) == float(sb3_value)
        taken = np.asarray([d.action for d in got])
        values, log_probs = rebuilt.evaluate(levels, taken)
        expected_values, expected_log_probs = reference.evaluate(levels, taken)
        np.testing.assert_array_equal(values, expected_values)
        np.testing.assert_array_equal(log_probs, expected_log_probs)
        assert rebuilt._policy is None
        # asking for the module builds it, with the new weights
        for name, tensor in rebuilt.policy.state_dict().items():
            np.testing.assert_array_equal(tensor.numpy(), weights[name])

"""Scorers rank candidates by equation 3 (seed-critic as written, seed-return as the authors computed)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.reuse.buffer import TransitionBuffer
from service.reuse.scorers import SCORERS, Candidate, PolicyStack, get_scorer
from tests.reuse import constant_policy, make_model


def _buffer(valves: list[list[int]], rewards: list[float], dones: list[int]) -> TransitionBuffer:
    n = len(valves)
    rng = np.random.default_rng(0)
    levels = 1.0 - 0.2 * rng.random((n, 6))
    return TransitionBuffer.from_arrays(
        levels=levels,
        valves=valves,
        rewards=rewards,
        next_levels=levels - 0.01,
        dones=dones,
        log_probs=np.full(n, np.log(1 / 64)),
    )


def _bernoulli(p: list[float], u: list[int]) -> float:
    out = 1.0
    for pi, ui in zip(p, u, strict=True):
        out *= pi if ui else 1.0 - pi
    return out


P_A = [0.9, 0.1, 0.5, 0.5, 0.2, 0.7]
P_B = [0.3, 0.6, 0.5, 0.8, 0.5, 0.4]
VALVES = [[1, 0, 1, 0, 0, 1], [0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1]]


def test_registry_knows_both_baseline_scorers_and_rejects_unknown_names() -> None:
    assert {"seed-critic", "seed-return"} <= set(SCORERS)
    with pytest.raises(ValueError, match="seed-return"):
        get_scorer("no-such-scorer")


def test_multibinary_action_probability_is_product_of_six_bernoullis() -> None:
    model = make_model(seed=3)
    levels = np.array([[0.9, 0.8, 0.85, 0.95, 0.7, 0.88], [0.5, 0.4, 0.3, 0.6, 0.45, 0.55]])
    valves = np.array([[1, 0, 1, 1, 0, 0], [0, 1, 0, 0, 1, 1]])
    obs = torch.as_tensor(levels, dtype=torch.float32)
    with torch.no_grad():
        open_probs = model.policy.get_distribution(obs).distribution.probs.numpy()
        actions = torch.as_tensor(valves, dtype=torch.float32)
        sb3_log_prob = model.policy.get_distribution(obs).log_prob(actions).numpy()
    by_hand = [_bernoulli(list(open_probs[t]), list(valves[t])) for t in range(2)]
    ours = np.exp(PolicyStack([model]).action_log_probs(levels, valves)[0])
    np.testing.assert_allclose(ours, by_hand, rtol=1e-5)
    np.testing.assert_allclose(np.exp(sb3_log_prob), by_hand, rtol=1e-5)


def test_seed_critic_matches_hand_computation_for_two_candidates() -> None:
    a, b = constant_policy(P_A, value=2.0), constant_policy(P_B, value=-1.5)
    buffer = _buffer(VALVES, rewards=[1.0, 2.0, 3.0], dones=[0, 0, 0])
    candidates = [Candidate(1, a.policy, "a"), Candidate(2, b.policy, "b")]
    result = get_scorer("seed-critic").score(candidates, buffer)
    expected_a = sum(2.0 * _bernoulli(P_A, u) for u in VALVES)
    expected_b = sum(-1.5 * _bernoulli(P_B, u) for u in VALVES)
    np.testing.assert_allclose(result.scores, [expected_a, expected_b], rtol=1e-5)
    assert result.best_index() == 0
    assert [c["policy_id"] for c in result.diagnostics["candidates"]] == [1, 2]


def test_seed_return_matches_hand_computation_with_episode_reset() -> None:
    a, b = constant_policy(P_A, value=100.0), constant_policy(P_B, value=-100.0)
    # the episode ends after the second step: G = [1 + 0.5 * 2, 2, 3] with gamma 0.5
    buffer = _buffer(VALVES, rewards=[1.0, 2.0, 3.0], dones=[0, 1, 0])
    np.testing.assert_allclose(buffer.discounted_returns(0.5), [2.0, 2.0, 3.0])
    scorer = get_scorer("seed-return", gamma=0.5)
    result = scorer.score([Candidate(None, a.policy, "a"), Candidate(None, b.policy, "b")], buffer)
    returns = [2.0, 2.0, 3.0]
    expected_a = sum(_bernoulli(P_A, u) * g for u, g in zip(VALVES, returns, strict=True))
    expected_b = sum(_bernoulli(P_B, u) * g for u, g in zip(VALVES, returns, strict=True))
    np.testing.assert_allclose(result.scores, [expected_a, expected_b], rtol=1e-5)
    # the critics' values do not enter seed-return
    assert result.best_index() == int(expected_b > expected_a)


def test_batched_scores_equal_one_forward_pass_per_candidate() -> None:
    models = [make_model(seed=s) for s in range(5)]
    rng = np.random.default_rng(1)
    levels = rng.random((40, 6))
    valves = rng.integers(0, 2, (40, 6))
    batched = PolicyStack(models)
    looped = PolicyStack(models)
    looped.batched = False
    assert batched.batched
    np.testing.assert_allclose(
        batched.action_log_probs(levels, valves), looped.action_log_probs(levels, valves), atol=1e-6
    )
    np.testing.assert_allclose(batched.values(levels), looped.values(levels), rtol=1e-5, atol=1e-6)
    obs = torch.as_tensor(levels, dtype=torch.float32)
    with torch.no_grad():
        sb3_values = models[2].policy.predict_values(obs).squeeze(-1).numpy()
    np.testing.assert_allclose(batched.values(levels)[2], sb3_values, rtol=1e-5, atol=1e-6)


def test_scorers_refuse_an_empty_buffer() -> None:
    model = make_model()
    with pytest.raises(ValueError, match="empty"):
        get_scorer("seed-return").score([Candidate(None, model.policy, "x")], TransitionBuffer())


def test_buffer_append_and_from_arrays_agree() -> None:
    built = TransitionBuffer()
    for t in range(3):
        built.append(np.full(6, 0.9 - t / 10), VALVES[t], float(t), np.full(6, 0.8 - t / 10), t == 2, -1.0)
    assert len(built) == 3
    again = TransitionBuffer.from_arrays(**built.to_dict())
    np.testing.assert_array_equal(again.levels, built.levels)
    np.testing.assert_array_equal(again.dones, [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="disagree"):
        TransitionBuffer.from_arrays(levels=np.zeros((2, 6)), valves=np.zeros((3, 6)), rewards=[0, 0],
                                     next_levels=np.zeros((2, 6)), dones=[0, 0], log_probs=[0, 0])

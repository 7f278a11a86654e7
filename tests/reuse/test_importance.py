"""The untrusted twin's model-free scorers: ``importance`` keeps the behaviour policy unless the buffer shows
another candidate's valve choices earn more, at a lower confidence bound; ``extant`` always keeps it."""

from __future__ import annotations

import numpy as np
import pytest

from service.reuse.buffer import TransitionBuffer
from service.reuse.importance import block_bootstrap_sums
from service.reuse.rules import ClosedValves
from service.reuse.scorers import Candidate, get_scorer
from tests.reuse import constant_policy

HALF = [0.5] * 6
#: opens valve 0 nine times in ten (the behaviour: one time in two), the other valves as the behaviour
OPENS_VALVE_0 = [0.9, 0.5, 0.5, 0.5, 0.5, 0.5]
CLOSES_VALVE_0 = [0.1, 0.5, 0.5, 0.5, 0.5, 0.5]


def _buffer(steps: int, reward_of_valve_0: float, seed: int = 0, ends: bool = False) -> TransitionBuffer:
    """Valves drawn from the HALF behaviour (each pattern 1/64, as recorded); reward 1 plus
    ``reward_of_valve_0`` when valve 0 was open, plus noise; ``ends``: an episode ends at the last step."""
    rng = np.random.default_rng(seed)
    valves = rng.integers(0, 2, (steps, 6))
    rewards = 1.0 + reward_of_valve_0 * valves[:, 0] + 0.2 * rng.standard_normal(steps)
    levels = 1.0 - 0.2 * rng.random((steps, 6))
    return TransitionBuffer.from_arrays(levels=levels, valves=valves, rewards=rewards, next_levels=levels,
                                        dones=np.eye(1, steps, steps - 1)[0] if ends else np.zeros(steps),
                                        log_probs=np.full(steps, np.log(1 / 64)))


def _candidates(behaviour_value: float = 5.0) -> list[Candidate]:
    return [Candidate(None, constant_policy(HALF, value=behaviour_value).policy, "extant"),
            Candidate(1, constant_policy(OPENS_VALVE_0, value=0.0).policy, "opens-0"),
            Candidate(2, constant_policy(CLOSES_VALVE_0, value=0.0).policy, "closes-0")]


def test_a_candidate_whose_valves_earn_more_displaces_the_behaviour_policy() -> None:
    buffer = _buffer(600, reward_of_valve_0=1.0)
    result = get_scorer("importance", gamma=0.0).score(_candidates(), buffer)
    estimates = [c["estimate"] for c in result.diagnostics["candidates"]]
    # gamma 0: the return is the reward; opening valve 0 nine times in ten instead of five earns 0.4 a step
    assert estimates[0] == 0.0 and result.scores[0] == 0.0 and result.intervals[0] == (0.0, 0.0)
    assert estimates[1] == pytest.approx(0.4, abs=0.1) and estimates[2] == pytest.approx(-0.4, abs=0.1)
    assert result.scores[1] > 0.0 > result.scores[2]  # lower bounds: only opens-0 clears the behaviour's 0
    low, high = result.intervals[1]
    assert low == result.scores[1] < estimates[1] < high
    assert result.best_index() == 1
    assert result.diagnostics["baseline"] == "behaviour critic"
    assert [c["behaviour"] for c in result.diagnostics["candidates"]] == [1.0, 0.0, 0.0]


def test_without_evidence_the_behaviour_policy_keeps_the_plant() -> None:
    """Rewards that do not depend on the valves: no lower bound clears 0, whatever the buffer's draw."""
    for seed in range(5):
        result = get_scorer("importance", gamma=0.0).score(_candidates(), _buffer(300, 0.0, seed=seed))
        assert result.best_index() == 0 and max(result.scores[1:]) < 0.0


def test_a_critic_off_by_a_constant_changes_no_estimate() -> None:
    """Self-normalised weights: a library critic biased under a fault it never saw does not tilt the
    estimate (a clipped, unnormalised form would favour or punish every candidate that acts unlike it).
    The buffer ends with its episode, so no return is bootstrapped with the critic."""
    buffer = _buffer(400, reward_of_valve_0=1.0, seed=1, ends=True)
    scorer = get_scorer("importance", gamma=0.9)
    low = scorer.score(_candidates(behaviour_value=-50.0), buffer)
    high = scorer.score(_candidates(behaviour_value=50.0), buffer)
    np.testing.assert_allclose(
        [c["estimate"] for c in low.diagnostics["candidates"]][:3],
        [c["estimate"] for c in high.diagnostics["candidates"]][:3], atol=1e-6,
    )


def test_returns_are_bootstrapped_where_the_buffer_ends_mid_episode() -> None:
    buffer = TransitionBuffer.from_arrays(levels=np.ones((3, 6)), valves=np.zeros((3, 6)),
                                          rewards=[1.0, 2.0, 3.0], next_levels=np.ones((3, 6)),
                                          dones=[0, 1, 0], log_probs=[0.0] * 3)
    np.testing.assert_allclose(buffer.discounted_returns(0.5, tail_value=10.0), [2.0, 2.0, 8.0])
    np.testing.assert_allclose(buffer.discounted_returns(0.5), [2.0, 2.0, 3.0])  # the paper's G


def test_block_bootstrap_sums_are_the_sum_when_one_block_covers_the_buffer() -> None:
    x = np.arange(12, dtype=float).reshape(2, 6)
    sums = block_bootstrap_sums(x, block=6, resamples=4, seed=0)
    np.testing.assert_allclose(sums, [[15.0] * 4, [51.0] * 4])
    assert block_bootstrap_sums(x, block=2, resamples=50, seed=3).shape == (2, 50)


def test_the_importance_scorer_refuses_rules_and_buffers_without_behaviour_probabilities() -> None:
    buffer = _buffer(50, 1.0)
    with pytest.raises(ValueError, match="twin scorer"):
        get_scorer("importance").score([Candidate(None, ClosedValves(), "closed", kind="rule")], buffer)
    buffer.log_probs[3] = np.nan
    with pytest.raises(ValueError, match="log-probabilities"):
        get_scorer("importance").score(_candidates(), buffer)
    with pytest.raises(ValueError, match="clip"):
        get_scorer("importance", clip=1.0)


def test_the_extant_scorer_keeps_the_behaviour_policy_wherever_it_is_offered() -> None:
    buffer = _buffer(100, reward_of_valve_0=1.0)  # opens-0 would earn more: extant does not look
    candidates = _candidates()
    result = get_scorer("extant").score([candidates[1], candidates[0], candidates[2]], buffer)
    assert result.scores == [-1.0, 0.0, -1.0] and result.diagnostics["kept"] == "behaviour policy"
    # no candidate reproduces the buffer's probabilities: the first one offered (the extant, by order)
    result = get_scorer("extant").score([candidates[2], candidates[1]], buffer)
    assert result.scores == [0.0, -1.0] and result.diagnostics["kept"] == "first candidate"

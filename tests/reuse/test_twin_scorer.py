"""The ``twin`` scorer ranks PPO policies and rules by a pessimistic return on the identified twin."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.reuse.buffer import TransitionBuffer
from service.reuse.identification import IdentificationSettings, identify, measured
from service.reuse.rules import ClosedValves, ModelPredictive, RandomValves
from service.reuse.scorers import SCORERS, Candidate, get_scorer
from service.reuse.twin import Twin, start_levels
from service.reuse.twin_scorer import TwinScorer, TwinScoreSettings, recent_states, rule_candidates
from simulator.faults import CATALOGUE, parse_fault
from simulator.plant import NOMINAL_PARAMS
from tests.reuse import constant_policy
from tests.reuse.test_identification import random_valve_buffer

LEAK = CATALOGUE[9]  # leaks-1: a leak in tank 0
#: short roll-outs from the buffer's recent states, policies deterministic, returns (the scorer's defaults
#: before 2026-12-20, which these tests exercise; the defaults are the gate's, tested below)
FAST = TwinScoreSettings(horizon=30, samples=4, starts=3, starts_from="buffer",
                         policy_actions="deterministic", objective="return")


def _rule(rule, name: str) -> Candidate:
    return Candidate(None, rule, name, kind="rule")


@pytest.fixture(scope="module")
def leak_buffer() -> TransitionBuffer:
    return random_valve_buffer(LEAK.apply(), steps=300, seed=4)


def test_the_twin_scorer_is_registered_and_takes_settings() -> None:
    assert "twin" in SCORERS
    scorer = get_scorer("twin", horizon=20, samples=2)
    assert isinstance(scorer, TwinScorer)
    assert (scorer.settings.horizon, scorer.settings.samples) == (20, 2)
    assert scorer.settings.starts == TwinScoreSettings().starts  # the other fields keep their defaults
    with pytest.raises(ValueError, match="horizon"):
        TwinScoreSettings(horizon=0)
    # the defaults score as the gate does when the pick is fine-tuned live: whole episodes from resets,
    # sampled valves, reward rates (so the controller's gate adopts the ranking's scores)
    from service.control.pipeline import TwinGate

    gate = TwinGate(None, None, rules=[], policy_actions="sampled")  # type: ignore[arg-type]
    assert gate.scorer.settings == TwinScoreSettings()
    assert (TwinScoreSettings().horizon, TwinScoreSettings().starts_from) == (300, "reset")
    with pytest.raises(ValueError, match="k must"):
        TwinScoreSettings(k=-1.0)


def test_start_states_are_spread_over_the_recent_part_of_the_buffer(leak_buffer) -> None:
    starts = recent_states(leak_buffer, 4, recent=100)
    assert starts.shape == (4, 6)
    recent = leak_buffer.levels[-100:]
    rows = [int(np.flatnonzero((recent == s).all(axis=1))[0]) for s in starts]
    assert rows == sorted(rows) and rows[0] == 0 and rows[-1] == 99  # spread, the latest included
    assert recent_states(leak_buffer, 1000, recent=10).shape == (10, 6)  # no more than there are
    with pytest.raises(ValueError, match="empty"):
        recent_states(TransitionBuffer(), 4)


def test_starts_from_reset_scores_seeded_reset_episodes_whatever_the_buffer(leak_buffer) -> None:
    """The gate's setting: roll-outs from the reset levels of episodes seeded 0 .. K-1, so the scores
    do not depend on where in an episode the buffer ended."""
    settings = dataclasses.replace(FAST, starts_from="reset")
    candidates = [_rule(ClosedValves(), "closed"), _rule(ModelPredictive(LEAK), "mpc")]
    twin = Twin.from_fault(LEAK)
    result = TwinScorer(settings).score(candidates, leak_buffer, twin=twin)
    other = random_valve_buffer(LEAK.apply(), steps=120, seed=9)
    assert TwinScorer(settings).score(candidates, other, twin=twin).scores == result.scores
    np.testing.assert_array_equal(result.diagnostics["start_levels"], start_levels(range(FAST.starts)))
    expected = twin.returns([ModelPredictive(LEAK)], start_levels(range(FAST.starts)), FAST.horizon).mean()
    assert result.scores[1] == pytest.approx(expected)
    assert TwinScorer(FAST).score(candidates, leak_buffer, twin=twin).scores != result.scores
    with pytest.raises(ValueError, match="starts_from"):
        TwinScoreSettings(starts_from="somewhere")


def test_on_a_perfect_twin_mpc_for_the_fault_ranks_above_random_valves(leak_buffer) -> None:
    candidates = [_rule(RandomValves(seed=1), "random"), _rule(ModelPredictive(LEAK), "mpc")]
    twin = Twin.from_fault(LEAK)
    result = TwinScorer(FAST).score(candidates, leak_buffer, twin=twin)
    assert result.best_index() == 1
    assert result.scores[1] > result.scores[0] + 1.0  # clearly, not by a rounding error
    # the scores are the returns the twin predicts from the buffer's recent states
    starts = recent_states(leak_buffer, FAST.starts, FAST.recent)
    expected = twin.returns([ModelPredictive(LEAK)], starts, FAST.horizon).mean()
    assert result.scores[1] == pytest.approx(expected)
    assert result.diagnostics["identification"] is None  # a given twin: no identification made


def test_a_policy_good_for_the_fault_ranks_above_a_worse_one(leak_buffer) -> None:
    """A PPO policy that keeps pumping fuel out of the two front tanks (valves 0 and 3 open) against MPC
    with the true fault: the scorer's order is the true plant's over full episodes."""
    lopsided = Candidate(7, constant_policy([0.9, 0.1, 0.1, 0.9, 0.1, 0.1], 0.0).policy, "lopsided")
    starts = recent_states(leak_buffer, FAST.starts, FAST.recent)
    for fault in (LEAK, CATALOGUE[13]):
        mpc = _rule(ModelPredictive(fault), "mpc")
        truth = Twin.from_fault(fault).returns([lopsided.policy, mpc.policy], starts, 300).mean(axis=(1, 2))
        result = TwinScorer(FAST).score([lopsided, mpc], leak_buffer, twin=Twin.from_fault(fault))
        assert truth[1] > truth[0] + 10.0  # clearly worse over an episode
        assert result.best_index() == 1
        assert result.scores[1] > result.scores[0] + 1.0


def test_the_interval_contains_the_score_and_widens_with_uncertainty(leak_buffer) -> None:
    candidates = [_rule(ClosedValves(), "closed"), Candidate(None, constant_policy([0.9] * 6, 0.0), "open")]
    scorer = TwinScorer(FAST)

    def leaks(*rates: float) -> Twin:
        return Twin([parse_fault({"kind": "leak", "tanks": [0], "magnitude": r}).apply() for r in rates])

    exact = scorer.score(candidates, leak_buffer, twin=leaks(0.005))
    narrow = scorer.score(candidates, leak_buffer, twin=leaks(0.004, 0.005, 0.006))
    wide = scorer.score(candidates, leak_buffer, twin=leaks(0.001, 0.005, 0.02))
    for result in (exact, narrow, wide):
        assert result.intervals is not None and len(result.intervals) == len(candidates)
        for score, (low, high), row in zip(
            result.scores, result.intervals, result.diagnostics["candidates"], strict=True
        ):
            assert low <= score <= high
            assert score == pytest.approx(row["mean"] - FAST.k * row["spread"])  # the lower bound
    widths = {name: [high - low for low, high in r.intervals] for name, r in
              (("exact", exact), ("narrow", narrow), ("wide", wide))}
    assert widths["exact"] == [0.0, 0.0]  # one plant: nothing uncertain
    assert all(0.0 < n < w for n, w in zip(widths["narrow"], widths["wide"], strict=True))
    # pessimism: an uncertain prediction scores below its own posterior mean (k = 0)
    ranked_by_mean = TwinScorer(dataclasses.replace(FAST, k=0.0)).score(
        candidates, leak_buffer, twin=leaks(0.001, 0.005, 0.02)
    )
    assert all(lcb < mean for lcb, mean in zip(wide.scores, ranked_by_mean.scores, strict=True))


def test_a_noisier_buffer_gives_a_wider_posterior_interval() -> None:
    fault = CATALOGUE[13]  # pumps-1
    clean = random_valve_buffer(fault.apply(), steps=500, seed=8)
    candidates = [_rule(ClosedValves(), "closed"), _rule(RandomValves(seed=2), "random")]
    widths = []
    for noise in (0.0, 0.004):
        ident = identify(measured(clean, noise, seed=8), settings=IdentificationSettings(sensor_noise=noise))
        result = TwinScorer(FAST).score(candidates, clean, identification=ident)
        widths.append(sum(high - low for low, high in result.intervals))
    assert widths[0] < widths[1]


def test_rules_rank_beside_policies_and_mpc_plans_on_the_identified_fault(leak_buffer) -> None:
    ident = identify(leak_buffer)
    rules = rule_candidates(ident)
    assert [(c.name, c.kind, c.policy_id) for c in rules] == [("closed", "rule", None), ("mpc", "rule", None)]
    mpc = rules[1].policy
    assert isinstance(mpc, ModelPredictive)
    np.testing.assert_allclose(mpc.params.leak, LEAK.apply().leak, rtol=1e-3)  # MPC on the twin
    policy = Candidate(3, constant_policy([0.9] * 6, 0.0).policy, "open")
    # 100 steps: MPC's transfers pay off later than the activity they cost (over 30 steps, closed ties it)
    longer = dataclasses.replace(FAST, horizon=100, samples=2)
    result = TwinScorer(longer).score([policy, *rules], leak_buffer, identification=ident)
    assert len(result.scores) == 3
    assert result.best_index() == 2  # on a leak, MPC that knows it beats both fixed behaviours
    kinds = [row["kind"] for row in result.diagnostics["candidates"]]
    assert kinds == ["policy", "rule", "rule"]
    assert result.diagnostics["identification"]["fault_key"] == ident.fault.key


def test_without_an_identification_the_scorer_identifies_the_fault_itself(leak_buffer) -> None:
    candidates = [_rule(RandomValves(seed=1), "random"), _rule(ModelPredictive(LEAK), "mpc")]
    result = get_scorer("twin", samples=2, horizon=20, starts=2).score(candidates, leak_buffer)
    recorded = result.diagnostics["identification"]
    assert parse_fault(recorded["fault"]).key == LEAK.key
    assert recorded["explained"] is True
    assert result.diagnostics["plants"] == 2
    assert result.best_index() == 1


def test_a_diagnosis_can_be_given_to_the_scorer_or_to_score(leak_buffer) -> None:
    wrong = {"kind": "leak", "tanks": [3], "magnitude": 0.005}
    candidates = [_rule(ClosedValves(), "closed")]
    given = ((TwinScorer(FAST, diagnosis=wrong), {}), (TwinScorer(FAST), {"diagnosis": wrong}))
    for scorer, options in given:
        recorded = scorer.score(candidates, leak_buffer, **options).diagnostics["identification"]
        assert recorded["diagnosis_agrees"] is False  # the diagnosis reached the identification
        assert parse_fault(recorded["fault"]).key == LEAK.key


@pytest.mark.parametrize("name", ["seed-critic", "seed-return"])
def test_the_paper_scorers_refuse_rules(name: str, leak_buffer) -> None:
    candidates = [Candidate(1, constant_policy([0.5] * 6, 1.0).policy, "a"), _rule(ClosedValves(), "closed")]
    with pytest.raises(ValueError, match=f"{name}.*closed.*twin"):
        get_scorer(name).score(candidates, leak_buffer)
    assert len(get_scorer(name).score(candidates[:1], leak_buffer).scores) == 1  # policies still score


def test_a_candidate_states_what_it_is() -> None:
    policy = constant_policy([0.5] * 6, 0.0).policy
    assert Candidate(1, policy, "p").kind == "policy" and not Candidate(1, policy, "p").is_rule
    assert _rule(ClosedValves(), "closed").is_rule
    with pytest.raises(ValueError, match="policy id"):
        Candidate(4, ClosedValves(), "closed", kind="rule")
    with pytest.raises(ValueError, match="act"):
        Candidate(None, policy, "p", kind="rule")
    with pytest.raises(ValueError, match="kind"):
        Candidate(None, policy, "p", kind="teacher")


def test_an_empty_buffer_or_no_candidates_are_refused(leak_buffer) -> None:
    twin = Twin([NOMINAL_PARAMS])
    with pytest.raises(ValueError, match="empty"):
        TwinScorer(FAST).score([_rule(ClosedValves(), "closed")], TransitionBuffer(), twin=twin)
    with pytest.raises(ValueError, match="no candidates"):
        TwinScorer(FAST).score([], leak_buffer, twin=twin)

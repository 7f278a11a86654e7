"""The gate's paired evidence: a PPO policy's lead over a rule must hold start by start.

The gate prefers a PPO policy within its margin of the best rule. Its scores are means over a few start
states, so a policy can sit inside the margin by the luck of the starts drawn: the lead less ``evidence``
standard errors of the start-by-start difference must stay within the margin. Checked on hand-made
rankings (the arithmetic), and through :class:`TwinGate` on a real twin (the per-start returns carried
from the scorer, and from an adopted ranking, into the decision).
"""

from __future__ import annotations

import numpy as np
import pytest

from service.control.pipeline import GateStage, Ranking, TwinGate
from service.reuse.identification import identify
from service.reuse.rules import ClosedValves
from service.reuse.scorers import Candidate, ScoreResult
from service.settings import Settings
from tests.reuse.test_identification import random_valve_buffer
from tests.reuse.test_twin_policy_actions import LEAK, biased_policy

POLICY = Candidate(1, object(), "policy")
RULE = Candidate(None, ClosedValves(), "mpc", kind="rule")


def _ranking(policy_starts: list[float], rule_starts: list[float], per_start: bool = True) -> Ranking:
    """A ranking of one policy and one rule scored by the means of their per-start returns."""
    result = ScoreResult(scores=[float(np.mean(policy_starts)), float(np.mean(rule_starts))],
                         per_start=[policy_starts, rule_starts] if per_start else None)
    return Ranking([POLICY, RULE], result, POLICY, "twin")


def test_a_lead_within_the_margin_by_the_luck_of_the_starts_gives_way_to_the_rule() -> None:
    # 0.4 % below the rule on average, inside the 0.5 % margin, but the difference swings by start
    policy, rule = [100.2, 98.6, 100.6, 99.0], [100.0, 100.0, 100.0, 100.0]
    se = np.std(np.subtract(policy, rule), ddof=1) / 2
    gate = GateStage(margin=0.005, evidence=1.0).run(_ranking(policy, rule))
    assert gate.choice is RULE and gate.record["paired_se"] == pytest.approx(se)
    assert gate.record["evidence"] == 1.0
    # the gate before (no evidence), and a ranking without per-start returns: the lead alone decides
    assert GateStage(margin=0.005, evidence=0.0).run(_ranking(policy, rule)).choice is POLICY
    alone = GateStage(margin=0.005, evidence=1.0).run(_ranking(policy, rule, per_start=False))
    assert alone.choice is POLICY and alone.record["paired_se"] is None


def test_a_steady_lead_or_a_clear_one_keeps_the_policy() -> None:
    steady = [99.6, 99.6, 99.6, 99.6]  # 0.4 % below the rule at every start: no doubt
    assert GateStage(margin=0.005, evidence=1.0).run(_ranking(steady, [100.0] * 4)).choice is POLICY
    ahead = [104.0, 101.0, 103.0, 102.0]  # 2.5 % ahead, with a spread
    assert GateStage(margin=0.005, evidence=1.0).run(_ranking(ahead, [100.0] * 4)).choice is POLICY
    behind = [98.0, 98.0, 98.0, 98.0]  # 2 % behind: the rule, as before
    assert GateStage(margin=0.005, evidence=0.0).run(_ranking(behind, [100.0] * 4)).choice is RULE


def test_the_report_counts_the_rules_that_flew_by_the_evidence_alone() -> None:
    from service.experiments.report import held_back_by_evidence

    lucky, rule = [100.2, 98.6, 100.6, 99.0], [100.0] * 4  # within the margin, but not start by start
    assert held_back_by_evidence(GateStage(margin=0.005, evidence=1.0).run(_ranking(lucky, rule)).record)
    # the policy flew, the lead was outside the margin anyway, or the gate had no evidence to weigh
    assert not held_back_by_evidence(GateStage(margin=0.005, evidence=1.0).run(
        _ranking([99.6] * 4, rule)).record)
    assert not held_back_by_evidence(GateStage(margin=0.005, evidence=1.0).run(
        _ranking([98.0, 97.0, 99.0, 98.0], rule)).record)
    assert not held_back_by_evidence(GateStage(margin=0.005, evidence=0.0).run(
        _ranking(lucky, rule)).record)
    assert not held_back_by_evidence({})


def test_the_twin_gate_carries_each_start_into_the_decision_adopted_or_not() -> None:
    buffer = random_valve_buffer(LEAK.apply(), steps=300, seed=0)
    identification = identify(buffer, seed=0)
    rules = [Candidate(None, ClosedValves(), "closed", kind="rule")]
    policy = Candidate(None, biased_policy(np.zeros(6)), "uncertain")
    gate = TwinGate(buffer, identification, horizon=60, rules=rules, policy_actions="sampled")
    decided, scored = gate.run([policy])
    assert scored.result is not None and scored.result.per_start is not None
    per_start = scored.result.per_start
    assert len(per_start) == 2 and len(per_start[0]) == gate.scorer.settings.starts
    # the per-start returns average to the scores' means (the score is the mean less the posterior bound)
    for returns, interval in zip(scored.result.per_start, scored.result.intervals, strict=True):
        assert np.mean(returns) == pytest.approx((interval[0] + interval[1]) / 2)
    assert decided.record["paired_se"] is not None and decided.record["paired_se"] > 0
    # a gate that adopts those scores (as the controller adopts its ranking's) decides the same way
    adopting = TwinGate(buffer, identification, horizon=60, rules=rules, policy_actions="sampled")
    pool = [policy, *rules]
    ranked = adopting.scorer.score(pool, buffer, identification=identification)
    assert adopting.adopt(Ranking(pool, ranked, policy, "twin"))
    again, _ = adopting.run([policy])
    assert again.record["paired_se"] == decided.record["paired_se"]
    assert again.record["choice"] == decided.record["choice"]


def test_the_setting_defaults_to_one_standard_error_and_refuses_negatives(tmp_path) -> None:
    assert Settings(data_dir=tmp_path).gate_evidence == 1.0
    with pytest.raises(ValueError, match="gate_evidence"):
        Settings(data_dir=tmp_path, gate_evidence=-1)
    with pytest.raises(ValueError, match="evidence"):
        GateStage(evidence=-0.5)

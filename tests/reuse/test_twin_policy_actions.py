"""``policy_actions``: the twin flies a PPO policy by its deterministic action or by valves drawn from it.

The gate must score a PPO candidate as it will fly: sampled while it is fine-tuned live. What is checked:
sampled roll-outs and scores are reproducible for a seed and change with it; they differ from the
deterministic ones for a policy whose valves are uncertain (logits 0) and equal them for one whose logits
are saturated (last-layer biases of +-20); rules are unaffected; an SB3 policy and its state dict
(:class:`StateDictActor`) sample alike; each valve opens with its Bernoulli probability; the gate passes
the mode to its scorer and records it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from service.control.pipeline import TwinGate
from service.control.rehearsal import StateDictActor, policy_state
from service.reuse.identification import identify
from service.reuse.rules import ClosedValves
from service.reuse.scorers import Candidate
from service.reuse.twin import Twin, _act, start_levels
from service.reuse.twin_scorer import TwinScorer, TwinScoreSettings
from simulator.faults import CATALOGUE
from tests.reuse import make_model
from tests.reuse.test_identification import random_valve_buffer

LEAK = CATALOGUE[9]  # leaks-1: a leak in tank 0
#: valves the saturated policy opens (bias +20) and keeps closed (bias -20)
PATTERN = np.array([1, 0, 1, 1, 0, 0], dtype=np.int8)
HORIZON = 60


class FixedValves:
    """A rule holding the valves of PATTERN."""

    def act(self, levels: np.ndarray) -> np.ndarray:
        return np.tile(PATTERN, (len(levels), 1))


def biased_policy(bias: np.ndarray, seed: int = 0) -> Any:
    """A real SB3 PPO whose valve logits are ``bias`` in every state (the last layer's weights zeroed)."""
    model = make_model(seed)
    with torch.no_grad():
        model.policy.action_net.weight.zero_()
        model.policy.action_net.bias.copy_(torch.as_tensor(bias, dtype=torch.float32))
    return model


def uncertain() -> Any:
    return biased_policy(np.zeros(6))  # every valve open with probability 0.5


def saturated() -> Any:
    return biased_policy(np.where(PATTERN == 1, 20.0, -20.0))


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Any:
    """Torch on one thread (these are small forward passes; the shared 2-core machine is loaded)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin.from_fault(LEAK)


@pytest.fixture(scope="module")
def starts() -> np.ndarray:
    return start_levels(range(3))


def test_sampled_returns_are_reproducible_for_a_seed_and_change_with_it(twin, starts) -> None:
    policy = uncertain()
    first = twin.returns([policy], starts, HORIZON, policy_actions="sampled", seed=3)
    again = twin.returns([policy], starts, HORIZON, policy_actions="sampled", seed=3)
    other = twin.returns([policy], starts, HORIZON, policy_actions="sampled", seed=4)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    # a candidate's draws do not depend on the others beside it (common random numbers)
    beside = twin.returns([ClosedValves(), uncertain(), policy], starts, HORIZON, policy_actions="sampled",
                          seed=3)
    np.testing.assert_array_equal(beside[2], first[0])
    np.testing.assert_array_equal(beside[1], first[0])  # the same policy, the same draws
    with pytest.raises(ValueError, match="policy_actions"):
        twin.returns([policy], starts, HORIZON, policy_actions="stochastic")


def test_uncertain_valves_fly_differently_sampled_saturated_ones_do_not(twin, starts) -> None:
    rule = ClosedValves()
    policies = [uncertain(), saturated(), rule]
    deterministic = twin.returns(policies, starts, HORIZON)
    sampled = twin.returns(policies, starts, HORIZON, policy_actions="sampled", seed=0)
    assert not np.allclose(sampled[0], deterministic[0])  # logits 0: deterministic opens every valve
    np.testing.assert_array_equal(sampled[1], deterministic[1])  # saturated: the same valves either way
    np.testing.assert_array_equal(sampled[2], deterministic[2])  # a rule is unaffected
    # the saturated policy sampled is the rule that holds PATTERN
    np.testing.assert_allclose(twin.returns([FixedValves()], starts, HORIZON)[0], sampled[1], atol=1e-12)


def test_a_state_dict_actor_samples_as_its_sb3_policy(twin, starts) -> None:
    model = make_model(seed=5)  # an initialised policy: logits near 0, uncertain valves
    actor = StateDictActor(policy_state(model))
    probs = model.policy.get_distribution(torch.as_tensor(starts, dtype=torch.float32)).distribution.probs
    np.testing.assert_allclose(actor.probabilities(starts), probs.detach().numpy(), atol=1e-6)
    both = twin.returns([model.policy, actor], starts, HORIZON, policy_actions="sampled", seed=1)
    np.testing.assert_allclose(both[0], both[1], atol=1e-9)
    deterministic = twin.returns([actor], starts, HORIZON)
    assert not np.allclose(deterministic[0], both[1])


def test_each_valve_opens_with_its_bernoulli_probability() -> None:
    p = np.array([0.05, 0.3, 0.5, 0.7, 0.95, 0.5])
    policy = biased_policy(np.log(p / (1 - p)))
    levels = np.full((20_000, 6), 0.5)
    uniforms = np.random.default_rng(0).random(levels.shape)
    valves = _act(policy, levels, uniforms)
    np.testing.assert_allclose(valves.mean(axis=0), p, atol=0.015)
    np.testing.assert_array_equal(_act(policy, levels[:3]), np.tile((p > 0.5).astype(np.int8), (3, 1)))


@pytest.fixture(scope="module")
def leak_buffer() -> Any:
    return random_valve_buffer(LEAK.apply(), steps=300, seed=4)


@pytest.fixture(scope="module")
def identification(leak_buffer) -> Any:
    return identify(leak_buffer, None)


def test_the_scorer_scores_ppo_candidates_as_told(leak_buffer, identification) -> None:
    candidates = [Candidate(None, uncertain(), "uncertain"), Candidate(None, saturated(), "saturated"),
                  Candidate(None, ClosedValves(), "closed", kind="rule")]
    settings = TwinScoreSettings(horizon=HORIZON, samples=3, starts=2, starts_from="reset",
                                 policy_actions="deterministic")
    deterministic = TwinScorer(settings).score(candidates, leak_buffer, identification=identification)
    sampled = TwinScorer(settings, policy_actions="sampled")
    first = sampled.score(candidates, leak_buffer, identification=identification)
    again = sampled.score(candidates, leak_buffer, identification=identification)
    assert first.scores == again.scores
    assert first.diagnostics["settings"]["policy_actions"] == "sampled"
    assert first.scores[0] != pytest.approx(deterministic.scores[0])
    assert first.scores[1:] == pytest.approx(deterministic.scores[1:], abs=1e-9)
    with pytest.raises(ValueError, match="policy_actions"):
        TwinScoreSettings(policy_actions="greedy")


def test_the_gate_scores_as_told_records_it_and_shares_the_rules_scores(leak_buffer, identification,
                                                                         monkeypatch) -> None:
    rules = [Candidate(None, ClosedValves(), "closed", kind="rule")]
    policies = [Candidate(None, uncertain(), "uncertain"), Candidate(None, saturated(), "saturated")]
    calls: list[tuple[str, list[str]]] = []
    real = TwinGate._score

    def counted(self: TwinGate, candidates: Any) -> Any:
        calls.append((self.policy_actions, [c.name for c in candidates]))
        return real(self, candidates)

    monkeypatch.setattr(TwinGate, "_score", counted)
    gate = TwinGate(leak_buffer, identification, horizon=HORIZON, rules=rules)
    decided, _ = gate.run(policies)
    assert gate.policy_actions == decided.record["policy_actions"] == "deterministic"
    assert decided.record["objective"] == "rate"  # the gate scores reward rates by default
    sampled = gate.with_policy_actions("sampled")
    assert gate.with_policy_actions("deterministic") is gate
    flown, _ = sampled.run(policies)
    assert flown.record["policy_actions"] == "sampled" and gate.policy_actions == "deterministic"
    assert flown.record["objective"] == "rate"  # a sibling keeps the objective
    assert calls == [("deterministic", ["closed"]), ("deterministic", ["uncertain", "saturated"]),
                     ("sampled", ["uncertain", "saturated"])]  # the rules scored once for both
    scores, sampled_scores = decided.record["scores"], flown.record["scores"]
    assert sampled_scores["closed"] == scores["closed"]
    assert sampled_scores["saturated"] == pytest.approx(scores["saturated"], abs=1e-9)
    assert sampled_scores["uncertain"] != pytest.approx(scores["uncertain"])
    direct = TwinGate(leak_buffer, identification, horizon=HORIZON, rules=rules, policy_actions="sampled")
    again, _ = direct.run(policies)
    assert again.record["scores"] == sampled_scores  # reproducible, and a sibling scores as a new gate
    with pytest.raises(ValueError, match="policy_actions"):
        TwinGate(leak_buffer, identification, horizon=HORIZON, rules=rules, policy_actions="both")


def test_policies_flown_together_fly_as_each_alone(twin, starts) -> None:
    """The twin evaluates its PPO policies in one batched pass (a PolicyStack): each policy's roll-outs
    are the ones it has flown alone (one SB3 forward pass per step), deterministic and sampled; policies
    of another network layout are flown one at a time beside them, with the same numbers."""
    from stable_baselines3 import PPO
    from torch import nn

    from service.reuse.twin import _policy_stack
    from tests.reuse import TinyValveEnv

    models = [make_model(seed=s) for s in (1, 2, 3)]
    indices, stack = _policy_stack([ClosedValves(), *models])
    assert indices == [1, 2, 3] and stack is not None
    narrow = PPO("MlpPolicy", TinyValveEnv(), n_steps=20, batch_size=20, seed=4, device="cpu",
                 policy_kwargs={"net_arch": [16], "activation_fn": nn.Tanh})
    assert _policy_stack([models[0], narrow]) == ([], None)  # layouts differ: one at a time
    for mode in ("deterministic", "sampled"):
        together = twin.returns([ClosedValves(), *models], starts, HORIZON, policy_actions=mode, seed=2)
        mixed = twin.returns([narrow, *models], starts, HORIZON, policy_actions=mode, seed=2)
        for i, model in enumerate(models, start=1):
            alone = twin.returns([model], starts, HORIZON, policy_actions=mode, seed=2)
            np.testing.assert_allclose(together[i], alone[0], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(mixed[i], alone[0], rtol=1e-9, atol=1e-9)
        alone = twin.returns([narrow], starts, HORIZON, policy_actions=mode, seed=2)
        np.testing.assert_allclose(mixed[0], alone[0], rtol=1e-9, atol=1e-9)


def test_the_gate_adopts_a_ranking_scored_as_it_scores(leak_buffer, identification, monkeypatch) -> None:
    """A ranking made with the gate's settings (the scorer's defaults but the horizon, here) hands the gate
    its rules' and policies' scores: the gate rolls out only what the ranking did not score (a new policy,
    or the policies scored the other way), with the numbers a fresh gate computes. A ranking made
    otherwise is not adopted."""
    from service.control.pipeline import Ranking

    rules = [Candidate(None, ClosedValves(), "closed", kind="rule")]
    policies = [Candidate(None, uncertain(), "uncertain"), Candidate(None, saturated(), "saturated")]
    scorer = TwinScorer(horizon=HORIZON)
    result = scorer.score([*policies, *rules], leak_buffer, identification=identification)
    ranking = Ranking([*policies, *rules], result, policies[0], "twin")
    calls: list[list[str]] = []
    real = TwinGate._score

    def counted(self: TwinGate, candidates: Any) -> Any:
        calls.append([c.name for c in candidates])
        return real(self, candidates)

    monkeypatch.setattr(TwinGate, "_score", counted)
    gate = TwinGate(leak_buffer, identification, horizon=HORIZON, rules=rules, policy_actions="sampled")
    assert gate.adopt(ranking)
    newcomer = Candidate(None, biased_policy(np.full(6, 1.0), seed=2), "newcomer")
    decided, _ = gate.run([*policies, newcomer])
    assert calls == [["newcomer"]]  # the ranked policies and the rules were not rolled out again
    deterministic, _ = gate.with_policy_actions("deterministic").run(policies)
    assert calls[-1] == ["uncertain", "saturated"]  # scored the other way: rolled out
    fresh = TwinGate(leak_buffer, identification, horizon=HORIZON, rules=rules, policy_actions="sampled")
    expected, _ = fresh.run([*policies, newcomer])
    assert decided.record["scores"] == pytest.approx(expected.record["scores"], abs=1e-12)
    other = TwinGate(leak_buffer, identification, horizon=HORIZON + 1, rules=rules)
    assert not other.adopt(ranking)  # another horizon: its own roll-outs
    elsewhere = TwinGate(leak_buffer, identification, horizon=HORIZON,
                         rules=[Candidate(None, ClosedValves(), "closed", kind="rule")])
    assert not elsewhere.adopt(ranking)  # other rule candidates: nothing to match them by

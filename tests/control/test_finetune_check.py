"""``FTC_ADAPTATION=twin``: the fine-tuning check of a PPO policy fine-tuned live on a trusted twin.

The test library's policies are untrained and model-predictive control on the twin beats them on the
leak (tests/control/test_rehearsal_adaptation.py). A gate margin of 90 % makes the gate choose a PPO
policy all the same, so it is fine-tuned live; the check then asks the gate again every rollout. With
the check's own margin at 0 the policy, still far behind MPC on the twin, loses at the first check and
MPC flies from the next step; with the gate's margin it keeps learning.
"""

from __future__ import annotations

import pytest

from library_store import LibraryStore
from service.control.plant import Mode
from tests.control import BUFFER, ROLLOUT, leak_fault, new_plant_id

#: the rehearsal starts from the nominal policy (conftest.short_ranking)
pytestmark = pytest.mark.usefixtures("short_ranking")

#: the pipeline, not the store, is under test (tests/library_store runs both backends)
DATABASE_BACKENDS = ("sqlite",)

#: a budget of three rollouts, checked after each
BUDGET = 3 * ROLLOUT


def _checked_hub(hub_factory, **overrides):
    values = {"adaptation": "twin", "finetune_steps": BUDGET, "rehearsal_steps": 1,
              "rehearsal_imitation": False, "seed": 3, "gate_horizon": 300, "gate_margin": 0.9,
              "finetune_check_every": ROLLOUT}
    values.update(overrides)
    return hub_factory(**values)


def test_a_rule_that_beats_the_policy_fine_tuned_live_takes_over_at_a_check(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _checked_hub(hub_factory, finetune_check_margin=0.0)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + BUDGET + 20)
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    progress = record.progress
    gate = progress["gate"]
    assert gate["kind"] == "policy" and gate["best_rule"]["name"] == "mpc"  # chosen within the 90 % margin
    check = progress["finetune_check"]
    assert check["every"] == ROLLOUT and check["margin"] == 0.0 and check["policy"] == gate["choice"]
    assert len(check["checks"]) == 1  # the first check switched: nothing more to check
    first = check["checks"][0]
    assert not first["keeps"] and first["rule"] == "mpc" and first["rule_score"] > first["score"]
    switch = check["switch"]
    assert switch["to"] == "mpc" and switch["from"] == gate["choice"]
    assert switch["after_steps"] == first["after_steps"] == ROLLOUT
    assert switch["weights_version"] >= 1  # the policy as the first update left it

    adapting = [r for r in replies if r.mode is Mode.ADAPTING]
    assert len(adapting) == BUDGET
    assert all(r.flying == "policy" for r in adapting[:ROLLOUT])
    assert all(r.flying == "mpc" and r.policy_id is None for r in adapting[ROLLOUT + 1:])
    # fine-tuning stopped at the switch: no update after the first rollout
    assert progress["updates"] == 1 and [p["steps"] for p in progress["curve"]] == [ROLLOUT]
    # the rule is watched from then on, as a rule the gate chose
    assert progress["monitor"]["flying"] == "mpc" and progress["monitor"]["episodes"]
    marks = [m for m in controller.telemetry.marks() if m["kind"] == "switch"]
    assert [m["label"] for m in marks] == ["mpc"] and marks[0]["detail"]["after_steps"] == ROLLOUT
    # a rule is never stored; the rule goes on flying after the budget
    assert record.status == "completed" and replies[-1].flying == "mpc"


def test_a_policy_that_stays_within_the_margin_keeps_learning(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _checked_hub(hub_factory)  # the check's margin is the gate's 90 %
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    replies = loop.run(BUFFER + BUDGET + 20)
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    check = record.progress["finetune_check"]
    assert check["margin"] == 0.9 and check["switch"] is None
    # checked after each rollout but the last (the budget ends there)
    assert [c["after_steps"] for c in check["checks"]] == [ROLLOUT, 2 * ROLLOUT]
    assert all(c["keeps"] and c["rule"] == "mpc" for c in check["checks"])
    assert [c["weights_version"] for c in check["checks"]] == [1, 2]
    assert check["checks"][0]["score"] != check["checks"][1]["score"]  # the policy as PPO moved it
    assert all(r.flying == "policy" for r in replies if r.mode is Mode.ADAPTING)
    assert record.progress["updates"] == BUDGET // ROLLOUT
    assert record.status == "completed" and record.resulting_policy_id is not None


def test_without_checks_nothing_is_recorded(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = _checked_hub(hub_factory, finetune_check_every=0, finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop, adaptation_id = leak_fault(controller)
    loop.run(BUFFER + ROLLOUT + 20)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.progress["gate"]["kind"] == "policy" and "finetune_check" not in record.progress


@pytest.mark.parametrize("field, value", [("finetune_check_every", -1), ("finetune_check_margin", -0.1),
                                          ("finetune_check_margin", 1.0)])
def test_bad_check_settings_are_refused(field: str, value: float) -> None:
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match=field):
        Settings(**{field: value})


def test_the_check_puts_the_burden_of_proof_on_the_rule() -> None:
    """A rule takes over only when its lead, less the evidence's paired standard errors, is beyond the
    margin: the reverse of the gate, which makes the policy prove its place (switching ends fine-tuning)."""
    from service.control.pipeline import GateStage, check_keeps

    rule, margin = 500.0, 0.005  # the margin: 2.5 behind the rule
    assert check_keeps(499.0, rule, 0.3, margin, 1.0)  # inside the margin
    # 3.0 behind with a paired error of 1.0: the gate would not choose the policy, the check keeps it
    assert not GateStage.within_margin(497.0 - rule - 1.0, rule, margin)
    assert check_keeps(497.0, rule, 1.0, margin, 1.0)
    assert not check_keeps(496.0, rule, 1.0, margin, 1.0)  # 4.0 behind: beyond the margin on the evidence
    assert not check_keeps(497.0, rule, None, margin, 1.0)  # no paired error: the scores alone
    assert not check_keeps(497.0, rule, 1.0, margin, 0.0)  # evidence 0: the scores alone
    assert check_keeps(510.0, rule, 50.0, 0.0, 1.0)  # a policy ahead of the rule always keeps learning

"""The twin pipelines' gate scores a PPO candidate as the method flies it (``gate_policy_actions``).

Twin and Twin (no rehearsal) fine-tune the gated policy live, so it flies PPO's sampled actions and the
gate scores it so; Twin (no exploration) flies it deterministically and the gate scores that. The mode is
in the configuration and in every ``adapt`` run's cache key (cached runs of the old gate are not reused),
and in no other run's. Real parts: identification, the twin scorer, the rank stage and the gate; the
rehearsal is replaced by one that returns its start (the gate is what is tested), a short gate horizon.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest
import torch

from service.experiments import twin_runs
from service.experiments.fmatrix import ExperimentConfig, PolicySet, Run, run_hash
from service.experiments.runs import ADAPT_FIELDS, GATE_POLICY_ACTIONS
from simulator.faults import parse_fault

CONFIG = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0)
KEY_POLICIES = PolicySet(zips={"nominal": b"extant policy", "leaks-2": b"candidate policy"})


def test_the_mode_is_in_the_config_and_every_adapt_runs_key_only() -> None:
    assert CONFIG.gate_policy_actions == "as-flown" and "as-flown" in GATE_POLICY_ACTIONS
    assert "gate_policy_actions" in ADAPT_FIELDS
    assert CONFIG.fingerprint()["gate_policy_actions"] == "as-flown"
    old = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0,
                           gate_policy_actions="deterministic")
    for method in ("twin", "twin-norehearsal", "twin-noexplore", "mpc-twin"):
        run = Run("adapt", method, "leaks-1", 0, ("leaks-2",))
        assert run_hash(run, CONFIG, KEY_POLICIES) != run_hash(run, old, KEY_POLICIES), method
    for run in (Run("buffer", "nominal", "leaks-1", 0), Run("finetune", "leaks-2", "leaks-1", 1),
                Run("rule", "mpc", "leaks-1", 0)):
        assert run_hash(run, CONFIG, KEY_POLICIES) == run_hash(run, old, KEY_POLICIES), run
    with pytest.raises(ValueError, match="gate_policy_actions"):
        ExperimentConfig(gate_policy_actions="sometimes")


def test_the_gates_objective_is_in_the_config_and_every_adapt_runs_key_only() -> None:
    assert CONFIG.gate_objective == "rate" and "gate_objective" in ADAPT_FIELDS
    old = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0,
                           gate_objective="return")
    run = Run("adapt", "twin", "leaks-1", 0, ("leaks-2",))
    assert run_hash(run, CONFIG, KEY_POLICIES) != run_hash(run, old, KEY_POLICIES)
    finetune = Run("finetune", "leaks-2", "leaks-1", 1)
    assert run_hash(finetune, CONFIG, KEY_POLICIES) == run_hash(finetune, old, KEY_POLICIES)
    with pytest.raises(ValueError, match="gate_objective"):
        ExperimentConfig(gate_objective="profit")


def test_each_method_gates_as_it_flies() -> None:
    as_flown = {m: twin_runs.gate_policy_actions(m, CONFIG) for m in ("twin", "twin-norehearsal",
                                                                          "twin-noexplore")}
    assert as_flown == {"twin": "sampled", "twin-norehearsal": "sampled", "twin-noexplore": "deterministic"}
    for mode in ("deterministic", "sampled"):
        config = ExperimentConfig(gate_policy_actions=mode)
        assert {twin_runs.gate_policy_actions(m, config) for m in as_flown} == {mode}


@pytest.fixture(scope="module")
def decision_inputs() -> tuple[Any, Any]:
    from service.reuse.identification import identify
    from tests.reuse.test_identification import random_valve_buffer

    buffer = random_valve_buffer(parse_fault("leaks-1").apply(), steps=300, seed=4)
    return buffer, identify(buffer, None)


def _no_rehearsal(start: Any, identification: Any, settings: Any, *, buffer: Any = None) -> Any:
    """A rehearsal that returns its start, having spent no twin step."""
    return SimpleNamespace(model=SimpleNamespace(policy=start), steps=0, imitation_steps=0,
                           to_dict=lambda: {"steps": 0})


def test_the_decisions_gate_records_how_it_scored(tiny_library, decision_inputs, monkeypatch) -> None:
    import service.control.rehearsal as rehearsal

    monkeypatch.setattr(rehearsal, "rehearse", _no_rehearsal)
    buffer, identification = decision_inputs
    config = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0,
                              gate_horizon=20)
    methods = ("twin-norehearsal", "twin", "twin-noexplore")
    run = Run("adapt", "twin", "leaks-1", 0, ("leaks-2",))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small forward passes on a shared machine
    try:
        flights = twin_runs._decide(methods, buffer, identification, run, config, tiny_library.zips)
    finally:
        torch.set_num_threads(threads)
    gates = {m: flights[m].record["gate"] for m in methods}
    for method, gate in gates.items():
        assert gate["policy_actions"] == twin_runs.gate_policy_actions(method, config), method
        assert gate["horizon"] == 20
    # two gates after the rehearsal, the rules' scores the same for both
    assert flights["twin"].record is not flights["twin-noexplore"].record
    assert gates["twin"]["best_rule"] == gates["twin-noexplore"]["best_rule"]
    assert gates["twin"]["scores"]["mpc"] == gates["twin-noexplore"]["scores"]["mpc"]
    assert {gates[m]["policy_actions"] for m in methods} == {"sampled", "deterministic"}

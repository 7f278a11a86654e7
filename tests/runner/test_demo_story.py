"""The demo's story from a twin adaptation, without a controller: where the swap is, the four phases,
the printed lines (identified fault, ranking, rehearsal, gate, fault-to-swap), the figure, and the
retirement of an earlier run's consolidated policy."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from service.commands.demo import (
    STORY_PHASES,
    _flown_by,
    _flyer,
    _retire_earlier_results,
    find_swap,
    story_lines,
    story_phases,
    twin_learning_lines,
)
from service.commands.demo_figure import PhasePanel, plot_phases, representative
from simulator.results import EpisodeSummary, PlantRunResult
from simulator.telemetry import StepRecord

EPISODE = 10  # steps per synthetic episode
FAULT, DIAGNOSIS, INTERIM, GATE, DONE = 10, 12, 25, 40, 60


def _record(step: int, mode: str, policy_id: int | None, flying: str = "") -> StepRecord:
    return StepRecord(
        plant_id="p", step=step, episode=step // EPISODE, t=step % EPISODE, levels=(0.5,) * 6,
        valves=(1,) * 6, reward=1.0 + (step // EPISODE), components={}, supplied=0.1,
        terminated=step % EPISODE == EPISODE - 1, truncated=False, mode=mode, policy_id=policy_id,
        flying=flying,
        fault="leaks-1" if step >= FAULT else "nominal", fault_active=step >= FAULT,
        diagnosed=step >= DIAGNOSIS, fallback=False, latency_ms=1.0,
        reset_levels=(0.6,) * 6 if step % EPISODE == 0 else None,
    )


def _run(interim_policy: int | None) -> PlantRunResult:
    """80 steps, 8 episodes: nominal, buffering, ranking (the interim from step 25), adapting from 40,
    nominal again from 60 (as an older controller answers: no ``flying``)."""
    records = []
    for step in range(80):
        if step < DIAGNOSIS:
            mode, policy = "nominal", 3
        elif step < 20:
            mode, policy = "buffering", 3
        elif step < INTERIM:
            mode, policy = "ranking", 3
        elif step < GATE:
            mode, policy = "ranking", interim_policy
        elif step < DONE:
            mode, policy = "adapting", None
        else:
            mode, policy = "nominal", None
        records.append(_record(step, mode, policy))
    return _result(records)


def _result(records: list[StepRecord]) -> PlantRunResult:
    episodes = [
        EpisodeSummary(e, e * EPISODE, EPISODE, float(sum(r.reward for r in records[e * 10 : e * 10 + 10])),
                       "after fault" if e else "before fault", 0, "nominal")
        for e in range(8)
    ]
    return PlantRunResult(plant_id="p", records=records, episodes=episodes, fault_steps=[FAULT],
                          diagnosis_steps=[DIAGNOSIS], adaptation_ids=[1], adaptation_done_step=DONE)


def _adaptation(choice: str = "mpc", interim: str = "mpc") -> dict[str, Any]:
    """A twin adaptation's record as ``GET /v1/adaptations/{id}`` gives it (shape of a real demo run)."""
    rule = choice != "rehearsed nominal"
    return {
        "id": 1, "status": "completed", "scorer": "twin", "resulting_policy_id": 6, "chosen_policy_id": None,
        "identification": {"fault": {"kind": "leak", "tanks": [0], "magnitude": 0.005}, "explained": True,
                           "diagnosis_agrees": True, "unidentified": []},
        "scores": [
            {"policy_id": 3, "name": "nominal", "score": 79.26, "interval": [79.26, 79.27]},
            {"policy_id": 1, "name": "leaks-2", "score": 78.63, "interval": [78.63, 78.64]},
            {"policy_id": None, "name": "closed", "score": 79.0, "kind": "rule", "interval": [79.0, 79.1]},
            {"policy_id": None, "name": "mpc", "score": 83.64, "kind": "rule", "interval": [83.64, 83.65]},
        ],
        "progress": {
            "diagnosis": {"kind": "leak", "tanks": [0], "magnitude": 0.005}, "extant_policy_id": 3,
            "steps": 50, "updates": 0,
            "gate": {
                "choice": choice, "kind": "rule" if rule else "policy", "policy_id": None if rule else 3,
                "best_policy": {"name": "rehearsed nominal", "policy_id": 3, "score": 199.46},
                "best_rule": {"name": "mpc", "score": 217.02}, "margin": 0.005, "horizon": 300,
                "evidence": 1.0, "paired_se": 4.25,
                "scores": {"rehearsed nominal": 199.46, "nominal": 139.67, "closed": 139.67, "mpc": 217.02},
                "stage": "after rehearsal",
                "interim": {"choice": interim, "horizon": 300, "candidates": [
                    {"name": "nominal", "gate_score": 139.67, "gate_interval": [139.67, 139.68]},
                    {"name": "mpc", "gate_score": 217.02, "gate_interval": [217.02, 217.03]},
                ]},
                "fallback": {"name": "rehearsed nominal", "kind": "policy", "policy_id": 3, "score": 199.46},
            },
            "rehearsal": {"status": "done", "start": "nominal", "steps": 0, "updates": 0,
                          "imitation_steps": 3000, "wall_s": 22.8, "process_wall_s": 43.3,
                          "stopped_by": "wall", "twin_return_before": 139.67, "twin_return_after": 199.46,
                          "improved": True, "interim_steps": 2476},
            "monitor": {"flying": "mpc", "predicted_return": 371.9, "episodes": [
                {"live_return": 350.0, "clearly_worse": False}], "rollback": None},
        },
    }


def _interim_mark(kind: str, label: str, at: float) -> list[dict[str, Any]]:
    return [{"kind": "mode", "label": "ranking", "time": at - 5, "detail": None},
            {"kind": "interim", "label": label, "time": at, "detail": {"kind": kind}}]


def test_a_kept_rule_has_flown_since_the_interim_step_and_the_story_says_so() -> None:
    result = _run(interim_policy=None)
    wall = {step: 1000.0 + 0.5 * step for step in range(80)}
    swap = find_swap(result, _adaptation(), _interim_mark("rule", "mpc", 1005.0), wall)
    assert (swap.interim_step, swap.gate_step, swap.swap_step) == (INTERIM, GATE, INTERIM)
    assert swap.steps == INTERIM - FAULT and swap.seconds == pytest.approx(0.5 * (INTERIM - FAULT))

    phases = story_phases(result, swap)
    assert list(phases) == list(STORY_PHASES)
    counts = [len(phase.episodes) for phase in phases.values()]
    assert counts == [1, 1, 3, 2]  # episode 2 straddles the swap, episode 5 the adaptation's end
    assert phases["after adaptation"].mean_return == pytest.approx(10 * (7 + 8) / 2)

    text = "\n".join(story_lines(result, _adaptation(), swap, phases))
    assert "diagnosis: leak 0.005 m^3/s in tank 0" in text
    assert "identified from the buffer: identified leak 0.005 m^3/s in tank 0" in text
    assert "mpc (rule)" in text and "closed (rule)" in text and "nominal (policy 3)" in text
    assert "[83.64, 83.65]" in text and "gate (300 steps)  217.02" in text
    assert "3000 steps imitating MPC" in text and "stopped by wall" in text
    assert "twin return 139.67 before -> 199.46 after (improved)" in text
    assert "mpc (rule) flies, score 217.02" in text
    assert "its lead less 1 paired standard error (4.25) of the start-by-start difference" in text
    assert "best policy rehearsed nominal 199.46; best rule mpc 217.02; fallback rehearsed nominal" in text
    assert "the gate chose a rule: MPC on the identified twin flies the plant" in text
    assert "is 17.56 (8.1 %) behind it on the twin" in text
    assert f"fault to swap: {INTERIM - FAULT} steps ({INTERIM - FAULT} s simulated, 7.5 s wall)" in text
    assert "the gate kept the interim controller" in text
    assert "steps: fault 10 -> (+2, 1.0 s) diagnosis 12 -> (+0, 0.0 s) buffering 12" in text
    assert "buffering 12 -> (+8, 4.0 s) ranking 20" in text
    assert "-> (+5, 2.5 s) mpc flies while rehearsing 25 -> (+15, 7.5 s) the gate decides 40" in text
    assert "consolidated as policy 6" in text and "mpc goes on flying" in text
    assert "policies in control: 3 -> rule" in text


def test_a_policy_the_gate_did_not_keep_flies_from_the_gate_step() -> None:
    result = _run(interim_policy=1)
    wall = {step: 1000.0 + step for step in range(80)}
    adaptation = _adaptation(choice="rehearsed nominal", interim="leaks-2")
    swap = find_swap(result, adaptation, _interim_mark("policy", "leaks-2", 1000.0 + INTERIM - 0.5), wall)
    assert swap.interim_step == INTERIM and swap.interim == "leaks-2"
    assert swap.swap_step == GATE and swap.steps == GATE - FAULT
    text = "\n".join(story_lines(result, adaptation, swap, story_phases(result, swap)))
    assert "rehearsed nominal (policy 3) flies" in text
    assert "the gate chose a rule" not in text
    assert "leaks-2 flies while rehearsing 25 -> (+15, 15.0 s) the gate's choice flies 40" in text


def test_without_a_rehearsal_the_swap_is_the_gate_step() -> None:
    result = _run(interim_policy=3)
    adaptation = _adaptation()
    adaptation["progress"]["rehearsal"] = {"status": "skipped", "reason": "FTC_REHEARSAL_STEPS is 0"}
    swap = find_swap(result, adaptation, [], {})
    assert swap.interim_step is None and swap.swap_step == GATE and swap.seconds is None
    text = "\n".join(story_lines(result, adaptation, swap, story_phases(result, swap)))
    assert "rehearsal: skipped (FTC_REHEARSAL_STEPS is 0)" in text
    assert f"fault to swap: {GATE - FAULT} steps ({GATE - FAULT} s simulated) until mpc flew" in text


def _flying_run(interim_mode: str) -> PlantRunResult:
    """As a controller that sends ``flying`` answers: policy 3 until the interim rule ``mpc`` flies from
    step 25 (in ``interim_mode``), the gate keeps it at 40, and it goes on flying after the adaptation."""
    records = []
    for step in range(80):
        if step < DIAGNOSIS:
            mode, policy, flying = "nominal", 3, "policy"
        elif step < 20:
            mode, policy, flying = "buffering", 3, "policy"
        elif step < INTERIM:
            mode, policy, flying = "ranking", 3, "policy"
        elif step < GATE:
            mode, policy, flying = interim_mode, None, "mpc"
        elif step < DONE:
            mode, policy, flying = "adapting", None, "mpc"
        else:
            mode, policy, flying = "nominal", None, "mpc"
        records.append(_record(step, mode, policy, flying))
    return _result(records)


def test_a_rule_the_records_name_flies_from_its_first_named_step_whatever_the_mode() -> None:
    # a newer controller's mode while the interim flies: the old inference (no policy id in mode
    # ranking) does not see the interim rule, the flying column names it
    result = _flying_run(interim_mode="rehearsing")
    wall = {step: 1000.0 + 0.5 * step for step in range(80)}
    marks = _interim_mark("rule", "mpc", 1005.0)
    swap = find_swap(result, _adaptation(), marks, wall)
    assert (swap.interim_step, swap.gate_step, swap.swap_step) == (INTERIM, GATE, INTERIM)
    assert swap.interim == "mpc" and swap.seconds == pytest.approx(0.5 * (INTERIM - FAULT))
    # the same records without the column (an older controller): the fallback inference misses it
    unnamed = _result([replace(r, flying="") for r in result.records])
    old = find_swap(unnamed, _adaptation(), marks, wall)
    assert (old.interim_step, old.swap_step) == (None, GATE)
    # the gate chose a rule the interim was not: it flies from its first named step
    adaptation = _adaptation(choice="mpc", interim="closed")
    closed = _result([replace(r, flying="closed") if INTERIM <= r.step < GATE + 3 else r
                      for r in result.records])
    swap = find_swap(closed, adaptation, _interim_mark("rule", "closed", 1005.0), wall)
    assert (swap.interim_step, swap.gate_step, swap.swap_step) == (INTERIM, GATE, GATE + 3)

    text = "\n".join(story_lines(result, _adaptation(), swap, story_phases(result, swap)))
    assert "policies in control: 3 -> rule mpc" in text
    assert _flyer(result.records[INTERIM]) == "rule mpc" and _flyer(result.records[0]) == "policy=3"
    assert _flyer(unnamed.records[INTERIM]) == "a rule flies"
    interim_episode = result.episodes[INTERIM // EPISODE]
    assert _flown_by(result.records, interim_episode, None) == "policy 3 (ranking), then mpc (rehearsing)"
    assert _flown_by(unnamed.records, interim_episode, None) == "policy 3 (ranking), then a rule (rehearsing)"


def test_the_figure_shows_one_median_episode_per_phase(tmp_path: Path) -> None:
    result = _run(interim_policy=None)
    assert representative(result.episodes[1:4]).episode == 2
    assert representative([]) is None
    panels = [PhasePanel("before", result.episodes[0], 1), PhasePanel("empty"),
              PhasePanel("after", result.episodes[7], 2, "mpc")]
    path = plot_phases(result.records, panels, tmp_path / "f.png", title="t", marks={"fault injected": FAULT})
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError):
        plot_phases(result.records, [], tmp_path / "g.png")


def test_only_an_earlier_runs_consolidated_policy_for_the_diagnosed_fault_is_retired(tmp_path: Path) -> None:
    import torch

    from library_store.migrate import upgrade
    from library_store.store import LibraryStore
    from service.rl.training import make_ppo
    from simulator.env import FuelTanksEnv
    from simulator.scenario import load_scenario

    torch.set_num_threads(1)
    url = f"sqlite:///{tmp_path / 'library.db'}"
    upgrade(url)
    model = make_ppo(FuelTanksEnv(), seed=0, n_steps=100)
    with LibraryStore.open(url) as store:
        nominal = store.add_policy(model, name="nominal", fault="nominal")
        trained = store.add_policy(model, name="leaks-1", fault="leaks-1")
        adapted = store.add_policy(model, name="adapted", fault="leaks-1", parent_id=nominal.id)
        other = store.add_policy(model, name="other", fault="leaks-2", parent_id=nominal.id)
    scenario = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "demo-leak.yaml")
    assert _retire_earlier_results(url, scenario) == [adapted.id]
    with LibraryStore.open(url) as store:
        statuses = {p.id: p.status for p in store.list_policies()}
    assert statuses == {nominal.id: "active", trained.id: "active", adapted.id: "retired", other.id: "active"}
    assert _retire_earlier_results(url, scenario) == []


def test_the_story_tells_the_learning_rounds_on_the_twin_while_a_rule_flies() -> None:
    result = _run(interim_policy=None)
    wall = {step: 1000.0 + 0.5 * step for step in range(80)}
    adaptation = _adaptation()
    swap = find_swap(result, adaptation, _interim_mark("rule", "mpc", 1005.0), wall)
    assert "learning on the twin" not in "\n".join(story_lines(result, adaptation, swap,
                                                               story_phases(result, swap)))
    rounds = [{"twin_score": 205.5, "rule_score": 217.02}, {"twin_score": 211.25, "rule_score": 217.02}]
    adaptation["progress"]["twin_learning"] = {"rule": "mpc", "rounds_planned": 3, "rounds": rounds,
                                               "status": "done", "stopped_by": "rounds", "took_over": None}
    text = "\n".join(story_lines(result, adaptation, swap, story_phases(result, swap)))
    assert ("learning on the twin while mpc flies: 2 of 3 round(s) (policy / rule: 205.50 / 217.02, "
            "211.25 / 217.02); the rule still flies (rounds)") in text
    adaptation["progress"]["twin_learning"]["took_over"] = {"round": 2, "after_steps": 1234,
                                                            "policy": "round 2 nominal", "from": "mpc"}
    text = "\n".join(story_lines(result, adaptation, swap, story_phases(result, swap)))
    assert "; round 2 nominal took over from mpc after round 2, 1234 live steps into the budget" in text


def test_the_story_names_the_flying_policy_when_the_rounds_run_under_a_deterministic_policy() -> None:
    """With live exploration off the rounds run while the gated PPO policy flies: the line names it (the
    record's ``rule`` is then None) and its gate score, not a rule's."""
    rounds = [{"twin_score": 201.0, "rule_score": None, "flying": "rehearsed nominal", "flying_score": 204.5}]
    adaptation = {"progress": {"twin_learning": {
        "rule": None, "flying": "rehearsed nominal", "rounds_planned": 2, "rounds": rounds,
        "status": "done", "stopped_by": "rounds", "took_over": None}}}
    (line,) = twin_learning_lines(adaptation)
    assert line == ("  learning on the twin while rehearsed nominal flies: 1 of 2 round(s) (policy / flying "
                    "policy: 201.00 / 204.50); rehearsed nominal still flies (rounds)")


def test_the_story_tells_the_fine_tuning_checks_and_a_switch_to_a_rule() -> None:
    from service.commands.demo import finetune_check_lines

    checks = [{"after_steps": 4000, "score": 508.81, "rule": "mpc", "rule_score": 510.24, "keeps": True}]
    record = {"every": 4000, "policy": "rehearsed pumps-3", "checks": checks, "switch": None}
    adaptation: dict[str, Any] = {"progress": {"finetune_check": record}}
    (line,) = finetune_check_lines(adaptation)
    assert line == ("  fine-tuning checks: 1 (every 4000 live steps) of rehearsed pumps-3; it kept learning "
                    "(last: 508.81 against mpc's 510.24)")
    checks.append({"after_steps": 8000, "score": 504.35, "rule": "mpc", "rule_score": 510.24, "keeps": False})
    record["switch"] = {"after_steps": 8000, "to": "mpc", "score": 504.35, "rule_score": 510.24}
    (line,) = finetune_check_lines(adaptation)
    assert line.endswith("; after 8000 steps mpc beat it on the twin (510.24 against 504.35): it flies from "
                         "then on")
    assert finetune_check_lines({"progress": {}}) == []

"""``adapt`` runs (issue 13's pipelines in the experiments) and the composite, mismatch and custom splits.

Real parts: the plant, identification, the twin scorer, the gate, rehearsal and PPO with the one
configuration; a tiny library of untrained policies (tests/experiments/conftest.py), short budgets.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.experiments import fmatrix
from service.experiments.cohort_runs import execute_cohort
from service.experiments.evaluation import adapt_run, runs_for
from service.experiments.fmatrix import ExperimentConfig, PolicySet, Run, adapt_tasks, run_hash
from service.experiments.protocol import FAMILY, composite_targets, custom_targets, make_trials
from service.experiments.twin_runs import execute_adapt
from simulator.faults import parse_fault

TABLE = {"leaks": ["leaks-1", "leaks-2"], "pumps": ["pumps-1", "pumps-2"]}
CATS = ("leaks", "pumps")
CONFIG = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=0)


def test_composite_split_draws_seeded_targets_and_ranks_the_whole_catalogue() -> None:
    trials = make_trials("composite", categories=CATS, faults_by_category=TABLE)
    assert len(trials) == 20 and {t.category for t in trials} == {"composite"}
    assert [t.target for t in trials] == composite_targets()  # the same targets every time
    assert composite_targets(25)[:20] == composite_targets(20)  # a longer list extends a shorter one
    for trial in trials:
        assert trial.library == ("leaks-1", "leaks-2", "pumps-1", "pumps-2")
        assert parse_fault(trial.target).key == trial.target  # named by its key, which parses back
        assert not trial.mismatched


def test_mismatch_split_identifies_without_the_targets_kinds() -> None:
    trials = make_trials("mismatch", categories=CATS, faults_by_category=TABLE)
    novel = make_trials("novel", categories=CATS, faults_by_category=TABLE)
    assert [(t.target, t.library) for t in trials] == [(t.target, t.library) for t in novel]
    for trial in trials:
        kinds = {c.kind for c in parse_fault(trial.target).components}
        assert trial.mismatched and not kinds & set(trial.identify_kinds)
        assert set(trial.identify_kinds) | kinds == set(FAMILY)


def test_custom_split_takes_a_targets_file_and_refuses_bad_ones(tmp_path) -> None:
    good = tmp_path / "targets.json"
    good.write_text(json.dumps([
        "leaks-1", [{"kind": "leak", "tanks": [2], "magnitude": 0.004},
                    {"kind": "valve_stuck", "tanks": [4], "magnitude": 0.5}],
    ]))
    names = custom_targets(good)
    assert names == ["leaks-1", "leak[2]@0.004+valve_stuck[4]@0.5"]
    trials = make_trials("custom", categories=CATS, faults_by_category=TABLE, extra_targets=names)
    assert trials[0].library == ("leaks-2", "pumps-1", "pumps-2")  # a catalogue target is left out
    assert trials[1].library == ("leaks-1", "leaks-2", "pumps-1", "pumps-2")
    with pytest.raises(ValueError, match="custom split needs its targets"):
        make_trials("custom", categories=CATS, faults_by_category=TABLE)
    for text, message in (("{", "not JSON"), ("[]", "non-empty JSON list"), ('["nominal"]', "nominal"),
                          ('[{"kind": "leak", "tanks": [9], "magnitude": 0.004}]', "target 0")):
        bad = tmp_path / "bad.json"
        bad.write_text(text)
        with pytest.raises(ValueError, match=message):
            custom_targets(bad)
    with pytest.raises(ValueError, match="cannot read"):
        custom_targets(tmp_path / "missing.json")


def test_adapt_runs_key_on_their_library_and_settings_and_leave_other_keys_alone(
    tiny_library, monkeypatch: pytest.MonkeyPatch
) -> None:
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["leaks-1"])[0]
    twin, mpc = adapt_run(trial, 0, "twin"), adapt_run(trial, 0, "mpc-twin")
    assert twin.library == ("leaks-2",) and mpc.library == ()  # MPC on the twin ranks nothing
    assert twin.label() != Run("adapt", "twin", "leaks-1", 0).label()
    other = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, rehearsal_steps=100)
    assert run_hash(twin, CONFIG, tiny_library) != run_hash(twin, other, tiny_library)
    finetune = Run("finetune", "leaks-2", "leaks-1", 0)
    assert run_hash(finetune, CONFIG, tiny_library) == run_hash(finetune, other, tiny_library)
    # the rehearsal's own defaults key the rehearsed methods, and only them
    keys = {run: run_hash(run, CONFIG, tiny_library) for run in (twin, mpc, finetune)}
    monkeypatch.setattr(fmatrix, "rehearsal_fingerprint", lambda: {"imitation_rounds": 99})
    assert run_hash(twin, CONFIG, tiny_library) != keys[twin]
    assert run_hash(mpc, CONFIG, tiny_library) == keys[mpc]
    assert run_hash(finetune, CONFIG, tiny_library) == keys[finetune]
    with pytest.raises(ValueError, match="unknown adaptation"):
        Run("adapt", "sideways", "leaks-1", 0)
    with pytest.raises(ValueError, match="only adapt runs"):
        Run("finetune", "leaks-2", "leaks-1", 0, library=("leaks-2",))
    runs = runs_for([trial], [0, 1], ["mpc-twin", "twin"])
    tasks = adapt_tasks([r for r in runs if r.kind == "adapt"], buffers=1)
    assert len(tasks) == 2 and all(len({(r.target, r.seed) for r in task}) == 1 for task in tasks)


@pytest.mark.slow
def test_adapt_runs_fly_the_buffer_then_the_decision(tiny_library: PolicySet) -> None:
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["leaks-1"])[0]
    methods = ("mpc-twin", "twin-norehearsal", "twin", "twin-noexplore")
    runs = [adapt_run(trial, 0, m) for m in methods]
    results = dict(zip(methods, execute_adapt(runs, CONFIG, tiny_library.zips), strict=True))
    buffer = execute_cohort([Run("buffer", "nominal", "leaks-1", 0)], CONFIG, tiny_library.zips)[0]
    for method, result in results.items():
        assert result["reward"].shape == (CONFIG.span,)
        # the same buffer as every other learning run of (target, seed): the pipelines share it
        np.testing.assert_array_equal(result["reward"][: CONFIG.buffer_steps], buffer["reward"])
        decision = json.loads(str(result["decision"]))
        assert decision["identification"]["fault"] == parse_fault("leaks-1").key, method
        assert decision["identification"]["explained"] is True
    assert str(results["mpc-twin"]["flies"]) == "mpc" and not bool(results["mpc-twin"]["learns"])
    gate = json.loads(str(results["twin-norehearsal"]["decision"]))["gate"]
    assert set(gate["scores"]) == {"nominal", "leaks-2", "closed", "mpc"}
    assert str(results["twin-norehearsal"]["flies"]) == gate["choice"]
    twin = json.loads(str(results["twin"]["decision"]))
    assert twin["rehearsal"]["imitation_steps"] > 0
    # the gate after the rehearsal keeps the unrehearsed start and the extant policy beside the rules
    start = twin["rehearsed_from"]
    assert set(twin["gate"]["scores"]) == {f"rehearsed {start}", start, "nominal", "closed", "mpc"}
    assert twin["interim_steps"] == int(results["twin"]["interim_steps"])
    assert twin["interim_steps"] == int(np.ceil(twin["twin_steps"] / CONFIG.twin_rate))
    # without exploration the ranking and rehearsal are the same; the gate scores the policies as each
    # method flies them live: sampled for Twin (fine-tuned live), deterministic without exploration
    noexplore = json.loads(str(results["twin-noexplore"]["decision"]))
    assert {k: v for k, v in noexplore.items() if k != "gate"} == {k: v for k, v in twin.items()
                                                                  if k != "gate"}
    modes = (twin["gate"]["policy_actions"], noexplore["gate"]["policy_actions"])
    assert modes == ("sampled", "deterministic")
    assert noexplore["gate"]["scores"]["mpc"] == twin["gate"]["scores"]["mpc"]
    assert gate["policy_actions"] == "sampled"  # Twin (no rehearsal) fine-tunes its pick live
    assert not bool(results["twin-noexplore"]["learns"])
    if str(results["twin"]["flies"]) == "mpc" and twin["interim"] == "mpc":  # one controller throughout
        np.testing.assert_array_equal(results["twin"]["reward"], results["mpc-twin"]["reward"])


@pytest.mark.slow
def test_a_gated_policy_without_rehearsal_is_the_finetune_run_of_that_policy(tiny_library) -> None:
    """With a margin that always prefers a policy, Twin (no rehearsal) fine-tunes the gate's policy
    online exactly as the F-matrix's finetune run of it does (same buffer, same streams)."""
    config = ExperimentConfig(budget=600, buffer_steps=200, zero_shot_episodes=1, gate_margin=0.99)
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["pumps-1"])[0]
    result = execute_adapt([adapt_run(trial, 0, "twin-norehearsal")], config, tiny_library.zips)[0]
    assert bool(result["learns"])
    pick = str(result["flies"])
    finetune = execute_cohort([Run("finetune", pick, "pumps-1", 0)], config, tiny_library.zips)[0]
    np.testing.assert_allclose(result["reward"], finetune["reward"], rtol=0, atol=1e-5)


@pytest.mark.slow
def test_a_tiny_experiment_reports_the_twin_pipelines(tiny_library, tmp_path) -> None:
    from service.experiments import ExperimentPlan, run_experiment, write_report

    plan = ExperimentPlan(splits=("single-mode",), seeds=(0,), scorers=("twin",), categories=CATS,
                          targets=("leaks-1",), config=CONFIG, methods=("mpc-twin", "twin-norehearsal"))
    result = run_experiment(plan, tiny_library, tmp_path, workers=1, progress=False, faults_by_category=TABLE)
    report = write_report(result, tmp_path)["report"].read_text()
    assert "## The twin pipelines (issue 13)" in report
    assert "| normalised (per unit) | normalised (row means) |" in report
    for name in ("MPC (twin)", "Twin (no rehearsal)"):
        assert f"| single-mode/leaks | {name} |" in report
    unit = result.units[0]
    assert unit.adapted["MPC (twin)"]["flies"] == "mpc"
    selection = unit.selection["twin"]
    assert 0.0 <= selection["regret_normalised"] <= 1.0
    assert "spearman_true" in selection
    raw = json.loads((tmp_path / "results.json").read_text())
    assert raw["plan"]["methods"] == ["mpc-twin", "twin-norehearsal"]
    assert raw["units"][0]["adapted"]["MPC (twin)"]["decision"]["identification"]["explained"] is True


def _step(n: int, reward: float, end: bool = False, early: bool = False) -> dict:
    """One step's output of a cohort of ``n`` plants (as PPOCohort.step_plants gives it)."""
    return {"reward": np.full(n, reward), "terminated": np.full(n, end and early),
            "truncated": np.full(n, end and not early),
            "components": {name: np.zeros(n) for name in ("centre", "balance", "activity", "deficit")}}


def _episode(gate, n: int, reward: float, steps: int = 300, early: bool = False) -> list[int]:
    rolled: list[int] = []
    for t in range(steps):
        rolled += gate(_step(n, reward, end=t == steps - 1, early=early))
    return rolled


def test_the_live_gate_rolls_back_after_m_clearly_worse_whole_episodes(monkeypatch) -> None:
    """The untrusted twin's live gate, as the controller runs it: reward per step of whole episodes
    against the extant policy's over the buffer, early ends counting their missed steps as no reward."""
    from service.experiments import twin_runs

    class Sink:
        def __call__(self, out) -> None:
            pass

    gate = twin_runs._LiveGate(Sink(), [True])
    assert (gate.episodes_needed, gate.tolerance) == (3, 0.25)  # the controller's defaults
    for _ in range(200):  # the buffer: the extant policy earns 1.0 per step, never ends early
        gate(_step(1, 1.0))
    assert gate.reference(0) == pytest.approx(1.0)
    gate.start_final()
    # the episode under way when the final controller took over is not its own whole: not judged
    assert _episode(gate, 1, 0.1, steps=99) == [] and gate.episodes[0] == []
    assert _episode(gate, 1, 0.8) == []  # within the tolerance (>= 0.75 per step)
    assert _episode(gate, 1, 0.7) == [] and _episode(gate, 1, 0.7) == []  # worse, twice
    assert _episode(gate, 1, 0.9) == []  # a good one breaks the run
    assert _episode(gate, 1, 0.7) == [] and _episode(gate, 1, 0.7) == []
    # an early end: 100 steps at 1.0 are 100 / 300 per step, clearly worse: the third in a row
    assert _episode(gate, 1, 1.0, steps=100, early=True) == [0]
    record = gate.record(0)
    assert [e["clearly_worse"] for e in record["episodes"]] == [False, True, True, False, True, True, True]
    assert record["episodes"][-1]["missing_steps"] == 200
    assert record["rollback"]["episodes"] == 3 and record["rollback"]["after_steps"] == 99 + 6 * 300 + 100
    assert _episode(gate, 1, 0.0) == []  # rolled back once: the extant policy is not judged


def test_an_unwatched_run_never_rolls_back() -> None:
    from service.experiments import twin_runs

    gate = twin_runs._LiveGate(lambda out: None, [False, True])
    for _ in range(50):
        gate(_step(2, 1.0))
    gate.start_final()
    rolled = [row for _ in range(4) for row in _episode(gate, 2, 0.0)]
    assert rolled == [1] and gate.record(0) is None and gate.record(1)["rollback"] is not None


@pytest.mark.slow
@pytest.mark.parametrize("method", ["twin-noexplore", "twin"])
def test_an_untrusted_twins_pick_rolls_back_to_the_extant_policy(tiny_library, monkeypatch, method) -> None:
    """On an unexplained buffer the twin methods fly the model-free pick, unlearned (Twin (no
    exploration)) or fine-tuned live (Twin), under the live gate: once it rolls back, the extant policy's
    deterministic action flies the rest of the budget (a fine-tuning stops), as in the controller."""
    from service.experiments import twin_runs

    config = ExperimentConfig(budget=1500, buffer_steps=300, zero_shot_episodes=1, rehearsal_steps=0)
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["leaks-1"])[0]
    run = adapt_run(trial, 0, method)
    real_identify = twin_runs.identify_buffer

    def unexplained(buffer, kinds=(), sensor_noise=0.0):
        import dataclasses

        return dataclasses.replace(real_identify(buffer, kinds, sensor_noise), explained=False)

    monkeypatch.setattr(twin_runs, "identify_buffer", unexplained)
    from service.control import pipeline

    class PickLeaks2(pipeline.RankStage):  # the model-free pick is another policy than the extant one
        def __init__(self, scorer, **options):
            super().__init__(scorer, pick="leaks-2", **options)

    monkeypatch.setattr(pipeline, "RankStage", PickLeaks2)
    import io

    import torch
    from stable_baselines3 import PPO

    opener = PPO.load(io.BytesIO(tiny_library.zips["leaks-2"]), device="cpu")
    with torch.no_grad():  # every valve open: unlike the extant policy's closed valves
        opener.policy.action_net.bias.fill_(5.0)
    blob = io.BytesIO()
    opener.save(blob)
    zips = {**tiny_library.zips, "leaks-2": blob.getvalue()}
    monkeypatch.setattr(twin_runs, "live_gate_settings", lambda: (1, -1e6))  # every live episode is "worse"
    gated = execute_adapt([run], config, zips)[0]
    decision = json.loads(str(gated["decision"]))
    assert decision["fallback"] == "extant" and bool(gated["learns"]) == (method == "twin")
    record = json.loads(str(gated["live_gate"]))
    assert record["basis"] == "extant" and record["rollback"] is not None
    # the same flight without a live gate, and the extant policy flown deterministically all along
    monkeypatch.setattr(twin_runs, "live_gate_settings", lambda: (10**6, -1e6))
    ungated = execute_adapt([run], config, zips)[0]
    assert json.loads(str(ungated["live_gate"]))["rollback"] is None
    switch = config.buffer_steps + int(record["rollback"]["after_steps"])
    np.testing.assert_array_equal(gated["reward"][:switch], ungated["reward"][:switch])
    assert decision["choice"] == "leaks-2"  # after the rollback the extant policy flies, not the pick
    assert not np.array_equal(gated["reward"][switch:], ungated["reward"][switch:])


def test_the_live_monitor_of_a_trusted_twin_rolls_back_to_the_gates_fallback() -> None:
    """A controller flying unchanged on a trusted twin, as the controller watches it: each whole
    episode's return against the twin's pessimistic prediction; M clearly worse in a row (below by more
    than the tolerance of the prediction) and the gate's fallback flies; without a fallback the rollback
    is recorded and nothing changes."""
    from service.experiments import twin_runs

    fallback = twin_runs.Controller("closed", "closed")
    monitors = [{"flying": "mpc", "predicted_return": 100.0, "fallback": fallback},
                {"flying": "mpc", "predicted_return": 100.0, "fallback": None}, None]
    gate = twin_runs._LiveGate(lambda out: None, [False, False, False], monitors)
    for _ in range(40):  # the buffer is not judged
        gate(_step(3, 0.0))
    gate.phase = "interim"
    assert _episode(gate, 3, 0.0, steps=10) == []  # nor is the interim, an episode ending in it included
    gate.start_final()
    # the first episode that ends after the gate is not judged, even when the gate fell on an episode's
    # start (as the controller's monitor)
    assert _episode(gate, 3, 0.1, steps=99) == []
    assert _episode(gate, 3, 80 / 300) == []  # 80 of a predicted 100: within the 25 % tolerance
    assert _episode(gate, 3, 70 / 300) == [] and _episode(gate, 3, 70 / 300) == []  # worse, twice
    assert _episode(gate, 3, 70 / 300) == [0]  # the third in a row: row 0 flies its fallback
    assert gate.replacement(0, {}) is fallback
    record = gate.record(0)
    assert record["basis"] == "twin" and record["fallback"] == "closed"
    assert [e["clearly_worse"] for e in record["episodes"]] == [False, True, True, True]
    assert record["rollback"]["to"] == "closed" and record["rollback"]["from"] == "mpc"
    assert record["rollback"]["after_steps"] == 10 + 99 + 4 * 300  # steps since the buffer
    assert gate.record(1)["rollback"]["to"] is None  # nothing to roll back to: recorded, nothing flies
    assert gate.record(2) is None  # not watched
    assert _episode(gate, 3, 0.0) == []  # once only
    with pytest.raises(ValueError, match="one judgement per run"):
        twin_runs._LiveGate(lambda out: None, [True], [monitors[0]])


@pytest.mark.slow
def test_a_trusted_twins_unchanged_flight_rolls_back_when_it_does_worse_than_predicted(
        tiny_library, monkeypatch) -> None:
    """Twin (no exploration) on an explained buffer: what the gate chose flies under the live monitor;
    a prediction no live episode can reach rolls it back to the gate's fallback after M episodes, the
    curves equal to the unwatched flight's up to then; ``--no-live-monitor`` flies the runs before."""
    import dataclasses

    from service.control import pipeline
    from service.experiments import twin_runs

    config = ExperimentConfig(budget=1500, buffer_steps=300, zero_shot_episodes=1, rehearsal_steps=0)
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["leaks-1"])[0]
    run = adapt_run(trial, 0, "twin-noexplore")
    monkeypatch.setattr(twin_runs, "live_gate_settings", lambda: (1, 0.25))
    watched = execute_adapt([run], config, tiny_library.zips)[0]
    honest = json.loads(str(watched["live_gate"]))
    assert honest["basis"] == "twin" and honest["flying"] == str(watched["flies"])
    assert honest["fallback"] is not None and honest["fallback"] != honest["flying"]
    assert [e["predicted_return"] for e in honest["episodes"]] == [honest["predicted_return"]] * len(
        honest["episodes"]) and len(honest["episodes"]) >= 3

    def unreachable(controllers, identification):
        return [{"mean": 1e6, "low": 1e6} for _ in controllers]

    monkeypatch.setattr(pipeline, "predicted_episode_returns", unreachable)
    rolled = execute_adapt([run], config, tiny_library.zips)[0]
    record = json.loads(str(rolled["live_gate"]))
    assert record["rollback"]["to"] == honest["fallback"] and record["rollback"]["episodes"] == 1
    unwatched = execute_adapt([run], dataclasses.replace(config, live_monitor=False), tiny_library.zips)[0]
    assert "live_gate" not in unwatched
    switch = config.buffer_steps + int(record["rollback"]["after_steps"])
    np.testing.assert_array_equal(rolled["reward"][:switch], unwatched["reward"][:switch])
    assert not np.array_equal(rolled["reward"][switch:], unwatched["reward"][switch:])  # the fallback flies
    # the honest prediction held: the watched flight is the unwatched one, bit for bit
    assert honest["rollback"] is None
    np.testing.assert_array_equal(watched["reward"], unwatched["reward"])
    assert run_hash(run, config, PolicySet(tiny_library.zips)) != run_hash(
        run, dataclasses.replace(config, live_monitor=False), PolicySet(tiny_library.zips))


def test_watched_flights_that_start_judging_at_different_steps_are_not_shared() -> None:
    """Equal flights are flown once; a watched flight's judging starts after its interim, so MPC flying
    throughout with and without an MPC interim are two flights once watched (one when unwatched)."""
    from service.experiments import twin_runs

    fault = parse_fault("leaks-1")
    mpc = twin_runs.Controller("mpc", "mpc", fault=fault)
    run = Run("adapt", "twin", "leaks-1", 0, ("leaks-2",))
    closed = twin_runs.Controller("closed", "closed")
    monitor = {"flying": "mpc", "predicted_return": 100.0, "fallback": closed}
    plain = twin_runs.Flight(mpc, learns=False)
    interim = twin_runs.Flight(mpc, learns=False, interim=mpc, interim_steps=16)
    assert twin_runs._signature(run, plain) == twin_runs._signature(run, interim)
    watched = twin_runs.Flight(mpc, learns=False, monitor=monitor)
    watched_interim = twin_runs.Flight(mpc, learns=False, interim=mpc, interim_steps=16, monitor=monitor)
    assert twin_runs._signature(run, watched) != twin_runs._signature(run, watched_interim)
    assert twin_runs._signature(run, watched) != twin_runs._signature(run, plain)


def test_the_report_counts_the_rollbacks_that_changed_what_flies() -> None:
    from service.experiments.report import rolled_back

    assert not rolled_back(None) and not rolled_back({"basis": "twin", "rollback": None})
    assert rolled_back({"basis": "extant", "rollback": {"after_steps": 900}})  # to the extant policy
    assert rolled_back({"basis": "twin", "rollback": {"to": "closed"}})
    assert not rolled_back({"basis": "twin", "rollback": {"to": None}})  # no fallback: nothing changed


@pytest.mark.slow
def test_the_finetune_check_switches_a_policy_fine_tuned_live_to_the_rule_that_beats_it(
        tiny_library, monkeypatch) -> None:
    """Twin (no rehearsal) with a margin that always prefers a policy: it is fine-tuned live and put to its
    gate again every rollout. A check that keeps it changes nothing, bit for bit; a check with no margin
    (MPC beats the untrained policy on the twin) switches to MPC at the first check, the curves equal to
    the unchecked run's up to there; 0 turns the check off and leaves the run's key as before."""
    import dataclasses

    from service.control import pipeline
    from service.experiments.runs import KEYED_APART

    config = ExperimentConfig(budget=1500, buffer_steps=200, zero_shot_episodes=1, gate_margin=0.99,
                              finetune_check_every=500)
    unchecked_config = dataclasses.replace(config, finetune_check_every=0)
    trial = make_trials("single-mode", categories=CATS, faults_by_category=TABLE, targets=["leaks-1"])[0]
    run = adapt_run(trial, 0, "twin-norehearsal")
    kept = execute_adapt([run], config, tiny_library.zips)[0]
    unchecked = execute_adapt([run], unchecked_config, tiny_library.zips)[0]
    assert bool(kept["learns"]) and "finetune_check" not in unchecked
    record = json.loads(str(kept["finetune_check"]))
    assert record["every"] == 500 and record["policy"] == str(kept["flies"]) and record["switch"] is None
    assert [c["after_steps"] for c in record["checks"]] == [500, 1000]  # none once the budget is spent
    assert all(c["keeps"] and c["rule"] == "mpc" for c in record["checks"])
    np.testing.assert_array_equal(kept["reward"], unchecked["reward"])

    strict = pipeline.finetune_check

    def without_margin(gate, policy, allow_mpc=True, margin=None):
        return strict(gate, policy, allow_mpc, 0.0)

    monkeypatch.setattr(pipeline, "finetune_check", without_margin)
    switched = execute_adapt([run], config, tiny_library.zips)[0]
    record = json.loads(str(switched["finetune_check"]))
    assert record["switch"]["to"] == "mpc" and record["switch"]["after_steps"] == 500
    assert len(record["checks"]) == 1 and not record["checks"][0]["keeps"]
    at = config.buffer_steps + 500
    np.testing.assert_array_equal(switched["reward"][:at], unchecked["reward"][:at])
    assert not np.array_equal(switched["reward"][at:], unchecked["reward"][at:])  # MPC flies
    # keys: the check is in the learning methods' keys when on, and nowhere when off
    policies = PolicySet(tiny_library.zips)
    assert "finetune_check_every" in KEYED_APART
    assert run_hash(run, config, policies) != run_hash(run, unchecked_config, policies)
    noexplore = adapt_run(trial, 0, "twin-noexplore")
    assert run_hash(noexplore, config, policies) == run_hash(noexplore, unchecked_config, policies)
    with pytest.raises(ValueError, match="finetune_check_every"):
        ExperimentConfig(finetune_check_every=-1)

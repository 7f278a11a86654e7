"""The per-plant controller on the real plant and a real library (SQLite and PostgreSQL).

Lockstep mode throughout (ranking and PPO updates run inside the step that triggers them), so each run is
deterministic and the tests can assert the exact sequence of modes.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import psycopg
import pytest
import torch
from psycopg import sql
from sqlalchemy.engine import make_url

from library_store import LibraryStore
from library_store.migrate import upgrade
from service import metrics
from service.control.hub import ControllerHub
from service.control.plant import Mode, SeqOutOfOrderError, StepRequest, UnknownPlantError
from service.reuse.scorers import SCORERS, SeedReturnScorer, register_scorer
from simulator.faults import CATALOGUE, parse_fault
from tests.conftest import DEFAULT_ADMIN_URL
from tests.control import (
    LEAK_0,
    LEAK_1,
    LEAK_4,
    PUMP_1,
    ROLLOUT,
    PlantLoop,
    library_model,
    modes,
    new_plant_id,
)
from tests.control.conftest import controller_settings

_COUNTERS = ("ftc_steps_total", "ftc_ppo_updates_total", "ftc_adaptations_total")


def _metric(name: str, **labels: str) -> float:
    """A sample of the controller's Prometheus registry (0 when absent)."""
    if name == "ftc_adaptations_total":
        labels = {"state": "completed"}
    return metrics.REGISTRY.get_sample_value(name, labels) or 0.0


def _checkpoints(store: LibraryStore, adaptation_id: int) -> dict[int, str]:
    """Status of every checkpoint policy an adaptation wrote, by policy id."""
    return {
        record.id: record.status
        for record in store.list_policies()
        if record.name.endswith("-checkpoint") and record.training.get("adaptation_id") == adaptation_id
    }


def _gone(pid: int) -> bool:
    """Whether no process (or only a zombie) has that id any more."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def _until(condition: Callable[[], bool], timeout: float = 60.0) -> bool:
    """Poll ``condition`` until it holds (True) or ``timeout`` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_fault_event_buffers_ranks_adapts_and_consolidates(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory()
    assert hub.nominal_policy_id == library["nominal"]
    plant_id = new_plant_id()
    controller = hub.get(plant_id)
    counters_before = {name: _metric(name) for name in _COUNTERS}
    loop = PlantLoop(controller, seed=1)
    loop.run(20)
    assert all(r.policy_id == library["nominal"] and r.mode is Mode.NOMINAL for r in loop.replies)

    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("leak-1-event", LEAK_1.to_dict())
    assert adaptation_id > 0
    assert controller.snapshot()["mode"] == "buffering"
    loop.run(100 + 2 * ROLLOUT + 20)

    assert modes(loop.replies) == ["nominal", "buffering", "adapting", "nominal"]
    buffering = [r for r in loop.replies if r.mode is Mode.BUFFERING]
    adapting = [r for r in loop.replies if r.mode is Mode.ADAPTING]
    # N = 100 transitions: the first is the command sent just before the event (its outcome arrives in
    # buffering), the step that completes the 100th already answers from the chosen policy; an episode
    # end inside the buffer adds one reply that starts no transition
    assert 99 <= len(buffering) <= 100
    assert all(r.policy_id == library["nominal"] for r in buffering)
    assert hub.flush(timeout=60)

    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed"
    assert record.scorer == "seed-return"
    assert record.buffer_summary["steps"] == 100
    scored = {entry["policy_id"]: entry["score"] for entry in record.scores}
    assert set(library.values()) <= set(scored)
    assert all(np.isfinite(score) for score in scored.values())
    chosen = max(record.scores, key=lambda entry: entry["score"])["policy_id"]
    assert record.chosen_policy_id == chosen
    assert all(r.policy_id == chosen for r in adapting)

    result = store.get_policy(record.resulting_policy_id)
    assert result.parent_id == chosen
    assert result.fault_key == LEAK_1.key
    assert result.status == "active"
    assert store.get_active_policy(plant_id) == result.id
    assert record.progress["steps"] == 2 * ROLLOUT and record.progress["updates"] == 2
    assert len(record.progress["curve"]) == 2
    # consolidated: the checkpoints (one per update, K = 1) are retired, and kept for the lineage
    checkpoint = store.get_policy(record.checkpoint_policy_id)
    assert checkpoint.status == "retired" and checkpoint.parent_id == chosen
    assert _checkpoints(store, adaptation_id) == {
        policy_id: "retired" for policy_id in _checkpoints(store, adaptation_id)
    }
    assert len(_checkpoints(store, adaptation_id)) == 2
    assert [p.id for p in store.lineage(result.id)][-2:] == [chosen, result.id]

    after = [r for r in loop.replies[-20:] if r.mode is Mode.NOMINAL]
    assert after and all(r.policy_id == result.id for r in after)
    snapshot = controller.snapshot()
    assert snapshot["mode"] == "nominal" and snapshot["active_policy_id"] == result.id
    grew = {name: _metric(name) - counters_before[name] for name in _COUNTERS}
    assert grew["ftc_steps_total"] >= len(loop.replies)
    assert grew["ftc_ppo_updates_total"] == 2
    assert grew["ftc_adaptations_total"] == 1
    assert _metric("ftc_plant_mode", plant_id=plant_id, mode="nominal") == 1
    assert _metric("ftc_plant_mode", plant_id=plant_id, mode="adapting") == 0
    assert _metric("ftc_step_latency_seconds_count") >= len(loop.replies)
    components = {"reward", "centre", "activity", "spread", "level", "deficit"}
    assert set(snapshot["recent_components"]) >= components


def test_a_fault_the_library_knows_reuses_its_policy_without_ranking(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory(finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=2)
    loop.run(5)
    loop.inject(LEAK_0)
    adaptation_id = controller.fault_event("known", {"kind": "leak", "tanks": [0], "magnitude": 0.005})
    loop.run(ROLLOUT + 10)

    assert modes(loop.replies) == ["nominal", "adapting", "nominal"]
    assert all(r.policy_id == library["leak-0"] for r in loop.replies if r.mode is Mode.ADAPTING)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.scorer == "exact-match" and record.scores is None
    assert record.chosen_policy_id == library["leak-0"]
    assert store.get_policy(record.resulting_policy_id).parent_id == library["leak-0"]


def _undiagnosed_pump_fault(store: LibraryStore, hub_factory) -> tuple[Any, Any]:
    """Fly a pump fault the controller is never told the name of, through one whole adaptation;
    returns the adaptation's record and its consolidated policy's."""
    hub = hub_factory(finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=3)
    loop.inject(PUMP_1)
    adaptation_id = controller.fault_event("undiagnosed", None)
    loop.run(101 + ROLLOUT + 10)
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed"
    return record, store.get_policy(record.resulting_policy_id)


def test_an_undiagnosed_fault_is_consolidated_under_the_identified_fault(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    record, result = _undiagnosed_pump_fault(store, hub_factory)
    assert record.identification["explained"]
    assert result.fault_key == parse_fault(record.identification["fault"]).key == parse_fault(PUMP_1).key
    assert result.parent_id == record.chosen_policy_id


def test_an_unidentified_undiagnosed_fault_is_consolidated_under_an_unknown_fault_record(
    store: LibraryStore, library: dict[str, int], hub_factory, failing_identification: None
) -> None:
    record, result = _undiagnosed_pump_fault(store, hub_factory)
    assert "error" in record.identification
    assert result.fault_name == "unknown-undiagnosed" and result.category == "unknown"
    assert result.fault_key not in {fault.key for fault in CATALOGUE}
    assert result.parent_id == record.chosen_policy_id


def test_steps_and_fault_events_are_idempotent(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory()
    plant_id = new_plant_id()
    controller = hub.get(plant_id)
    request = StepRequest(seq=7, episode=0, levels=(0.9,) * 6, supplied=0.0)
    first = controller.step(request)
    assert controller.step(request) == first
    assert controller.steps == 1
    with pytest.raises(SeqOutOfOrderError) as raised:
        controller.step(StepRequest(seq=6, episode=0, levels=(0.9,) * 6, supplied=0.0))
    assert raised.value.field == "seq" and "seq" in str(raised.value)
    assert controller.step(StepRequest(seq=8, episode=0, levels=(0.9,) * 6, supplied=0.02)).seq == 8

    one = controller.fault_event("event-1", LEAK_1.to_dict())
    assert controller.fault_event("event-1", LEAK_1.to_dict()) == one
    assert hub.flush(timeout=30)
    assert [a.id for a in store.list_adaptations(plant_id=plant_id)] == [one]
    # a second controller process (a restart) sees the recorded event too and starts nothing
    other = hub_factory()
    assert other.get(plant_id).fault_event("event-1", LEAK_1.to_dict()) == one
    assert other.flush(timeout=30)
    assert [a.id for a in store.list_adaptations(plant_id=plant_id)] == [one]

    with pytest.raises(UnknownPlantError):
        hub.get("never-seen", create=False)
    assert plant_id in hub.plants()


def test_a_new_fault_event_supersedes_the_running_adaptation(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory()
    plant_id = new_plant_id()
    controller = hub.get(plant_id)
    loop = PlantLoop(controller, seed=4)
    loop.inject(LEAK_1)
    first = controller.fault_event("first", LEAK_1.to_dict())
    loop.run(150)  # buffered, ranked, now fine-tuning
    assert controller.mode is Mode.ADAPTING
    loop.inject(LEAK_4)
    second = controller.fault_event("second", LEAK_4.to_dict())
    assert second != first
    snapshot = controller.snapshot()
    assert snapshot["mode"] == "buffering" and snapshot["buffer_fill"] == 0
    assert snapshot["adaptation_id"] == second
    loop.run(10)
    assert all(r.policy_id == library["nominal"] for r in loop.replies[-10:])
    assert hub.flush(timeout=30)
    superseded = store.get_adaptation(first)
    assert superseded.status == "superseded" and superseded.finished_at is not None
    assert superseded.resulting_policy_id is None
    assert superseded.checkpoint_policy_id is None  # 50 steps into its first rollout: no checkpoint yet
    assert store.get_adaptation(second).status == "buffering"
    assert store.get_active_policy(plant_id) == library["nominal"]


def test_an_adaptation_keeps_only_its_latest_checkpoint_and_none_once_superseded(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory(finetune_steps=4 * ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=11)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("checkpoints", LEAK_1.to_dict())
    loop.run(101 + 2 * ROLLOUT + 10)  # two updates, two checkpoints (K = 1)
    assert controller.snapshot()["finetune"]["updates"] == 2
    assert hub.flush(timeout=60)
    linked = store.get_adaptation(adaptation_id).checkpoint_policy_id
    checkpoints = _checkpoints(store, adaptation_id)
    assert len(checkpoints) == 2 and checkpoints.pop(linked) == "checkpoint"
    assert set(checkpoints.values()) == {"retired"}  # the first one: a resume needs only the latest

    controller.fault_event("supersedes-it", LEAK_4.to_dict())
    assert hub.flush(timeout=60)
    assert store.get_adaptation(adaptation_id).status == "superseded"
    assert set(_checkpoints(store, adaptation_id).values()) == {"retired"}
    chosen = store.get_adaptation(adaptation_id).chosen_policy_id
    assert all(store.get_policy(pid).parent_id == chosen for pid in _checkpoints(store, adaptation_id))


def test_a_restart_interrupts_the_older_unfinished_adaptations_and_retires_their_checkpoints(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    plant_id = new_plant_id()
    store.set_active_policy(plant_id, library["nominal"])
    stale = store.create_adaptation(plant_id, status="adapting", scorer="seed-return")
    checkpoint = store.add_policy(
        library_model(7), name=f"{plant_id}-leak-checkpoint", fault=LEAK_1, parent_id=library["leak-0"],
        status="checkpoint", training={"plant_id": plant_id, "adaptation_id": stale.id},
    )
    store.update_adaptation(stale.id, chosen_policy_id=library["leak-0"], checkpoint_policy_id=checkpoint.id)
    newer = store.create_adaptation(
        plant_id, status="buffering", scorer="seed-return", progress={"event_id": "newer", "budget": ROLLOUT}
    )

    hub = hub_factory()
    assert hub.get(plant_id, create=False).adaptation_id == newer.id
    assert hub.flush(timeout=30)
    assert store.get_adaptation(stale.id).status == "interrupted"
    assert store.get_policy(checkpoint.id).status == "retired"


def test_a_restarted_hub_resumes_plants_and_adaptations_from_their_checkpoint(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    plant_id = new_plant_id()
    first_hub = hub_factory(finetune_steps=3 * ROLLOUT)
    controller = first_hub.get(plant_id)
    loop = PlantLoop(controller, seed=5)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("to-resume", LEAK_1.to_dict())
    loop.run(101 + ROLLOUT + 50)  # one update done (and checkpointed), 50 steps into the second rollout
    assert controller.snapshot()["finetune"]["updates"] == 1
    first_hub.close()  # the process stops: what it wrote is flushed, the adaptation stays unfinished
    record = store.get_adaptation(adaptation_id)
    assert record.status == "adapting" and record.checkpoint_policy_id is not None

    hub = hub_factory(finetune_steps=3 * ROLLOUT)
    assert plant_id in hub.plants()
    resumed = hub.get(plant_id, create=False)
    snapshot = resumed.snapshot()
    assert snapshot["mode"] == "adapting" and snapshot["adaptation_id"] == adaptation_id
    assert snapshot["finetune"]["steps"] == ROLLOUT and snapshot["finetune"]["updates"] == 1
    assert snapshot["active_policy_id"] == library["nominal"]
    loop.controller = resumed
    loop.run(2 * ROLLOUT + 10)
    assert resumed.mode is Mode.NOMINAL
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed" and record.progress["updates"] == 3
    result = store.get_policy(record.resulting_policy_id)
    assert result.parent_id == record.chosen_policy_id and result.fault_key == LEAK_1.key
    assert store.get_active_policy(plant_id) == result.id
    # the checkpoint it resumed from (written before the stop) and the later ones are all retired now
    checkpoints = _checkpoints(store, adaptation_id)
    assert len(checkpoints) == 3 and set(checkpoints.values()) == {"retired"}


@pytest.mark.parametrize(
    ("checkpoint_every", "updates_before_crash", "checkpointed_updates"),
    [(1, 1, 1), (2, 3, 2)],
    ids=["crash-again-right-after-resuming", "update-after-the-checkpoint"],
)
def test_a_second_crash_before_the_next_checkpoint_resumes_with_the_right_budget(
    store: LibraryStore, library: dict[str, int], hub_factory, checkpoint_every: int,
    updates_before_crash: int, checkpointed_updates: int,
) -> None:
    """The checkpoint's step and update counts survive the progress writes that follow it.

    A resumed adaptation writes its progress as it starts, and every PPO update writes progress; neither
    may lose which steps the checkpoint had done, or a second crash would resume with the wrong budget.
    """
    plant_id = new_plant_id()
    budget = 5 * ROLLOUT
    first_hub = hub_factory(finetune_steps=budget, checkpoint_every=checkpoint_every)
    controller = first_hub.get(plant_id)
    loop = PlantLoop(controller, seed=7)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("crash-twice", LEAK_1.to_dict())
    loop.run(101 + updates_before_crash * ROLLOUT + 50)
    assert controller.snapshot()["finetune"]["updates"] == updates_before_crash
    first_hub.close()

    second_hub = hub_factory(finetune_steps=budget, checkpoint_every=checkpoint_every)
    resumed = second_hub.get(plant_id, create=False)
    assert resumed.snapshot()["finetune"]["steps"] == checkpointed_updates * ROLLOUT
    loop.controller = resumed
    loop.run(ROLLOUT // 2)  # no update, so no new checkpoint, before the second crash
    second_hub.close()
    progress = store.get_adaptation(adaptation_id).progress
    assert progress["checkpoint_steps"] == checkpointed_updates * ROLLOUT
    assert progress["checkpoint_updates"] == checkpointed_updates

    third_hub = hub_factory(finetune_steps=budget, checkpoint_every=checkpoint_every)
    again = third_hub.get(plant_id, create=False)
    finetune = again.snapshot()["finetune"]
    assert again.mode is Mode.ADAPTING and again.adaptation_id == adaptation_id
    assert finetune["steps"] == checkpointed_updates * ROLLOUT
    assert finetune["updates"] == checkpointed_updates
    loop.controller = again
    remaining = budget - checkpointed_updates * ROLLOUT
    loop.run(remaining - 1)
    assert again.mode is Mode.ADAPTING  # one step of the budget is left
    loop.run(20)
    assert again.mode is Mode.NOMINAL
    assert third_hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed" and record.progress["steps"] == budget
    assert record.progress["updates"] == budget // ROLLOUT


def test_nominal_flies_the_deterministic_action_and_buffering_samples(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    """Nominal answers are the policy's mode (SB3's deterministic predict); buffered actions are sampled."""
    hub = hub_factory(buffer_steps=400)
    controller = hub.get(new_plant_id())
    policy = store.load_policy(library["nominal"])
    rng = np.random.default_rng(3)
    levels = rng.uniform(0.05, 0.95, size=(200, 6))
    seq = 0
    nominal = []
    for row in levels:
        nominal.append(controller.step(StepRequest(seq, 0, tuple(row), 0.0)).valves)
        seq += 1
    expected, _ = policy.predict(levels, deterministic=True)
    assert nominal == expected.astype(int).tolist()

    controller.fault_event("sampling", LEAK_1.to_dict())
    assert controller.mode is Mode.BUFFERING
    buffered = []
    for row in levels:
        reply = controller.step(StepRequest(seq, 0, tuple(row), 0.0))
        assert reply.mode is Mode.BUFFERING
        buffered.append(reply.valves)
        seq += 1
    assert buffered != nominal  # drawn from each valve's Bernoulli, not its mode
    # the buffer holds the sampled transitions only (not the one the last nominal command began; the last
    # buffering command is still pending), with the log-probabilities of the actions taken
    adaptation = controller._adaptation
    assert adaptation is not None and adaptation.buffer_fill == len(levels) - 1
    with torch.no_grad():
        obs = torch.as_tensor(levels[:-1])
        taken = torch.as_tensor(np.asarray(buffered[:-1], dtype=np.float32))
        expected_log_probs = policy.policy.get_distribution(obs).log_prob(taken).numpy()
    np.testing.assert_allclose(adaptation.buffer().log_probs, expected_log_probs, rtol=1e-5, atol=1e-6)


def test_an_adaptation_interrupted_before_its_first_checkpoint_restarts_from_buffering(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    plant_id = new_plant_id()
    first_hub = hub_factory()
    controller = first_hub.get(plant_id)
    loop = PlantLoop(controller, seed=6)
    adaptation_id = controller.fault_event("early", LEAK_1.to_dict())
    loop.run(50)
    first_hub.close()

    hub = hub_factory()
    resumed = hub.get(plant_id, create=False)
    assert resumed.mode is Mode.BUFFERING and resumed.adaptation_id == adaptation_id
    assert resumed.snapshot()["buffer_fill"] == 0
    assert hub.flush(timeout=30)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "buffering" and record.progress["restarts"] == 1


def test_without_any_policy_a_plant_answers_closed_valves_and_an_adaptation_fails_clearly(
    store: LibraryStore, hub_factory
) -> None:
    for record in store.list_policies(status="active"):
        store.retire_policy(record.id)
    hub = hub_factory()
    assert hub.nominal_policy_id is None
    plant_id = new_plant_id()
    controller = hub.get(plant_id)
    reply = controller.step(StepRequest(seq=0, episode=0, levels=(0.9,) * 6, supplied=0.0))
    assert reply.valves == [0] * 6 and reply.policy_id is None
    adaptation_id = controller.fault_event("nothing-to-adapt", LEAK_1.to_dict())
    assert controller.mode is Mode.NOMINAL and controller.adaptation_id is None
    assert hub.flush(timeout=30)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "failed" and "nominal policy" in record.error


def test_parse_of_a_bad_diagnosis_is_refused_before_anything_starts(
    library: dict[str, int], hub_factory
) -> None:
    controller = hub_factory().get(new_plant_id())
    with pytest.raises(ValueError):
        controller.fault_event("bad", {"kind": "leak", "tanks": [9], "magnitude": 0.005})
    assert controller.mode is Mode.NOMINAL and controller.adaptation_id is None
    assert parse_fault(LEAK_1.to_dict()) == LEAK_1


# ------------------------------------------------------------------------------ database outage
@pytest.fixture
def outage_database() -> Iterator[tuple[str, Callable[[bool], None]]]:
    """A PostgreSQL database at head, and a switch that makes it refuse (or accept) connections."""
    admin_url = os.environ.get("FTC_TEST_POSTGRES_URL", DEFAULT_ADMIN_URL)
    conninfo = make_url(admin_url).set(drivername="postgresql").render_as_string(hide_password=False)
    try:
        admin = psycopg.connect(conninfo, autocommit=True, connect_timeout=5)
    except psycopg.OperationalError as exc:
        if os.environ.get("FTC_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"PostgreSQL unreachable: {exc}")
        pytest.skip(f"PostgreSQL unreachable: {exc}")
    name = f"ftc_outage_{uuid.uuid4().hex[:12]}"
    admin.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
    url = make_url(admin_url).set(database=name).render_as_string(hide_password=False)

    def reachable(up: bool) -> None:
        admin.execute(
            sql.SQL("ALTER DATABASE {} WITH ALLOW_CONNECTIONS {}").format(
                sql.Identifier(name), sql.SQL("true" if up else "false")
            )
        )
        if not up:
            admin.execute(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,)
            )

    try:
        upgrade(url)
        yield url, reachable
    finally:
        reachable(True)
        admin.execute(sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name)))
        admin.close()


@pytest.mark.postgres
def test_control_goes_on_while_the_database_is_away_and_every_write_lands_after(
    outage_database, tmp_path
) -> None:
    url, reachable = outage_database
    store = LibraryStore.open(url)
    nominal = store.add_policy(library_model(0), name="nominal", fault="nominal").id
    hub = ControllerHub(store, controller_settings(tmp_path, finetune_steps=ROLLOUT))
    hub.write_wait_s = 0.5
    try:
        plant_id = new_plant_id()
        controller = hub.get(plant_id)
        loop = PlantLoop(controller, seed=7)
        loop.run(10)
        assert hub.flush(timeout=30) and hub.database_ok()

        reachable(False)
        loop.inject(LEAK_1)
        provisional = controller.fault_event("during-outage", LEAK_1.to_dict())
        assert provisional < 0  # the database could not give an id yet
        assert controller.fault_event("during-outage", LEAK_1.to_dict()) == provisional
        loop.run(101 + ROLLOUT + 10)  # buffer, rank (from memory), fine-tune, consolidate: all offline
        assert modes(loop.replies) == ["nominal", "buffering", "adapting", "nominal"]
        assert loop.replies[-1].policy_id is None  # the new policy has no library id yet
        assert not hub.database_ok()
        assert hub.pending_writes() >= 2

        reachable(True)
        assert hub.flush(timeout=60)
        assert hub.database_ok() and hub.pending_writes() == 0
        event = store.get_fault_event(plant_id, "during-outage")
        assert event is not None and event.adaptation_id == controller.fault_event("during-outage", None)
        record = store.get_adaptation(event.adaptation_id)
        assert record.status == "completed" and record.chosen_policy_id == nominal
        assert [entry["policy_id"] for entry in record.scores] == [nominal]
        result = store.get_policy(record.resulting_policy_id)
        assert result.parent_id == nominal and result.fault_key == LEAK_1.key
        assert store.get_active_policy(plant_id) == result.id == controller.active_policy_id
        loop.run(5)
        assert loop.replies[-1].policy_id == result.id
    finally:
        hub.close()
        store.close()


# ------------------------------------------------------------------------------ threaded mode
def test_threaded_controller_adapts_in_the_background(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory(lockstep=False, finetune_steps=2 * ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=8)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("threaded", LEAK_1.to_dict())
    for _ in range(200):
        loop.run(50)
        controller.wait_idle(timeout=60)
        if controller.mode is Mode.NOMINAL:
            break
    assert controller.mode is Mode.NOMINAL
    loop.run(5)
    sequence = modes(loop.replies)
    assert sequence[0] == "buffering" and sequence[-1] == "nominal" and "adapting" in sequence
    assert hub.flush(timeout=60)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "completed" and record.progress["updates"] == 2
    assert store.get_policy(record.resulting_policy_id).parent_id == record.chosen_policy_id


def _adapting_threaded(hub: ControllerHub, event_id: str, seed: int) -> tuple[Any, PlantLoop]:
    """A plant of a threaded hub brought to ADAPTING on a leak (its tuner is in the learner process)."""
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=seed)
    loop.inject(LEAK_1)
    controller.fault_event(event_id, LEAK_1.to_dict())
    _run_until_adapting(controller, loop)
    return controller, loop


def _run_until_adapting(controller, loop) -> None:  # noqa: ANN001
    """Fly the plant until its adaptation is fine-tuning (buffering and ranking done)."""
    for _ in range(200):
        loop.run(20)
        if controller.mode is Mode.ADAPTING:
            break
        controller.wait_idle(timeout=60)
    assert controller.mode is Mode.ADAPTING


def test_closing_the_hub_stops_its_learner_process(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory(lockstep=False, finetune_steps=10 * ROLLOUT)
    controller, loop = _adapting_threaded(hub, "shutdown", seed=4)
    tuner = controller._adaptation.tuner
    pid = tuner.learner_pid
    assert pid is not None and pid == hub.learner_process().pid and pid != os.getpid()
    loop.run(ROLLOUT)  # completes a rollout: the learner process starts an update
    hub.close()
    assert _gone(pid)


def test_a_fault_event_starts_the_learner_process_before_the_buffer_is_full(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    """Its start-up (seconds: a fresh interpreter importing torch) overlaps buffering, not fine-tuning."""
    hub = hub_factory(lockstep=False, finetune_steps=10 * ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=6)
    loop.run(3)
    assert hub._learner is None  # nothing learns in nominal flight: no learner process yet
    loop.inject(LEAK_1)
    controller.fault_event("warm-learner", LEAK_1.to_dict())
    assert controller.mode is Mode.BUFFERING
    learner = hub._learner
    assert learner is not None and learner.alive and learner.pid != os.getpid()
    _run_until_adapting(controller, loop)
    assert controller._adaptation.tuner.learner_pid == learner.pid  # the one the tuner then uses
    hub.close()


def test_a_learner_process_crash_fails_the_adaptation_and_the_plant_keeps_its_active_policy(
    store: LibraryStore, library: dict[str, int], hub_factory
) -> None:
    hub = hub_factory(lockstep=False, finetune_steps=10 * ROLLOUT)
    controller, loop = _adapting_threaded(hub, "crash", seed=12)
    adaptation_id = controller.adaptation_id
    pid = controller._adaptation.tuner.learner_pid
    os.kill(pid, signal.SIGKILL)
    assert _until(lambda: controller._adaptation.tuner.error is not None)
    after = loop.run(10)  # the next step sees the failure: the active policy flies the plant again
    assert controller.mode is Mode.NOMINAL and controller.adaptation_id is None
    assert all(r.mode is Mode.NOMINAL and r.policy_id == library["nominal"] for r in after[1:])
    assert hub.flush(timeout=30)
    record = store.get_adaptation(adaptation_id)
    assert record.status == "failed" and "learner process" in record.error and "exited" in record.error
    # the next fault event gets a new learner process
    controller.fault_event("after-the-crash", LEAK_1.to_dict())
    _run_until_adapting(controller, loop)
    assert controller._adaptation.tuner.learner_pid not in (None, pid)


# ------------------------------------------------------------------------------ learning happens
@pytest.mark.slow
def test_the_adapted_policy_beats_the_extant_one_on_the_faulty_plant(tmp_path) -> None:
    """Fine-tuning online on a leaking plant improves on the nominal policy there (same seeds).

    A library of its own (only the extant nominal policy, trained briefly), so the adaptation fine-tunes
    the extant policy: what is measured is that online learning happened, not what the scorer picked.
    """
    from service.rl.training import evaluate, train_policy

    url = f"sqlite:///{tmp_path / 'learning.db'}"
    upgrade(url)
    store = LibraryStore.open(url)
    extant, _summary = train_policy(None, steps=20_000, seed=0, evaluate_episodes=1)
    nominal = store.add_policy(extant, name="nominal-trained", fault="nominal", seed=0).id
    leak = CATALOGUE[12]
    budget = 30 * ROLLOUT
    settings = controller_settings(tmp_path, buffer_steps=500, finetune_steps=budget, checkpoint_every=10)
    hub = ControllerHub(store, settings)
    try:
        controller = hub.get(new_plant_id())
        loop = PlantLoop(controller, seed=9)
        loop.run(50)
        loop.inject(leak)
        adaptation_id = controller.fault_event("leak", leak.to_dict())
        loop.run(501 + budget + 10)
        assert controller.mode is Mode.NOMINAL
        assert hub.flush(timeout=60)
        record = store.get_adaptation(adaptation_id)
        assert record.chosen_policy_id == nominal
        adapted = store.load_policy(record.resulting_policy_id)
    finally:
        hub.close()
        store.close()

    before = evaluate(extant, fault=leak, episodes=10, seed=2024)
    after = evaluate(adapted, fault=leak, episodes=10, seed=2024)
    assert after["mean_return"] > before["mean_return"], (before["mean_return"], after["mean_return"])


@pytest.fixture
def held_scorer() -> Iterator[threading.Event]:
    """The seed-return scorer behind a gate the test opens: a ranking that takes as long as the test likes."""
    gate = threading.Event()

    class HeldSeedReturn(SeedReturnScorer):
        name = "held-seed-return"

        def score(self, candidates, buffer):  # type: ignore[no-untyped-def]
            assert gate.wait(60), "the test never opened the gate"
            return super().score(candidates, buffer)

    register_scorer(HeldSeedReturn)
    try:
        yield gate
    finally:
        gate.set()
        SCORERS.pop(HeldSeedReturn.name, None)


def test_the_extant_policy_keeps_answering_while_the_ranking_runs(
    store: LibraryStore, library: dict[str, int], hub_factory, held_scorer: threading.Event
) -> None:
    hub = hub_factory(lockstep=False, scorer="held-seed-return", finetune_steps=ROLLOUT)
    controller = hub.get(new_plant_id())
    loop = PlantLoop(controller, seed=10)
    loop.inject(LEAK_1)
    adaptation_id = controller.fault_event("slow-ranking", LEAK_1.to_dict())
    loop.run(101)
    # identification comes first (a worker thread, a fraction of a second), then the held ranking
    assert _until(lambda: controller.mode is Mode.RANKING, timeout=30), controller.mode
    during = loop.run(30)  # the ranking is held: every step is still answered, by the extant policy
    assert all(r.mode is Mode.RANKING and r.policy_id == library["nominal"] for r in during)
    held_scorer.set()
    assert controller.wait_idle(timeout=60)
    assert controller.mode is Mode.ADAPTING
    assert hub.flush(timeout=30)
    record = store.get_adaptation(adaptation_id)
    assert record.scorer == "held-seed-return" and len(record.scores) == 3

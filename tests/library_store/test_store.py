"""LibraryStore on SQLite and PostgreSQL: policies, lineage, plants, fault events, adaptations."""

from __future__ import annotations

import io

import numpy as np
import pytest
from sqlalchemy import event
from stable_baselines3 import PPO

from library_store import (
    AdaptationNotFoundError,
    LibraryStore,
    PolicyNotFoundError,
)
from library_store.fault_keys import canonical_fault
from library_store.serialization import sha256_hex
from tests.library_store.policies import LEAK_TANK1, PUMP_TANK2, actions, fuel_tanks_ppo, probe_levels


def test_added_policy_records_its_provenance(store: LibraryStore) -> None:
    model = fuel_tanks_ppo(seed=1)
    record = store.add_policy(
        model, name="provenance", fault=LEAK_TANK1, training={"mean_return": -12.5, "steps": 1000}, seed=1
    )
    assert record.version == 1
    assert record.fault_key == canonical_fault(LEAK_TANK1).key
    assert record.fault == canonical_fault(LEAK_TANK1).spec
    assert record.algorithm == "PPO"
    assert record.observation_space == str(model.observation_space)
    assert record.action_space == str(model.action_space)
    assert record.hyperparameters["n_steps"] == model.n_steps
    assert record.mean_return == -12.5
    assert record.seed == 1
    assert record.status == "active"
    import stable_baselines3
    import torch

    assert record.sb3_version == stable_baselines3.__version__
    assert record.torch_version == torch.__version__
    content = store.load_artifact(record.id)
    assert record.sha256 == sha256_hex(content)
    assert record.size == len(content)
    assert store.get_policy(record.id) == record


def test_versions_count_per_name_and_are_never_reused(store: LibraryStore) -> None:
    model = fuel_tanks_ppo()
    first = store.add_policy(model, name="versions")
    second = store.add_policy(model, name="versions")
    other = store.add_policy(model, name="versions-other")
    store.retire_policy(second.id)
    third = store.add_policy(model, name="versions")
    assert [first.version, second.version, third.version] == [1, 2, 3]
    assert other.version == 1
    assert len({first.id, second.id, third.id, other.id}) == 4


def test_loaded_policy_acts_like_the_stored_one(store: LibraryStore) -> None:
    model = fuel_tanks_ppo(seed=7)
    record = store.add_policy(model, name="roundtrip")
    loaded = store.load_policy(record.id)
    assert isinstance(loaded, PPO)
    levels = probe_levels()
    np.testing.assert_array_equal(actions(loaded, levels), actions(model, levels))


def test_exported_artifact_opens_with_plain_sb3(store: LibraryStore, tmp_path) -> None:
    model = fuel_tanks_ppo(seed=3)
    record = store.add_policy(model, name="exported")
    path = tmp_path / "policy.zip"
    path.write_bytes(store.load_artifact(record.id))
    reopened = PPO.load(path, device="cpu")
    levels = probe_levels(seed=3)
    np.testing.assert_array_equal(actions(reopened, levels), actions(model, levels))


def test_adding_zip_bytes_is_the_same_as_adding_the_model(store: LibraryStore) -> None:
    model = fuel_tanks_ppo(seed=4)
    buffer = io.BytesIO()
    model.save(buffer)
    record = store.add_policy(buffer.getvalue(), name="from-bytes", fault=PUMP_TANK2)
    assert record.sha256 == sha256_hex(buffer.getvalue())
    levels = probe_levels(seed=4)
    np.testing.assert_array_equal(actions(store.load_policy(record.id), levels), actions(model, levels))


def test_listing_filters_and_never_reads_artifacts(store: LibraryStore) -> None:
    model = fuel_tanks_ppo()
    leak = store.add_policy(model, name="list-leak", fault=LEAK_TANK1)
    pump = store.add_policy(model, name="list-pump", fault=PUMP_TANK2)
    child = store.add_policy(model, name="list-child", fault=LEAK_TANK1, parent_id=leak.id)
    store.retire_policy(pump.id)

    statements: list[str] = []

    def capture(_conn, _cursor, statement, *_args) -> None:  # noqa: ANN001
        statements.append(statement)

    event.listen(store.engine, "before_cursor_execute", capture)
    try:
        by_fault = store.list_policies(fault_key=leak.fault_key)
        retired = store.list_policies(status="retired")
        children = store.list_policies(parent_id=leak.id)
        everything = store.list_policies()
    finally:
        event.remove(store.engine, "before_cursor_execute", capture)

    assert {leak.id, child.id} <= {p.id for p in by_fault}
    assert pump.id not in {p.id for p in by_fault}
    assert all(p.fault_key == leak.fault_key for p in by_fault)
    assert pump.id in {p.id for p in retired} and all(p.status == "retired" for p in retired)
    assert [p.id for p in children] == [child.id]
    assert {leak.id, pump.id, child.id} <= {p.id for p in everything}
    assert statements and not any("policy_artifacts" in s for s in statements)
    if leak.category is not None:
        in_category = store.list_policies(category=leak.category)
        assert leak.id in {p.id for p in in_category}
        assert all(p.category == leak.category for p in in_category)


def test_find_policy_for_fault_returns_the_newest_active_one(store: LibraryStore) -> None:
    model = fuel_tanks_ppo()
    older = store.add_policy(model, name="find-older", fault=PUMP_TANK2)
    newer = store.add_policy(model, name="find-newer", fault=PUMP_TANK2)
    key = canonical_fault(PUMP_TANK2).key
    assert store.find_policy_for_fault(key).id == newer.id
    store.retire_policy(newer.id)
    assert store.find_policy_for_fault(key).id == older.id
    assert store.find_policy_for_fault("no such fault") is None


def test_lineage_survives_retiring_a_parent(store: LibraryStore) -> None:
    model = fuel_tanks_ppo()
    root = store.add_policy(model, name="lineage-root")
    parent = store.add_policy(model, name="lineage-parent", parent_id=root.id)
    child = store.add_policy(model, name="lineage-child", parent_id=parent.id)
    retired = store.retire_policy(parent.id)
    assert retired.status == "retired"
    assert store.get_policy(child.id).parent_id == parent.id
    assert [p.id for p in store.lineage(child.id)] == [root.id, parent.id, child.id]
    assert store.load_policy(parent.id) is not None  # retired policies stay loadable for lineage
    assert parent.id not in {p.id for p in store.list_policies(status="active")}


def test_unknown_ids_raise_not_found(store: LibraryStore) -> None:
    with pytest.raises(PolicyNotFoundError, match="policy 999999"):
        store.get_policy(999_999)
    with pytest.raises(PolicyNotFoundError):
        store.load_policy(999_999)
    with pytest.raises(PolicyNotFoundError):
        store.retire_policy(999_999)
    with pytest.raises(PolicyNotFoundError):
        store.add_policy(fuel_tanks_ppo(), name="orphan", parent_id=999_999)
    assert store.list_policies(name="orphan") == []


def test_active_policy_per_plant(store: LibraryStore) -> None:
    model = fuel_tanks_ppo()
    first = store.add_policy(model, name="active-first")
    second = store.add_policy(model, name="active-second")
    assert store.get_active_policy("plant-a") is None
    store.set_active_policy("plant-a", first.id)
    store.set_active_policy("plant-b", first.id)
    store.set_active_policy("plant-a", second.id)
    assert store.get_active_policy("plant-a") == second.id
    assert store.get_active_policy("plant-b") == first.id
    plants = {plant.plant_id: plant.active_policy_id for plant in store.list_plants()}
    assert plants["plant-a"] == second.id and plants["plant-b"] == first.id
    with pytest.raises(PolicyNotFoundError):
        store.set_active_policy("plant-a", 999_999)
    assert store.get_active_policy("plant-a") == second.id


def test_fault_events_are_recorded_once(store: LibraryStore) -> None:
    diagnosis = {"kind": "leak", "tanks": [1], "magnitude": 0.05}
    event_record, created = store.record_fault_event("plant-ev", "event-1", diagnosis)
    assert created and event_record.adaptation_id is None and event_record.diagnosis == diagnosis
    adaptation = store.create_adaptation("plant-ev", fault_event_id=event_record.id, scorer="seed-return")
    again, created_again = store.record_fault_event("plant-ev", "event-1", {"kind": "pump"})
    assert not created_again
    assert again.id == event_record.id and again.diagnosis == diagnosis
    assert again.adaptation_id == adaptation.id
    other_plant, created_other = store.record_fault_event("plant-other", "event-1", None)
    assert created_other and other_plant.id != event_record.id


def test_adaptation_lifecycle(store: LibraryStore) -> None:
    candidate = store.add_policy(fuel_tanks_ppo(), name="adapt-candidate")
    adaptation = store.create_adaptation("plant-ad", scorer="seed-critic")
    assert adaptation.status == "buffering" and adaptation.finished_at is None
    scores = [{"policy_id": candidate.id, "name": candidate.name, "score": 0.75}]
    ranked = store.update_adaptation(
        adaptation.id, status="ranking", buffer_summary={"steps": 500}, scores=scores
    )
    assert ranked.scores == scores and ranked.buffer_summary == {"steps": 500}
    adapting = store.update_adaptation(
        adaptation.id, status="adapting", chosen_policy_id=candidate.id, progress={"steps": 2048}
    )
    assert adapting.chosen_policy_id == candidate.id and adapting.finished_at is None
    failed = store.update_adaptation(adaptation.id, status="failed", error="learner crashed")
    assert failed.finished_at is not None and failed.error == "learner crashed"
    assert adaptation.id in {a.id for a in store.list_adaptations(plant_id="plant-ad", status="failed")}
    with pytest.raises(ValueError, match="status"):
        store.update_adaptation(adaptation.id, status="exploded")
    with pytest.raises(TypeError, match="colour"):
        store.update_adaptation(adaptation.id, colour="red")
    with pytest.raises(AdaptationNotFoundError):
        store.update_adaptation(999_999, status="completed")


def test_interrupted_adaptations_are_closed_on_restart(store: LibraryStore) -> None:
    running = store.create_adaptation("plant-restart", status="adapting")
    done = store.create_adaptation("plant-restart", status="completed")
    assert store.interrupt_unfinished_adaptations("plant-restart") == [running.id]
    assert store.get_adaptation(running.id).status == "interrupted"
    assert store.get_adaptation(done.id).status == "completed"


def test_consolidate_stores_policy_outcome_and_active_policy_together(store: LibraryStore) -> None:
    chosen = store.add_policy(fuel_tanks_ppo(), name="cons-chosen", fault=LEAK_TANK1)
    store.set_active_policy("plant-cons", chosen.id)
    adaptation = store.create_adaptation("plant-cons", status="adapting", chosen_policy_id=chosen.id)
    tuned = fuel_tanks_ppo(seed=9)
    result = store.consolidate(
        adaptation.id,
        tuned,
        name="cons-tuned",
        fault=LEAK_TANK1,
        parent_id=chosen.id,
        plant_id="plant-cons",
        training={"mean_return": -3.0},
    )
    assert result.parent_id == chosen.id and result.fault_key == chosen.fault_key
    finished = store.get_adaptation(adaptation.id)
    assert finished.status == "completed" and finished.resulting_policy_id == result.id
    assert finished.finished_at is not None
    assert store.get_active_policy("plant-cons") == result.id


def test_failed_consolidation_writes_nothing(store: LibraryStore) -> None:
    chosen = store.add_policy(fuel_tanks_ppo(), name="cons-fail-chosen")
    store.set_active_policy("plant-cons-fail", chosen.id)
    with pytest.raises(AdaptationNotFoundError):
        store.consolidate(
            999_999,
            fuel_tanks_ppo(),
            name="cons-fail",
            fault=None,
            parent_id=chosen.id,
            plant_id="plant-cons-fail",
        )
    assert store.list_policies(name="cons-fail") == []
    assert store.get_active_policy("plant-cons-fail") == chosen.id
    # the version the failed transaction took was rolled back with it, so the name starts at 1
    assert store.add_policy(fuel_tanks_ppo(), name="cons-fail").version == 1

"""Migrations: empty -> head -> base -> head on both databases; models and migrations agree."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from library_store import LibraryStore, SchemaNotAtHeadError
from library_store.database import make_engine
from library_store.migrate import current, downgrade, head_revision, upgrade
from library_store.models import Base

TABLES = {"faults", "policies", "policy_artifacts", "policy_names", "plants", "fault_events", "adaptations"}


def _tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def _differences(url: str) -> list:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            return compare_metadata(context, Base.metadata)
    finally:
        engine.dispose()


def test_up_down_up_and_the_store_refuses_other_revisions(database_url: str) -> None:
    assert current(database_url) is None
    with pytest.raises(SchemaNotAtHeadError, match="ftc db upgrade"):
        LibraryStore.open(database_url)

    upgrade(database_url)
    assert current(database_url) == head_revision()
    assert _tables(database_url) == TABLES
    LibraryStore.open(database_url).close()

    downgrade(database_url, "base")
    assert current(database_url) is None
    assert _tables(database_url) == set()
    with pytest.raises(SchemaNotAtHeadError, match="ftc db upgrade"):
        LibraryStore.open(database_url)

    upgrade(database_url)
    upgrade(database_url)  # a second upgrade is a no-op
    assert current(database_url) == head_revision()
    assert _tables(database_url) == TABLES


def test_models_and_migrations_agree(database_url: str) -> None:
    upgrade(database_url)
    assert _differences(database_url) == []


def _adaptation_columns(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return {column["name"] for column in inspect(engine).get_columns("adaptations")}
    finally:
        engine.dispose()


def test_the_identification_column_comes_and_goes_with_its_revision_and_keeps_the_rows(
    database_url: str,
) -> None:
    upgrade(database_url)
    store = LibraryStore.open(database_url)
    try:
        created = store.create_adaptation("plant-migrated", status="identifying")
        identification = {
            "fault": {"components": [{"kind": "leak", "tanks": [2], "magnitude": 0.004}]},
            "explained": True, "diagnosis_agrees": False, "unidentified": ["pump[3]"], "wall_s": 0.2,
        }
        stored = store.update_adaptation(created.id, identification=identification)
        assert stored.identification == identification
        assert store.get_adaptation(created.id).identification == identification
    finally:
        store.close()

    downgrade(database_url, "0001")
    assert current(database_url) == "0001"
    assert "identification" not in _adaptation_columns(database_url)
    upgrade(database_url)
    assert "identification" in _adaptation_columns(database_url)
    store = LibraryStore.open(database_url)
    try:
        kept = store.get_adaptation(created.id)  # the row survived the round trip, without its record
        assert kept.plant_id == "plant-migrated" and kept.status == "identifying"
        assert kept.identification is None
    finally:
        store.close()

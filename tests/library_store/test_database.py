"""The embedded default: SQLite in the data directory, created when missing, in WAL mode."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import text

from library_store import DatabaseUnavailableError, LibraryStore
from library_store.database import SQLITE_BUSY_TIMEOUT_MS, make_engine
from library_store.migrate import upgrade


def test_default_database_lives_in_the_data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data_dir = tmp_path / "nested" / "data"
    monkeypatch.setenv("FTC_DATA_DIR", str(data_dir))
    monkeypatch.delenv("FTC_DATABASE_URL", raising=False)
    upgrade()
    assert (data_dir / "library.db").is_file()
    with LibraryStore.open() as store:
        assert store.ping()
        assert str(data_dir / "library.db") in store.url


def test_sqlite_connections_use_wal_and_a_busy_timeout(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'wal.db'}")
    try:
        with engine.connect() as connection:
            assert connection.execute(text("PRAGMA journal_mode")).scalar_one() == "wal"
            assert connection.execute(text("PRAGMA busy_timeout")).scalar_one() == SQLITE_BUSY_TIMEOUT_MS
            assert connection.execute(text("PRAGMA foreign_keys")).scalar_one() == 1
    finally:
        engine.dispose()


def test_an_unreachable_database_is_one_clear_error() -> None:
    with pytest.raises(DatabaseUnavailableError, match="cannot reach the policy library database"):
        LibraryStore.open("postgresql+psycopg://postgres@127.0.0.1:1/nowhere")

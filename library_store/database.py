"""Engine creation: the one place that knows how to connect to the library's database.

SQLite (the embedded default) gets WAL journaling, a busy timeout and foreign keys on every connection, and
its directory is created when missing; PostgreSQL URLs are used as given (psycopg 3).
"""

from __future__ import annotations

import logging
import os
import sqlite3
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url

logger = logging.getLogger(__name__)

SQLITE_BUSY_TIMEOUT_MS = 30_000
#: Where the embedded database lives when nothing else is said (the service's ``data_dir`` default).
DEFAULT_DATA_DIR = Path(".ftc")
#: The embedded database's file inside a data directory.
LIBRARY_FILE = "library.db"


def resolve_url(database_url: str | None, data_dir: Path) -> str:
    """The database in use: ``database_url`` when given, else SQLite at ``<data_dir>/library.db``.

    The one rule: the service's settings call it with their values, :func:`default_url` with the
    environment's, so the library store never imports the service to learn where its database is.
    """
    if database_url:
        return database_url
    return f"sqlite:///{(Path(data_dir) / LIBRARY_FILE).resolve()}"


def default_url() -> str:
    """The URL the environment selects: ``FTC_DATABASE_URL``, or SQLite inside ``FTC_DATA_DIR``."""
    data_dir = Path(os.environ.get("FTC_DATA_DIR", DEFAULT_DATA_DIR))
    return resolve_url(os.environ.get("FTC_DATABASE_URL"), data_dir)


def _prepare_sqlite_connection(dbapi_connection: sqlite3.Connection, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA foreign_keys=ON")
    finally:
        cursor.close()


def make_engine(url: str | None = None, **kwargs: Any) -> Engine:
    """An engine for ``url`` (default: the settings' URL), with the SQLite pragmas the store relies on.

    :param url: SQLAlchemy URL; ``None`` reads the settings.
    :param kwargs: passed to :func:`sqlalchemy.create_engine`.
    """
    url = url or default_url()
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        database = parsed.database
        if database and database != ":memory:" and not database.startswith("file:"):
            Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        kwargs.setdefault("connect_args", {}).setdefault("timeout", SQLITE_BUSY_TIMEOUT_MS / 1000)
        engine = create_engine(url, **kwargs)
        event.listen(engine, "connect", _prepare_sqlite_connection)
        return engine
    kwargs.setdefault("pool_pre_ping", True)
    return create_engine(url, **kwargs)


def is_sqlite(engine: Engine) -> bool:
    """Whether ``engine`` talks to SQLite."""
    return engine.dialect.name == "sqlite"


def redacted(url: str) -> str:
    """``url`` with any password hidden, for messages and logs."""
    return make_url(url).render_as_string(hide_password=True)

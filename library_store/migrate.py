"""Schema migrations, driven from code: what ``ftc db upgrade`` / ``current`` / ``downgrade`` call.

The Alembic configuration is built programmatically (no alembic.ini), with the scripts in the installed
``migrations`` package, so the commands work from any directory and from an installed wheel.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine

import migrations
from library_store.database import default_url, make_engine


def script_location() -> Path:
    """Directory of the Alembic environment (the ``migrations`` package).

    Read from ``__path__`` rather than ``__file__`` so that it also works while an editable install
    still maps ``migrations`` as a namespace package.
    """
    return Path(next(iter(migrations.__path__))).resolve()


def alembic_config(url: str | None = None, connection: Connection | None = None) -> Config:
    """An Alembic :class:`Config` for ``url`` (default: the settings' URL).

    The URL travels in ``config.attributes`` rather than the ini options, so that ``%`` in a password
    needs no escaping.
    """
    config = Config()
    config.set_main_option("script_location", str(script_location()))
    config.attributes["url"] = url or default_url()
    if connection is not None:
        config.attributes["connection"] = connection
    return config


def head_revision() -> str:
    """The newest revision the code knows."""
    head = ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()
    assert head is not None, "the migrations package has no revisions"
    return head


def current_revision(engine: Engine) -> str | None:
    """The revision a database is at (``None`` for an empty database)."""
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def _run(url: str | None, action: str, revision: str) -> None:
    url = url or default_url()
    engine = make_engine(url)
    try:
        with engine.begin() as connection:
            config = alembic_config(url, connection)
            getattr(command, action)(config, revision)
    finally:
        engine.dispose()


def upgrade(url: str | None = None, revision: str = "head") -> None:
    """Bring the database at ``url`` to ``revision`` (default head); a no-op when it is there already."""
    _run(url, "upgrade", revision)


def downgrade(url: str | None = None, revision: str = "-1") -> None:
    """Step the database at ``url`` down to ``revision`` (``"base"`` removes every table)."""
    _run(url, "downgrade", revision)


def current(url: str | None = None) -> str | None:
    """The revision the database at ``url`` is at, ``None`` when it has no schema."""
    engine = make_engine(url)
    try:
        return current_revision(engine)
    finally:
        engine.dispose()

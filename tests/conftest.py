"""Shared fixtures: a fresh database per test module, on SQLite and on PostgreSQL, and a store on it.

``database_url`` is parametrised: ``sqlite`` (a new file) and ``postgresql`` (a new, uniquely named
database created through the admin URL in ``FTC_TEST_POSTGRES_URL`` and dropped afterwards); a module
whose subject is not the store may name fewer in ``DATABASE_BACKENDS`` (say ``("sqlite",)``). The
PostgreSQL case is skipped only when the server is unreachable and ``FTC_REQUIRE_POSTGRES`` is not
``"1"``; otherwise an unreachable server fails the tests. The database is shared by the tests of one
module, so tests must not assume it is empty.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from typing import TYPE_CHECKING

import psycopg
import pytest
from psycopg import sql
from sqlalchemy.engine import make_url

if TYPE_CHECKING:
    from library_store import LibraryStore

DEFAULT_ADMIN_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"


def _libpq_conninfo(sqlalchemy_url: str) -> str:
    """``postgresql+psycopg://...`` as a plain libpq URL psycopg can open."""
    return make_url(sqlalchemy_url).set(drivername="postgresql").render_as_string(hide_password=False)


def _postgres_database(admin_url: str) -> Iterator[str]:
    try:
        admin = psycopg.connect(_libpq_conninfo(admin_url), autocommit=True, connect_timeout=5)
    except psycopg.OperationalError as exc:
        message = f"PostgreSQL at {make_url(admin_url).render_as_string()} is unreachable: {exc}"
        if os.environ.get("FTC_REQUIRE_POSTGRES") == "1":
            pytest.fail(message + " (FTC_REQUIRE_POSTGRES=1)")
        pytest.skip(message)
    name = f"ftc_test_{uuid.uuid4().hex[:16]}"
    with admin:
        admin.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
        try:
            yield make_url(admin_url).set(database=name).render_as_string(hide_password=False)
        finally:
            admin.execute(sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name)))


#: the backends every test module runs on unless it sets its own ``DATABASE_BACKENDS``
DATABASE_BACKENDS = ("sqlite", "postgresql")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Parametrise ``database_url`` over the module's ``DATABASE_BACKENDS`` (both by default)."""
    if "database_url" in metafunc.fixturenames:
        backends = getattr(metafunc.module, "DATABASE_BACKENDS", DATABASE_BACKENDS)
        metafunc.parametrize("database_url", backends, indirect=True, scope="module")


@pytest.fixture(scope="module")
def database_url(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """URL of a fresh, empty database (no schema) for this test module."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path_factory.mktemp('library') / 'library.db'}"
    else:
        yield from _postgres_database(os.environ.get("FTC_TEST_POSTGRES_URL", DEFAULT_ADMIN_URL))


@pytest.fixture
def store(database_url: str) -> Iterator[LibraryStore]:
    """A :class:`library_store.LibraryStore` on ``database_url``, upgraded to head."""
    from library_store import LibraryStore
    from library_store.migrate import upgrade

    upgrade(database_url)
    library = LibraryStore.open(database_url)
    try:
        yield library
    finally:
        library.close()

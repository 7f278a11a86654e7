"""Fixtures of the API tests: a library with a nominal policy, and a real ``ftc serve`` on loopback.

One server per test module and database (``database_url`` is parametrised over SQLite and PostgreSQL by
tests/conftest.py), since starting one costs seconds; tests use their own plant ids so they do not meet.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.api.server import LiveServer, nominal_artifact, seed_library

#: Small limits so the tests can reach them; the fine-tuning budget keeps adaptations short; the paper's
#: adaptation (rank with FTC_SCORER, fine-tune the pick), which these protocol tests follow step by step
#: (the default, ``twin``, is tested in tests/control).
SERVER_ENV = {
    "FTC_ADAPTATION": "paper",
    "FTC_MAX_BODY_BYTES": "4096",
    "FTC_BUFFER_STEPS": "16",
    "FTC_FINETUNE_STEPS": "256",
    "FTC_CHECKPOINT_EVERY": "1",
}


@pytest.fixture(scope="session")
def nominal_zip() -> bytes:
    return nominal_artifact()


@pytest.fixture(scope="module")
def seeded_database(database_url: str, nominal_zip: bytes) -> tuple[str, int]:
    """(url, nominal policy id) of this module's database."""
    return database_url, seed_library(database_url, nominal_zip)


@pytest.fixture(scope="module")
def nominal_policy_id(seeded_database: tuple[str, int]) -> int:
    return seeded_database[1]


@pytest.fixture(scope="module")
def server_env() -> dict[str, str]:
    """The server's settings (a test module overrides this fixture to change them)."""
    return SERVER_ENV


@pytest.fixture(scope="module")
def server(
    seeded_database: tuple[str, int], tmp_path_factory: pytest.TempPathFactory, server_env: dict[str, str]
) -> Iterator[LiveServer]:
    """A running ``ftc serve`` on this module's database."""
    live = LiveServer(
        database_url=seeded_database[0],
        data_dir=Path(tmp_path_factory.mktemp("data")),
        env_overrides=server_env,
    )
    live.start()
    try:
        yield live
    finally:
        live.stop()


@pytest.fixture()
def client(server: LiveServer) -> Iterator[httpx.Client]:
    """An HTTP client of the server that sends the right key."""
    with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=30) as http:
        yield http

"""PostgreSQL going away: control goes on from memory, /readyz says so, and the writes made meanwhile
reach the database when it is back.

The outage is real: the test database stops accepting connections and its sessions are terminated.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import psycopg
import pytest
from psycopg import sql
from sqlalchemy.engine import make_url

from tests.api.server import LiveServer
from tests.api.test_protocol import assert_valid_reply, step_message
from tests.conftest import DEFAULT_ADMIN_URL


def set_connections(database_url: str, allowed: bool) -> None:
    """Let the test database take connections or not (and, when not, end the open ones)."""
    url = make_url(database_url)
    admin = make_url(DEFAULT_ADMIN_URL).set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(admin, autocommit=True) as connection:
        connection.execute(
            sql.SQL("ALTER DATABASE {} WITH ALLOW_CONNECTIONS {}").format(
                sql.Identifier(str(url.database)), sql.SQL("true" if allowed else "false")
            )
        )
        if not allowed:
            connection.execute(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (url.database,)
            )


@pytest.fixture()
def postgres_server(seeded_database: tuple[str, int], tmp_path: Path) -> Iterator[LiveServer]:
    url = seeded_database[0]
    if not url.startswith("postgresql"):
        pytest.skip("the outage is simulated on PostgreSQL")
    server = LiveServer(database_url=url, data_dir=tmp_path / "data")
    server.start()
    try:
        yield server
    finally:
        set_connections(url, True)
        server.stop()


def wait_for(condition: Callable[[], bool], what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{what} within {timeout} s"
        time.sleep(0.2)


@pytest.mark.slow
def test_control_goes_on_while_the_database_is_away(
    postgres_server: LiveServer, nominal_policy_id: int
) -> None:
    server = postgres_server
    with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=30) as client:
        for seq in range(5):
            assert_valid_reply(client.post("/v1/plants/steady/step", json=step_message(seq)).json(), seq)
        assert httpx.get(server.base_url + "/readyz").status_code == 200

        set_connections(server.database_url, False)
        for seq in range(5, 30):
            reply = client.post("/v1/plants/steady/step", json=step_message(seq))
            assert reply.status_code == 200, reply.text
            assert_valid_reply(reply.json(), seq)
        # A plant seen for the first time during the outage: its active policy must be written later.
        newcomer = client.post("/v1/plants/newcomer-in-outage/step", json=step_message(0))
        assert newcomer.status_code == 200 and newcomer.json()["policy_id"] == nominal_policy_id
        ready = httpx.get(server.base_url + "/readyz")
        assert ready.status_code == 503
        # Library reads need the database: a clear 503 to retry, not a crash.
        listing = client.get("/v1/policies")
        assert listing.status_code == 503 and "Retry-After" in listing.headers
        assert any("database unreachable" in reason for reason in ready.json()["reasons"])

        set_connections(server.database_url, True)
        wait_for(lambda: httpx.get(server.base_url + "/readyz").status_code == 200, "ready again")
        wait_for(
            lambda: httpx.get(server.base_url + "/readyz").json()["pending_writes"] == 0, "writes flushed"
        )

    from library_store.store import LibraryStore

    with LibraryStore.open(server.database_url) as store:
        assert store.get_active_policy("newcomer-in-outage") == nominal_policy_id

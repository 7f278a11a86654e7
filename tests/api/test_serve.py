"""``ftc serve`` start-up: it refuses a schema that is not at head, generates a private key when none is
set, and reports itself not ready while the library has no nominal policy."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import httpx

from service.api.auth import KEY_FILE_NAME
from tests.api.server import API_KEY_HEADER, LiveServer
from tests.api.test_protocol import step_message


def test_serve_refuses_a_schema_not_at_head(database_url: str, tmp_path: Path) -> None:
    server = LiveServer(database_url=database_url, data_dir=tmp_path)  # the database has no schema yet
    result = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(server.port)],
        env=server.environment(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "ftc db upgrade" in lines[0]
    assert "Traceback" not in result.stderr


def test_generated_key_and_readiness_without_a_nominal_policy(database_url: str, tmp_path: Path) -> None:
    from library_store.migrate import upgrade

    upgrade(database_url)
    server = LiveServer(database_url=database_url, data_dir=tmp_path / "data", api_key=None)
    server.start()
    try:
        key_file = tmp_path / "data" / KEY_FILE_NAME
        assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
        key = key_file.read_text().strip()
        log = server.log()
        assert str(key_file.resolve()) in log
        assert key not in log

        ready = httpx.get(server.base_url + "/readyz")
        assert ready.status_code == 503
        assert any("nominal policy" in reason for reason in ready.json()["reasons"])

        headers = {API_KEY_HEADER: key}
        assert httpx.get(server.base_url + "/v1/plants", headers={API_KEY_HEADER: "guess"}).status_code == 401
        reply = httpx.post(server.base_url + "/v1/plants/orphan/step", json=step_message(0), headers=headers)
        assert reply.status_code == 200
        # No policy to ask: the plant gets the safe command (all valves closed) and no policy id.
        assert reply.json()["valves"] == [0] * 6 and reply.json()["policy_id"] is None
    finally:
        server.stop()
    # A later start reuses the stored key.
    again = LiveServer(database_url=database_url, data_dir=tmp_path / "data", api_key=None)
    again.start()
    try:
        assert key_file.read_text().strip() == key
        assert httpx.get(again.base_url + "/v1/plants", headers={API_KEY_HEADER: key}).status_code == 200
    finally:
        again.stop()

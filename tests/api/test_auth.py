"""Every /v1 route refuses a missing or wrong API key; the generated key is private and reused.

Routes are enumerated from the app itself, so a route added later cannot escape the check.
"""

from __future__ import annotations

import logging
import re
import stat
from pathlib import Path

import httpx
import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute, iter_route_contexts
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from service.api.auth import KEY_FILE_NAME, key_matches, resolve_api_key
from service.api.main import API_PREFIX, create_app
from service.settings import Settings
from tests.api.server import API_KEY_HEADER, LiveServer

PATH_VALUES = {"plant_id": "auth-plant", "policy_id": "1", "adaptation_id": "1"}


def concrete(path: str) -> str:
    return re.sub(r"\{(\w+)(:\w+)?\}", lambda match: PATH_VALUES.get(match.group(1), "1"), path)


def v1_routes(tmp_path: Path) -> tuple[list[tuple[str, str]], list[str]]:
    """(method, path) of every /v1 HTTP route, and the path of every /v1 WebSocket route."""
    app = create_app(Settings(api_key="enumeration-only", data_dir=tmp_path))
    http: list[tuple[str, str]] = []
    websockets: list[str] = []
    for context in iter_route_contexts(app.routes):  # flattens included routers, prefixes applied
        path, route = context.path or "", context.original_route
        if not path.startswith(API_PREFIX + "/"):
            continue
        if isinstance(route, APIRoute):
            http.extend((method, concrete(path)) for method in sorted(context.methods or ()))
        elif isinstance(route, APIWebSocketRoute):
            websockets.append(concrete(path))
        else:
            pytest.fail(f"unexpected route type under /v1: {route!r}")
    return http, websockets


@pytest.mark.parametrize("presented", [None, "", "wrong-key", "test-key-not-secret-but-longer"])
def test_every_v1_route_refuses_a_missing_or_wrong_key(
    server: LiveServer, tmp_path: Path, presented: str | None
) -> None:
    http, websockets = v1_routes(tmp_path)
    assert len(http) >= 10 and websockets, "the enumeration found the routes"
    headers = {API_KEY_HEADER: presented} if presented is not None else {}
    for method, path in http:
        response = httpx.request(method, server.base_url + path, headers=headers, json={}, timeout=30)
        assert response.status_code == 401, f"{method} {path} answered {response.status_code}"
    for path in websockets:
        with pytest.raises(InvalidStatus) as refused:
            connect(server.ws_url + path, additional_headers=headers, open_timeout=10).close()
        assert refused.value.response.status_code == 403, path


def test_the_right_key_is_accepted(client: httpx.Client) -> None:
    assert client.get("/v1/plants").status_code == 200


def test_health_routes_need_no_key(server: LiveServer) -> None:
    assert httpx.get(server.base_url + "/healthz").status_code == 200
    assert httpx.get(server.base_url + "/metrics").status_code == 200


def test_generated_key_is_private_reused_and_never_logged(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    settings = Settings(api_key=None, data_dir=tmp_path / "data")
    with caplog.at_level(logging.INFO, logger="service.api.auth"):
        key = resolve_api_key(settings)
    key_file = tmp_path / "data" / KEY_FILE_NAME
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    assert len(key) >= 32
    assert str(key_file.resolve()) in caplog.text
    assert key not in caplog.text
    assert resolve_api_key(settings) == key  # a later start reuses it
    assert resolve_api_key(Settings(api_key="from-env", data_dir=tmp_path / "data")) == "from-env"


def test_a_key_file_readable_by_others_is_refused(tmp_path: Path) -> None:
    settings = Settings(api_key=None, data_dir=tmp_path)
    resolve_api_key(settings)
    (tmp_path / KEY_FILE_NAME).chmod(0o644)
    with pytest.raises(RuntimeError, match="chmod 600"):
        resolve_api_key(settings)


def test_key_comparison() -> None:
    assert key_matches("abc", "abc")
    assert not key_matches("abc", "abd")
    assert not key_matches("abc", None)
    assert not key_matches("abc", "")
    assert not key_matches("abc", "abcé")

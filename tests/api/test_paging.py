"""List routes answer a page at a time, and a controller serves at most FTC_MAX_PLANTS plants."""

from __future__ import annotations

import httpx
import pytest
import websockets.sync.client as ws_client
from websockets.exceptions import InvalidStatus

from tests.api.conftest import SERVER_ENV
from tests.api.server import LiveServer

MAX_PLANTS = 5


@pytest.fixture(scope="module")
def server_env() -> dict[str, str]:
    """A server that serves at most MAX_PLANTS plants."""
    return {**SERVER_ENV, "FTC_MAX_PLANTS": str(MAX_PLANTS)}


def _step(client: httpx.Client, plant_id: str) -> httpx.Response:
    body = {
        "seq": 0, "episode": 0, "levels": [0.9] * 6, "supplied": 0.0, "terminated": False, "truncated": False,
    }
    return client.post(f"/v1/plants/{plant_id}/step", json=body)


def test_plants_page_through_and_the_cap_refuses_a_new_plant(
    server: LiveServer, client: httpx.Client
) -> None:
    plants = [f"cap-{i}" for i in range(MAX_PLANTS)]
    for plant_id in plants:
        assert _step(client, plant_id).status_code == 200

    seen: list[str] = []
    after: str | None = None
    while True:
        params: dict[str, str | int] = {"limit": 2} | ({"after": after} if after else {})
        page = client.get("/v1/plants", params=params).json()
        assert page["total"] == MAX_PLANTS and len(page["plants"]) <= 2
        seen += [plant["plant_id"] for plant in page["plants"]]
        after = page["next_after"]
        if after is None:
            break
    assert seen == sorted(plants)
    assert client.get("/v1/plants", params={"limit": 0}).status_code == 422

    refused = _step(client, "one-too-many")
    assert refused.status_code == 409
    assert "at most 5 plants" in refused.json()["detail"] and "FTC_MAX_PLANTS" in refused.json()["detail"]
    with pytest.raises(InvalidStatus):
        url = server.ws_url + "/v1/plants/one-too-many-ws/stream"
        ws_client.connect(url, additional_headers=server.headers)
    assert _step(client, plants[0]).status_code == 200  # the plants it serves go on
    assert client.get("/v1/plants").json()["total"] == MAX_PLANTS


def test_policies_and_adaptations_page_by_id(client: httpx.Client, nominal_policy_id: int) -> None:
    artifact = client.get(f"/v1/policies/{nominal_policy_id}/artifact").content
    for i in range(2):
        uploaded = client.post(
            "/v1/policies", params={"name": f"paged-{i}"}, content=artifact,
            headers={"Content-Type": "application/zip"},
        )
        assert uploaded.status_code == 201, uploaded.text
    everything = [p["id"] for p in client.get("/v1/policies", params={"limit": 1000}).json()["policies"]]
    assert len(everything) >= 3
    paged: list[int] = []
    after_id: int | None = None
    while True:
        params = {"limit": 2} | ({"after_id": after_id} if after_id else {})
        page = client.get("/v1/policies", params=params).json()
        paged += [p["id"] for p in page["policies"]]
        after_id = page["next_after_id"]
        if after_id is None:
            break
    assert paged == everything

    plant = "cap-0"  # served by the test above, or created here
    _step(client, plant)
    for i in range(3):
        assert client.post(f"/v1/plants/{plant}/faults", json={"event_id": f"paging-{i}"}).status_code == 202
    first = client.get("/v1/adaptations", params={"plant_id": plant, "limit": 2}).json()
    assert len(first["adaptations"]) == 2 and first["next_after_id"] == first["adaptations"][-1]["id"]
    rest = client.get(
        "/v1/adaptations", params={"plant_id": plant, "limit": 2, "after_id": first["next_after_id"]}
    ).json()
    assert len(rest["adaptations"]) == 1 and rest["next_after_id"] is None

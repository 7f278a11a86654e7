"""The step / fault / read protocol against a real ``ftc serve`` on loopback (SQLite and PostgreSQL).

Every bad input is answered with a 4xx naming the field, and the plant's next valid step still works.
"""

from __future__ import annotations

import json
import math
import uuid
from typing import Any

import httpx
import pytest
from websockets.sync.client import connect

from service.api.routes.plants import encode_reply
from service.control.plant import Mode, StepReply
from tests.api.server import LiveServer

NOMINAL_LEVELS = [0.95, 0.9, 0.85, 0.85, 0.9, 0.95]


def step_message(seq: int, levels: list[float] | None = None, **changes: Any) -> dict[str, Any]:
    message: dict[str, Any] = {
        "seq": seq,
        "episode": 0,
        "levels": list(levels or NOMINAL_LEVELS),
        "supplied": 0.02,
        "terminated": False,
        "truncated": False,
    }
    message.update(changes)
    return message


def assert_valid_reply(reply: dict[str, Any], seq: int) -> None:
    assert reply["seq"] == seq
    assert len(reply["valves"]) == 6 and set(reply["valves"]) <= {0, 1}
    assert reply["mode"] in ("nominal", "buffering", "identifying", "ranking", "adapting")


def fields_named(response: httpx.Response) -> list[str]:
    """Every field a 4xx answer names (``loc`` entries joined with dots)."""
    return [".".join(str(part) for part in error["loc"]) for error in response.json()["detail"]]


@pytest.fixture()
def plant(client: httpx.Client, request: pytest.FixtureRequest) -> str:
    """A fresh plant that has answered one step (seq 0)."""
    plant_id = f"p-{request.node.originalname[5:30]}-{uuid.uuid4().hex[:12]}"
    response = client.post(f"/v1/plants/{plant_id}/step", json=step_message(0))
    assert response.status_code == 200, response.text
    return plant_id


def test_first_step_starts_on_the_nominal_policy(client: httpx.Client, nominal_policy_id: int) -> None:
    response = client.post("/v1/plants/newcomer/step", json=step_message(0))
    assert response.status_code == 200, response.text
    reply = response.json()
    assert_valid_reply(reply, 0)
    assert reply["policy_id"] == nominal_policy_id
    assert reply["mode"] == "nominal"
    snapshot = client.get("/v1/plants/newcomer").json()
    assert snapshot["active_policy_id"] == nominal_policy_id
    assert "newcomer" in [entry["plant_id"] for entry in client.get("/v1/plants").json()["plants"]]


def test_repeated_seq_returns_the_same_answer(client: httpx.Client, plant: str) -> None:
    first = client.post(f"/v1/plants/{plant}/step", json=step_message(1, [0.5, 0.6, 0.7, 0.2, 0.3, 0.4]))
    again = client.post(f"/v1/plants/{plant}/step", json=step_message(1, [0.5, 0.6, 0.7, 0.2, 0.3, 0.4]))
    assert first.status_code == again.status_code == 200
    assert again.json() == first.json()
    assert client.get(f"/v1/plants/{plant}").json()["steps"] == 2  # the retry was not a new step


def test_seq_going_backwards_is_409_and_the_stream_goes_on(client: httpx.Client, plant: str) -> None:
    assert client.post(f"/v1/plants/{plant}/step", json=step_message(5)).status_code == 200
    response = client.post(f"/v1/plants/{plant}/step", json=step_message(3))
    assert response.status_code == 409
    assert fields_named(response) == ["body.seq"]
    assert_valid_reply(client.post(f"/v1/plants/{plant}/step", json=step_message(6)).json(), 6)


BAD_STEPS: list[tuple[str, dict[str, Any], str]] = [
    ("five-levels", {"levels": [0.5] * 5}, "body.levels"),
    ("seven-levels", {"levels": [0.5] * 7}, "body.levels"),
    ("negative-level", {"levels": [0.5, 0.5, -0.01, 0.5, 0.5, 0.5]}, "body.levels.2"),
    ("level-above-height", {"levels": [0.5, 0.5, 0.5, 0.5, 1.5, 0.5]}, "body.levels"),
    ("string-level", {"levels": [0.5, 0.5, 0.5, "full", 0.5, 0.5]}, "body.levels.3"),
    ("negative-supplied", {"supplied": -1.0}, "body.supplied"),
    ("missing-seq", {"seq": None}, "body.seq"),
    ("negative-seq", {"seq": -4}, "body.seq"),
    ("bool-as-levels", {"levels": True}, "body.levels"),
]


@pytest.mark.parametrize(("case", "changes", "field"), BAD_STEPS, ids=[case for case, _, _ in BAD_STEPS])
def test_bad_step_is_422_naming_the_field(
    client: httpx.Client, plant: str, case: str, changes: dict[str, Any], field: str
) -> None:
    message = {**step_message(1), **changes}
    message = {key: value for key, value in message.items() if value is not None}
    response = client.post(f"/v1/plants/{plant}/step", json=message)
    assert response.status_code == 422, response.text
    assert any(name.startswith(field) for name in fields_named(response)), response.text
    assert_valid_reply(client.post(f"/v1/plants/{plant}/step", json=step_message(1)).json(), 1)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("where", ["levels", "supplied"])
def test_non_finite_numbers_are_422(client: httpx.Client, plant: str, value: float, where: str) -> None:
    message = step_message(1)
    if where == "levels":
        message["levels"][4] = value
    else:
        message["supplied"] = value
    body = json.dumps(message)  # Python writes NaN / Infinity, which strict JSON does not have
    response = client.post(
        f"/v1/plants/{plant}/step", content=body, headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 422, response.text
    assert any(name.startswith(f"body.{where}") or name == "body" for name in fields_named(response))
    assert_valid_reply(client.post(f"/v1/plants/{plant}/step", json=step_message(1)).json(), 1)


def test_malformed_json_is_422_naming_the_problem(client: httpx.Client, plant: str) -> None:
    response = client.post(
        f"/v1/plants/{plant}/step",
        content=b'{"seq": 1, "levels": [0.5,',
        headers={"Content-Type": "application/json"},
    )
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert detail[0]["type"] == "json_invalid"
    assert_valid_reply(client.post(f"/v1/plants/{plant}/step", json=step_message(1)).json(), 1)


def test_body_over_the_size_limit_is_413(client: httpx.Client, plant: str, server: LiveServer) -> None:
    padding = "x" * (server_max_body_bytes(server) + 1)
    body = json.dumps({**step_message(1), "padding": padding})
    response = client.post(
        f"/v1/plants/{plant}/step", content=body, headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 413
    assert fields_named(response) == ["body"]
    # A body without Content-Length (chunked) is cut off the same way.
    chunks = (body[i : i + 4096].encode() for i in range(0, len(body), 4096))
    response = client.post(
        f"/v1/plants/{plant}/step", content=chunks, headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 413
    assert_valid_reply(client.post(f"/v1/plants/{plant}/step", json=step_message(1)).json(), 1)


def server_max_body_bytes(server: LiveServer) -> int:
    return int(server.env_overrides["FTC_MAX_BODY_BYTES"])


def test_unknown_plant_reads_are_404(client: httpx.Client) -> None:
    response = client.get("/v1/plants/never-seen")
    assert response.status_code == 404
    assert "never-seen" in response.json()["detail"]
    assert client.post("/v1/plants/never-seen/faults", json={"event_id": "e"}).status_code == 404
    assert client.get("/v1/adaptations/987654").status_code == 404
    assert client.get("/v1/policies/987654").status_code == 404
    assert client.get("/v1/policies/987654/artifact").status_code == 404


def test_ids_beyond_the_library_range_are_422_not_a_database_error(client: httpx.Client) -> None:
    for path in ("/v1/policies/3000000000", "/v1/policies/3000000000/artifact", "/v1/adaptations/3000000000"):
        response = client.get(path)
        assert response.status_code == 422, path
    assert client.get("/v1/policies", params={"parent_id": 3_000_000_000}).status_code == 422


def test_bad_plant_id_is_422(client: httpx.Client) -> None:
    response = client.post("/v1/plants/has%20space/step", json=step_message(0))
    assert response.status_code == 422
    assert fields_named(response) == ["path.plant_id"]


def test_fault_event_is_idempotent_on_event_id(client: httpx.Client, plant: str) -> None:
    diagnosis = {"kind": "valve_stuck", "tanks": [1], "magnitude": 0.25}
    first = client.post(f"/v1/plants/{plant}/faults", json={"event_id": "evt-1", "diagnosis": diagnosis})
    assert first.status_code == 202, first.text
    adaptation_id = first.json()["adaptation_id"]
    again = client.post(f"/v1/plants/{plant}/faults", json={"event_id": "evt-1", "diagnosis": diagnosis})
    assert again.status_code == 202
    assert again.json()["adaptation_id"] == adaptation_id
    assert client.get(f"/v1/plants/{plant}").json()["mode"] == "buffering"
    adaptation = client.get(f"/v1/adaptations/{adaptation_id}")
    assert adaptation.status_code == 200
    assert adaptation.json()["plant_id"] == plant
    assert [
        a["id"] for a in client.get("/v1/adaptations", params={"plant_id": plant}).json()["adaptations"]
    ] == [adaptation_id]
    # Steps go on while the controller buffers.
    reply = client.post(f"/v1/plants/{plant}/step", json=step_message(1)).json()
    assert_valid_reply(reply, 1)
    assert reply["mode"] == "buffering"


@pytest.mark.parametrize(
    ("diagnosis", "field"),
    [
        ({"kind": "melted", "tanks": [1], "magnitude": 0.5}, "body.diagnosis.kind"),
        ({"kind": "leak", "tanks": [9], "magnitude": 0.01}, "body.diagnosis.tanks"),
        ({"kind": "leak", "tanks": [1], "magnitude": 5.0}, "body.diagnosis"),
        ({"kind": "pump", "tanks": [], "magnitude": 0.1}, "body.diagnosis.tanks"),
    ],
    ids=["kind", "tank-index", "leak-too-large", "no-tanks"],
)
def test_bad_diagnosis_is_422(
    client: httpx.Client, plant: str, diagnosis: dict[str, Any], field: str
) -> None:
    response = client.post(f"/v1/plants/{plant}/faults", json={"event_id": "bad", "diagnosis": diagnosis})
    assert response.status_code == 422, response.text
    assert any(name.startswith(field) for name in fields_named(response)), response.text
    assert client.get(f"/v1/plants/{plant}").json()["mode"] == "nominal"
    assert_valid_reply(client.post(f"/v1/plants/{plant}/step", json=step_message(1)).json(), 1)


def test_stream_answers_steps_and_survives_bad_messages(server: LiveServer) -> None:
    url = f"{server.ws_url}/v1/plants/streamer/stream"
    with connect(url, additional_headers=server.headers) as websocket:
        for seq in range(20):
            websocket.send(json.dumps(step_message(seq)))
            assert_valid_reply(json.loads(websocket.recv(timeout=10)), seq)
        bad: list[tuple[str | bytes, str]] = [
            ("not json", "body"),
            (json.dumps(step_message(20, levels=[0.5] * 3)), "body.levels"),
            (json.dumps(step_message(20, supplied="lots")), "body.supplied"),
            (json.dumps([1, 2, 3]), "body"),
            (json.dumps(step_message(4)), "body.seq"),  # backwards
            ("{" * (server_max_body_bytes(server) + 10), "body"),
            (b"\xff\xfe not utf-8", "body"),  # a binary frame that is not JSON
        ]
        for message, field in bad:
            websocket.send(message)
            answer = json.loads(websocket.recv(timeout=10))
            assert "error" in answer, answer
            assert answer["error"]["status"] in (409, 413, 422)
            names = [".".join(str(p) for p in error["loc"]) for error in answer["error"]["detail"]]
            assert any(name.startswith(field) for name in names), answer
        websocket.send(json.dumps(step_message(20)))
        assert_valid_reply(json.loads(websocket.recv(timeout=10)), 20)
        websocket.send(json.dumps(step_message(21)).encode())  # the same step in a binary frame
        assert_valid_reply(json.loads(websocket.recv(timeout=10)), 21)
    # The stream and HTTP are the same plant.
    assert_valid_reply(
        server_client(server).post("/v1/plants/streamer/step", json=step_message(21)).json(), 21
    )


def server_client(server: LiveServer) -> httpx.Client:
    return httpx.Client(base_url=server.base_url, headers=server.headers, timeout=30)


def test_policies_list_show_and_download(client: httpx.Client, nominal_policy_id: int) -> None:
    import hashlib

    listing = client.get("/v1/policies").json()["policies"]
    assert nominal_policy_id in [policy["id"] for policy in listing]
    policy = client.get(f"/v1/policies/{nominal_policy_id}").json()
    artifact = client.get(f"/v1/policies/{nominal_policy_id}/artifact")
    assert artifact.status_code == 200
    assert artifact.headers["content-type"] == "application/zip"
    assert hashlib.sha256(artifact.content).hexdigest() == policy["sha256"]
    assert len(artifact.content) == policy["size"]


def test_policy_upload_is_validated_by_the_library(client: httpx.Client, nominal_policy_id: int) -> None:
    artifact = client.get(f"/v1/policies/{nominal_policy_id}/artifact").content
    response = client.post(
        "/v1/policies",
        params={
            "name": "uploaded-leak",
            "fault": json.dumps({"kind": "leak", "tanks": [0], "magnitude": 0.02}),
            "parent_id": nominal_policy_id,
        },
        content=artifact,
        headers={"Content-Type": "application/zip"},
    )
    assert response.status_code == 201, response.text
    uploaded = response.json()
    assert uploaded["name"] == "uploaded-leak"
    assert uploaded["parent_id"] == nominal_policy_id
    assert uploaded["fault"] is not None
    assert client.get(f"/v1/policies/{uploaded['id']}").json()["sha256"] == uploaded["sha256"]
    assert uploaded["id"] in [
        p["id"]
        for p in client.get("/v1/policies", params={"parent_id": nominal_policy_id}).json()["policies"]
    ]

    garbage = client.post(
        "/v1/policies",
        params={"name": "garbage"},
        content=b"PK\x03\x04 not a zip",
        headers={"Content-Type": "application/zip"},
    )
    assert garbage.status_code == 422, garbage.text
    bad_fault = client.post(
        "/v1/policies",
        params={"name": "bad-fault", "fault": '{"kind": "melted"}'},
        content=artifact,
        headers={"Content-Type": "application/zip"},
    )
    assert bad_fault.status_code == 422, bad_fault.text
    assert fields_named(bad_fault)[0].startswith("query.fault")
    assert "garbage" not in [p["name"] for p in client.get("/v1/policies").json()["policies"]]


def test_policy_upload_as_a_multipart_form(client: httpx.Client, nominal_policy_id: int) -> None:
    """The form OpenAPI client generators send: the zip as the ``file`` part, the fields beside it."""
    artifact = client.get(f"/v1/policies/{nominal_policy_id}/artifact").content
    fault = json.dumps({"kind": "leak", "tanks": [1], "magnitude": 0.02})
    response = client.post(
        "/v1/policies",
        files={"file": ("policy.zip", artifact, "application/zip")},
        data={"name": "form-upload", "fault": fault, "parent_id": str(nominal_policy_id)},
    )
    assert response.status_code == 201, response.text
    uploaded = response.json()
    assert uploaded["name"] == "form-upload" and uploaded["parent_id"] == nominal_policy_id
    assert uploaded["fault"]["components"] == [{"kind": "leak", "tanks": [1], "magnitude": 0.02}]
    assert client.get(f"/v1/policies/{uploaded['id']}/artifact").content == artifact

    no_file = client.post("/v1/policies", data={"name": "no-file"}, files={"other": ("x", b"x")})
    assert no_file.status_code == 422 and fields_named(no_file) == ["body.file"]
    no_name = client.post("/v1/policies", files={"file": ("policy.zip", artifact, "application/zip")})
    assert no_name.status_code == 422 and fields_named(no_name) == ["query.name"]
    names = [p["name"] for p in client.get("/v1/policies").json()["policies"]]
    assert "no-file" not in names


def test_health_readiness_and_metrics(server: LiveServer, client: httpx.Client, plant: str) -> None:
    assert httpx.get(server.base_url + "/healthz").json() == {"status": "alive"}
    ready = httpx.get(server.base_url + "/readyz")
    assert ready.status_code == 200, ready.text
    assert ready.json()["ready"] is True
    metrics = httpx.get(server.base_url + "/metrics")
    assert metrics.status_code == 200
    assert metrics.headers["content-type"].startswith("text/plain")
    for name in (
        "ftc_step_latency_seconds_bucket",
        "ftc_steps_total",
        "ftc_plant_mode",
        "ftc_ppo_updates_total",
        "ftc_dropped_transitions_total",
    ):
        assert name in metrics.text
    assert f'ftc_plant_mode{{mode="nominal",plant_id="{plant}"}} 1.0' in metrics.text


@pytest.mark.parametrize("policy_id", [None, 1, 2**31 - 1])
@pytest.mark.parametrize("mode", list(Mode))
@pytest.mark.parametrize("flying", ["policy", "mpc", 'a "quoted" rule'])
def test_the_fast_reply_encoding_is_the_json_of_the_reply(
    policy_id: int | None, mode: Mode, flying: str
) -> None:
    """The hand-formatted reply of the hot path is exactly what json.dumps writes for it."""
    for seq, valves in [(0, [0] * 6), (2**63 - 1, [1, 0, 1, 1, 0, 0]), (17, [1] * 6)]:
        reply = StepReply(seq, valves, policy_id, mode, flying)
        expected = json.dumps(
            {"seq": seq, "valves": valves, "policy_id": policy_id, "mode": mode.value, "flying": flying},
            separators=(",", ":"),
        )
        assert encode_reply(reply) == expected
        assert_valid_reply(json.loads(encode_reply(reply)), seq)

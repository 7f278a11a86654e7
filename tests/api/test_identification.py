"""Fault events with diagnoses of several components, and the adaptation's identification record, against a
real ``ftc serve`` on loopback (SQLite and PostgreSQL).
"""

from __future__ import annotations

import time
import uuid
from typing import Any

import httpx
import numpy as np
import pytest

from simulator.env import FuelTanksEnv
from simulator.faults import parse_fault
from tests.api.conftest import SERVER_ENV
from tests.api.test_protocol import assert_valid_reply, fields_named, step_message

LEAK_AND_VALVE = [
    {"kind": "leak", "tanks": [1], "magnitude": 0.005},
    {"kind": "valve_stuck", "tanks": [3], "magnitude": 0.25},
]
BUFFER_STEPS = int(SERVER_ENV["FTC_BUFFER_STEPS"])


@pytest.fixture()
def plant(client: httpx.Client) -> str:
    """A fresh plant that has answered one step (seq 0)."""
    plant_id = f"p-ident-{uuid.uuid4().hex[:12]}"
    response = client.post(f"/v1/plants/{plant_id}/step", json=step_message(0))
    assert response.status_code == 200, response.text
    return plant_id


@pytest.mark.parametrize(
    "diagnosis",
    [{"components": LEAK_AND_VALVE}, LEAK_AND_VALVE, {"components": LEAK_AND_VALVE, "name": "leak+valve"}],
    ids=["components", "list", "named"],
)
def test_a_diagnosis_of_several_components_starts_an_adaptation(
    client: httpx.Client, plant: str, diagnosis: Any
) -> None:
    body = {"event_id": "two-parts", "diagnosis": diagnosis}
    response = client.post(f"/v1/plants/{plant}/faults", json=body)
    assert response.status_code == 202, response.text
    adaptation = client.get(f"/v1/adaptations/{response.json()['adaptation_id']}").json()
    recorded = adaptation["progress"]["diagnosis"]
    assert parse_fault(recorded).key == parse_fault(LEAK_AND_VALVE).key
    assert client.get(f"/v1/plants/{plant}").json()["mode"] == "buffering"
    assert adaptation["identification"] is None  # nothing buffered yet


def test_a_fault_event_without_a_diagnosis_is_still_valid(client: httpx.Client, plant: str) -> None:
    response = client.post(f"/v1/plants/{plant}/faults", json={"event_id": "anonymous"})
    assert response.status_code == 202, response.text
    assert client.get(f"/v1/plants/{plant}").json()["mode"] == "buffering"


@pytest.mark.parametrize(
    ("diagnosis", "field", "message"),
    [
        ({"components": [{"kind": "melted", "tanks": [1], "magnitude": 0.5}]},
         "body.diagnosis.components.0.kind", "valve_stuck"),
        ([{"kind": "leak", "tanks": [9], "magnitude": 0.01}], "body.diagnosis.0.tanks.0", "less than"),
        ({"components": []}, "body.diagnosis.components", "at least 1"),
        ({"components": LEAK_AND_VALVE, "colour": "red"}, "body.diagnosis.colour", "not permitted"),
        ([{"kind": "leak", "tanks": [1], "magnitude": 0.01},
          {"kind": "leak", "tanks": [1], "magnitude": 0.02}],
         "body.diagnosis", "leak"),
        ([{"kind": "leak", "tanks": [1], "magnitude": 5.0}], "body.diagnosis", "magnitude"),
        ("leaks-1", "body.diagnosis", "dictionary"),
    ],
    ids=["component-kind", "list-tank", "no-components", "extra-key", "conflicting-parts", "leak-range",
         "not-an-object"],
)
def test_a_bad_diagnosis_of_any_shape_is_422_naming_the_field(
    client: httpx.Client, plant: str, diagnosis: Any, field: str, message: str
) -> None:
    response = client.post(f"/v1/plants/{plant}/faults", json={"event_id": "bad", "diagnosis": diagnosis})
    assert response.status_code == 422, response.text
    named = fields_named(response)
    assert any(name.startswith(field) for name in named), response.text
    assert not any(tag in name for name in named for tag in (".component.", ".composite.", ".list."))
    assert any(message in error["msg"] for error in response.json()["detail"]), response.text
    assert client.get(f"/v1/plants/{plant}").json()["mode"] == "nominal"
    assert_valid_reply(client.post(f"/v1/plants/{plant}/step", json=step_message(1)).json(), 1)


def test_the_openapi_schema_offers_the_three_diagnosis_forms_and_the_identification(
    client: httpx.Client,
) -> None:
    schema = client.get("/openapi.json").json()
    components = schema["components"]["schemas"]
    diagnosis = components["FaultIn"]["properties"]["diagnosis"]
    forms = next(part["oneOf"] for part in diagnosis["anyOf"] if "oneOf" in part)
    refs = {form.get("$ref") or form["items"]["$ref"] for form in forms}
    assert refs == {"#/components/schemas/DiagnosisIn", "#/components/schemas/CompositeDiagnosisIn"}
    assert len(forms) == 3 and any(form.get("type") == "array" for form in forms)
    identification = components["IdentificationOut"]["properties"]
    shown = {"fault", "uncertainty", "residuals", "explained", "unidentified", "diagnosis_agrees", "wall_s"}
    assert shown <= set(identification)
    mode = components["StepOut"]["properties"]["mode"]
    if "$ref" in mode:  # the modes are one named enum (simulator.protocol.Mode)
        mode = components[mode["$ref"].rsplit("/", 1)[-1]]
    assert "identifying" in mode["enum"]


def _fly(client: httpx.Client, plant_id: str, env: FuelTanksEnv, levels: np.ndarray, seq: int,
         steps: int) -> tuple[np.ndarray, int, list[str]]:
    """Fly the real plant against the server for ``steps`` steps; returns levels, next seq, the modes."""
    supplied, episode, seen = 0.0, 0, []
    for _ in range(steps):
        message = step_message(seq, [float(x) for x in levels], supplied=supplied, episode=episode)
        reply = client.post(f"/v1/plants/{plant_id}/step", json=message).json()
        assert_valid_reply(reply, seq)
        seen.append(reply["mode"])
        seq += 1
        levels, _, terminated, truncated, info = env.step(np.asarray(reply["valves"]))
        supplied = float(info["supplied"])
        if terminated or truncated:
            client.post(
                f"/v1/plants/{plant_id}/step",
                json=step_message(seq, [float(x) for x in levels], supplied=supplied, episode=episode,
                                  terminated=bool(terminated), truncated=bool(truncated)),
            )
            seq += 1
            episode += 1
            levels, _ = env.reset(options={"fault": env.fault})
            supplied = 0.0
    return levels, seq, seen


def test_the_adaptation_record_shows_the_identification(client: httpx.Client) -> None:
    plant_id = f"p-ident-{uuid.uuid4().hex[:12]}"
    leak = parse_fault({"kind": "leak", "tanks": [1], "magnitude": 0.005})
    env = FuelTanksEnv(fault=leak)
    levels, _ = env.reset(seed=11)
    levels, seq, _ = _fly(client, plant_id, env, levels, 0, 3)
    body = {"event_id": "leak", "diagnosis": leak.to_dict()["components"][0]}
    response = client.post(f"/v1/plants/{plant_id}/faults", json=body)
    assert response.status_code == 202, response.text
    adaptation_id = response.json()["adaptation_id"]

    deadline = time.monotonic() + 120
    adaptation: dict[str, Any] = {}
    while time.monotonic() < deadline:
        levels, seq, _ = _fly(client, plant_id, env, levels, seq, 8)
        adaptation = client.get(f"/v1/adaptations/{adaptation_id}").json()
        if adaptation["identification"] is not None and adaptation["status"] != "identifying":
            break
    identification = adaptation["identification"]
    assert identification is not None, adaptation
    assert identification["error"] is None
    assert identification["buffer_steps"] == BUFFER_STEPS
    assert isinstance(identification["explained"], bool)
    assert identification["diagnosis_agrees"] in (True, False)
    assert identification["wall_s"] > 0 and identification["sensor_noise"] == 0.0
    assert set(identification["residuals"]) >= {"identified", "nominal", "diagnosis", "noise_floor"}
    assert len(identification["uncertainty"]) == 18
    assert parse_fault(identification["fault"]).key == identification["fault_key"]
    assert adaptation["status"] in ("ranking", "adapting", "completed")
    listed = client.get("/v1/adaptations", params={"plant_id": plant_id}).json()["adaptations"]
    assert listed[0]["identification"] == identification

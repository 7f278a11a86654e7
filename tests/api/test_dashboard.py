"""The dashboard's routes against a real hub and library (in-process app): history, push channel, auth.

The app is the real one (:func:`service.api.main.create_app`) on a real :class:`ControllerHub` in lockstep
mode (so an adaptation runs inside the steps that trigger it), driven through Starlette's TestClient; the
library is this module's database (SQLite and PostgreSQL). What is asserted is what the dashboard relies
on: the history holds what the controller saw and answered, the push channel is bounded and leaves
nothing behind, and every data route and the channel refuse what they must.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from library_store.store import LibraryStore
from service.api.live import MAX_SAMPLES_PER_FRAME, PUSH_HZ, TicketBook
from service.api.main import create_app
from service.control.hub import ControllerHub
from service.settings import Settings
from simulator.plant import NOMINAL_PARAMS
from simulator.reward import compute_reward_scalar
from tests.api.server import API_KEY_HEADER

KEY = "dashboard-test-key"
GOOD = {API_KEY_HEADER: KEY}
WRONG = {API_KEY_HEADER: "not-the-key"}


@pytest.fixture(scope="module")
def app_client(
    seeded_database: tuple[str, int], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[TestClient]:
    url, _nominal = seeded_database
    settings = Settings(
        data_dir=Path(tmp_path_factory.mktemp("dash")), database_url=url, api_key=KEY,
        buffer_steps=16, finetune_steps=64, checkpoint_every=1, lockstep=True, adaptation="paper",
    )
    store = LibraryStore.open(url)
    hub = ControllerHub(store, settings)
    try:
        with TestClient(create_app(settings, hub)) as client:
            yield client
    finally:
        hub.close()
        store.close()


def levels_at(step: int) -> list[float]:
    return [round(0.9 - 0.002 * (step % 400) - 0.01 * tank, 6) for tank in range(6)]


def step(client: TestClient, plant: str, seq: int, episode: int = 0, **extra: Any) -> dict[str, Any]:
    body = {"seq": seq, "episode": episode, "levels": levels_at(seq), "supplied": 0.015, **extra}
    response = client.post(f"/v1/plants/{plant}/step", json=body, headers=GOOD)
    assert response.status_code == 200, response.text
    return response.json()


def history(client: TestClient, plant: str, **params: Any) -> dict[str, Any]:
    response = client.get(f"/v1/plants/{plant}/history", params=params, headers=GOOD)
    assert response.status_code == 200, response.text
    return response.json()


def ticket(client: TestClient) -> str:
    response = client.post("/v1/dashboard/tickets", headers=GOOD)
    assert response.status_code == 201, response.text
    return response.json()["ticket"]


def metric(client: TestClient, name: str) -> float:
    text = client.get("/metrics").text
    match = re.search(rf"^{name} (\S+)$", text, re.MULTILINE)
    assert match, f"{name} not in /metrics"
    return float(match.group(1))


# --------------------------------------------------------------------------------------------- history
def test_history_holds_what_the_controller_saw_and_answered(app_client: TestClient) -> None:
    replies = [step(app_client, "hist-1", seq) for seq in range(5)]
    replies.append(step(app_client, "hist-1", 5, terminated=True))
    data = history(app_client, "hist-1")

    samples = data["samples"]
    assert [s["seq"] for s in samples] == list(range(6))
    assert [s["levels"] for s in samples] == [levels_at(seq) for seq in range(6)]
    assert [s["valves"] for s in samples] == [r["valves"] for r in replies]
    assert {s["mode"] for s in samples} == {"nominal"}
    assert samples[0]["reward"] is None  # the first step completes no transition
    # the reward of each command, computed as the controller does (nominal plant)
    for previous, sample in zip(samples, samples[1:], strict=False):
        expected, parts = compute_reward_scalar(
            sample["levels"], previous["valves"], sample["supplied"], NOMINAL_PARAMS
        )
        assert sample["reward"] == pytest.approx(expected)
        assert sample["components"]["deficit"] == pytest.approx(parts["deficit"])
    (episode,) = data["episodes"]
    assert episode["episode"] == 0 and episode["complete"] is True and episode["steps"] == 6
    assert episode["return"] == pytest.approx(sum(s["reward"] for s in samples[1:]))
    assert episode["supplied"] == pytest.approx(6 * 0.015)
    assert data["live"]["mode"] == "nominal" and data["live"]["steps"] == 6

    # paging: only what is newer than the cursor
    step(app_client, "hist-1", 6, episode=1)
    newer = history(app_client, "hist-1", after=data["cursor"])
    assert [s["seq"] for s in newer["samples"]] == [6]
    assert newer["current_episode"]["episode"] == 1


def test_history_of_an_unknown_plant_is_404(app_client: TestClient) -> None:
    assert app_client.get("/v1/plants/never-seen/history", headers=GOOD).status_code == 404


def test_fault_and_mode_changes_are_marked_and_adaptation_progress_shows(app_client: TestClient) -> None:
    step(app_client, "hist-fault", 0)
    diagnosis = {"kind": "leak", "tanks": [1], "magnitude": 0.01}
    response = app_client.post(
        "/v1/plants/hist-fault/faults", json={"event_id": "dash-e1", "diagnosis": diagnosis}, headers=GOOD
    )
    assert response.status_code == 202, response.text
    seen_buffer = []
    for seq in range(1, 200):
        step(app_client, "hist-fault", seq)
        live = history(app_client, "hist-fault", after=10**9)["live"]
        if live["mode"] == "buffering":
            seen_buffer.append(live["buffer_fill"])
        if live["mode"] == "adapting":
            break
    assert live["mode"] == "adapting" and live["finetune"]["budget"] == 64
    assert seen_buffer and seen_buffer == sorted(seen_buffer) and seen_buffer[-1] <= live["buffer_size"]
    marks = history(app_client, "hist-fault")["marks"]
    kinds = [(m["kind"], m["label"]) for m in marks]
    assert kinds[0][0] == "diagnosis" and marks[0]["detail"]["diagnosis"] == diagnosis
    assert ("mode", "buffering") in kinds and ("mode", "adapting") in kinds
    assert kinds.index(("mode", "buffering")) < kinds.index(("mode", "adapting"))
    # a mark's cursor is that of the first step after it: the diagnosis came after step 0
    assert marks[0]["cursor"] == history(app_client, "hist-fault")["samples"][1]["cursor"]
    assert history(app_client, "hist-fault", marks_after=marks[-1]["id"])["marks"] == []


# ------------------------------------------------------------------------------------------------ auth
@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/v1/plants/hist-1/history"),
        ("POST", "/v1/dashboard/tickets"),
        ("GET", "/v1/library/distances"),
    ],
)
@pytest.mark.parametrize("headers", [{}, WRONG], ids=["missing", "wrong"])
def test_data_routes_refuse_a_missing_or_wrong_key(
    app_client: TestClient, method: str, path: str, headers: dict[str, str]
) -> None:
    response = app_client.request(method, path, headers=headers)
    assert response.status_code == 401
    assert "ticket" not in response.text


def refused(client: TestClient, url: str, **kwargs: Any) -> bool:
    try:
        with client.websocket_connect(url, **kwargs) as websocket:
            websocket.send_json({"view": "fleet"})
            websocket.receive_json()
    except WebSocketDisconnect:
        return True
    return False


def test_push_channel_refuses_missing_wrong_used_and_expired_tickets(app_client: TestClient) -> None:
    app = app_client.app
    assert refused(app_client, "/v1/dashboard/live")
    assert refused(app_client, "/v1/dashboard/live?ticket=made-up")
    assert refused(app_client, "/v1/dashboard/live", headers=GOOD)  # the key does not open it either
    used = ticket(app_client)
    assert not refused(app_client, f"/v1/dashboard/live?ticket={used}")
    assert refused(app_client, f"/v1/dashboard/live?ticket={used}")  # single use

    now = [1000.0]
    original = app.state.tickets
    app.state.tickets = TicketBook(ttl_s=5.0, clock=lambda: now[0])
    try:
        late = ticket(app_client)
        now[0] += 5.5
        assert refused(app_client, f"/v1/dashboard/live?ticket={late}")
        fresh = ticket(app_client)
        now[0] += 4.0
        assert not refused(app_client, f"/v1/dashboard/live?ticket={fresh}")
        assert app.state.tickets.outstanding() == 0
    finally:
        app.state.tickets = original


def test_push_channel_refuses_another_origin(app_client: TestClient) -> None:
    url = f"/v1/dashboard/live?ticket={ticket(app_client)}"
    assert refused(app_client, url, headers={"origin": "http://evil.example"})
    url = f"/v1/dashboard/live?ticket={ticket(app_client)}"
    assert not refused(app_client, url, headers={"origin": "http://testserver"})


def test_ticket_book_bounds_what_it_keeps() -> None:
    now = [0.0]
    book = TicketBook(ttl_s=1.0, max_outstanding=3, clock=lambda: now[0])
    tickets = [book.issue() for _ in range(5)]
    assert book.outstanding() == 3
    assert not book.redeem(tickets[0])  # forgotten (the oldest go first)
    assert book.redeem(tickets[4]) and not book.redeem(tickets[4])
    now[0] = 2.0
    assert book.outstanding() == 0 and not book.redeem(tickets[3])


# ------------------------------------------------------------------------------------------------ push
def test_plant_view_pushes_new_steps_at_a_bounded_rate(app_client: TestClient) -> None:
    step(app_client, "push-1", 0)
    with app_client.websocket_connect(f"/v1/dashboard/live?ticket={ticket(app_client)}") as websocket:
        websocket.send_json({"view": "plant", "plant_id": "push-1"})
        first = websocket.receive_json()
        assert first["type"] == "plant" and first["reset"] is True
        assert [s["seq"] for s in first["samples"]] == [0]
        began = time.monotonic()
        seq = 1
        while time.monotonic() - began < 1.5:  # steps far faster than the push rate
            step(app_client, "push-1", seq)
            seq += 1
        frames, seqs, sizes = 0, [], []
        while not seqs or seqs[-1] < seq - 1:  # the newest step arrives
            frame = websocket.receive_json()
            frames += 1
            assert frame["type"] == "plant" and frame["reset"] is False
            seqs.extend(s["seq"] for s in frame["samples"])
            sizes.append(frame["samples"])
            assert time.monotonic() - began < 30
        elapsed = time.monotonic() - began
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # nothing twice, in order
    # a viewer far behind gets evenly spaced steps, not all of them: at most this many a frame, at most
    # PUSH_HZ frames a second (stepping slower than the push carries, on a loaded machine, thins nothing)
    assert all(len(frame) <= MAX_SAMPLES_PER_FRAME for frame in sizes)
    assert frames <= math.ceil(elapsed * PUSH_HZ) + 1


def test_fleet_view_is_one_frame_for_every_plant(app_client: TestClient) -> None:
    for index in range(3):
        step(app_client, f"fleet-{index}", 0)
    with app_client.websocket_connect(f"/v1/dashboard/live?ticket={ticket(app_client)}") as websocket:
        websocket.send_json({"view": "fleet"})
        frame = websocket.receive_json()
        names = [plant["plant_id"] for plant in frame["plants"]]
        assert {"fleet-0", "fleet-1", "fleet-2"} <= set(names) and names == sorted(names)
        entry = next(plant for plant in frame["plants"] if plant["plant_id"] == "fleet-1")
        assert entry["mode"] == "nominal" and entry["levels"] == levels_at(0)
        websocket.send_json({"view": "nowhere"})
        assert websocket.receive_json()["type"] == "error"


def test_a_viewer_that_leaves_leaves_nothing_behind(app_client: TestClient) -> None:
    viewers = app_client.app.state.viewers
    before = metric(app_client, "ftc_dashboard_viewers"), metric(app_client, "ftc_dashboard_viewer_tasks")
    assert viewers.as_dict() == {"viewers": 0, "tasks": 0, "frames_in_flight": 0}
    step(app_client, "leave-1", 0)
    sockets = []
    contexts = []
    for _ in range(3):
        context = app_client.websocket_connect(f"/v1/dashboard/live?ticket={ticket(app_client)}")
        websocket = context.__enter__()
        websocket.send_json({"view": "plant", "plant_id": "leave-1"})
        websocket.receive_json()
        contexts.append(context)
        sockets.append(websocket)
    assert viewers.viewers == 3 and viewers.tasks == 6
    assert metric(app_client, "ftc_dashboard_viewers") == before[0] + 3
    cache = app_client.app.state.frames
    time.sleep(0.3)  # one tick: the three viewers are in step
    built, reused = cache.built, cache.reused
    for seq in range(1, 50):
        step(app_client, "leave-1", seq)
        time.sleep(0.01)
    time.sleep(0.3)
    # viewers in step share the frame built for the first of them: one built for two reused, per tick
    assert cache.reused - reused >= cache.built - built > 0
    for context in contexts:
        context.__exit__(None, None, None)  # the client closes without reading what was pushed
    deadline = time.monotonic() + 10
    while viewers.as_dict() != {"viewers": 0, "tasks": 0, "frames_in_flight": 0}:
        assert time.monotonic() < deadline, viewers.as_dict()
        time.sleep(0.05)
    after = metric(app_client, "ftc_dashboard_viewers"), metric(app_client, "ftc_dashboard_viewer_tasks")
    assert after == before
    assert metric(app_client, "ftc_dashboard_frames_in_flight") == 0


# ------------------------------------------------------------------------------------- page and library
def test_the_page_needs_no_key_and_loads_nothing_from_elsewhere(app_client: TestClient) -> None:
    page = app_client.get("/ui")
    assert page.status_code == 200 and 'id="api-key"' in page.text
    policy = page.headers["content-security-policy"]
    assert "default-src 'none'" in policy and "script-src 'self'" in policy and "connect-src 'self'" in policy
    assert "http" not in re.sub(r"https?://(127\.0\.0\.1|localhost)", "", page.text)
    script = app_client.get("/ui/static/app.js")
    assert script.status_code == 200 and "sessionStorage" in script.text
    assert "localStorage" not in script.text and "document.cookie" not in script.text
    assert "X-API-Key" in script.text and "?key=" not in script.text
    assert app_client.get("/ui/static/style.css").status_code == 200


def test_library_distances_are_computed_in_the_background_and_cached(
    app_client: TestClient, seeded_database: tuple[str, int]
) -> None:
    from service.rl.training import make_ppo
    from simulator.env import FuelTanksEnv

    with LibraryStore.open(seeded_database[0]) as store:
        other = make_ppo(FuelTanksEnv(), seed=11, n_steps=64)  # other weights than the nominal policy's
        store.add_policy(other, name="leak-stand-in", fault="leaks-2", training={"note": "untrained"})
        active = store.list_policies(status="active")
    response = app_client.get("/v1/library/distances", params={"metric": "jsd"}, headers=GOOD)
    deadline = time.monotonic() + 120
    while response.status_code == 202:
        assert response.json()["status"] == "computing"
        assert time.monotonic() < deadline
        time.sleep(0.2)
        response = app_client.get("/v1/library/distances", params={"metric": "jsd"}, headers=GOOD)
    body = response.json()
    assert response.status_code == 200 and body["status"] == "ready", body
    assert [p["id"] for p in body["policies"]] == [r.id for r in active]
    matrix = body["matrix"]
    assert len(matrix) == len(active) and all(len(row) == len(active) for row in matrix)
    assert all(matrix[i][i] == 0 for i in range(len(matrix)))
    assert all(matrix[i][j] == matrix[j][i] for i in range(len(matrix)) for j in range(len(matrix)))
    assert max(max(row) for row in matrix) == pytest.approx(1.0)  # normalised
    cache = app_client.app.state.distances
    computed = cache.computations
    again = app_client.get("/v1/library/distances", params={"metric": "jsd"}, headers=GOOD)
    assert again.status_code == 200 and again.json() == body and cache.computations == computed
    bad = app_client.get("/v1/library/distances", params={"metric": "nope"}, headers=GOOD)
    assert bad.status_code == 422

"""A controller killed mid-adaptation comes back with the plants' active policies, the adaptations'
state and the library intact.

The server is killed with SIGKILL (no shutdown hook runs) while one plant is adapting, past its first
checkpoint, and another is buffering. After the restart the adapting plant resumes from its checkpoint under
the same adaptation id and the buffering one restarts buffering under the same id (the controller's
documented restart policy), and every stored policy is still there with the same bytes.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.api.server import LiveServer, process_gone
from tests.api.test_protocol import assert_valid_reply, step_message

DIAGNOSIS = {"kind": "leak", "tanks": [1], "magnitude": 0.02}
RESTART_ENV = {
    "FTC_ADAPTATION": "paper",  # resumes a live fine-tuning from its checkpoint
    "FTC_BUFFER_STEPS": "16",
    "FTC_FINETUNE_STEPS": "1000000",  # still adapting when killed
    "FTC_CHECKPOINT_EVERY": "1",
}


class Plant:
    """One plant driven over HTTP, seq counting up."""

    def __init__(self, client: httpx.Client, plant_id: str) -> None:
        self.client = client
        self.plant_id = plant_id
        self.seq = 0

    def step(self, count: int = 1) -> dict[str, Any]:
        reply: dict[str, Any] = {}
        for _ in range(count):
            levels = [0.9 - 0.001 * (self.seq % 100)] * 6
            response = self.client.post(
                f"/v1/plants/{self.plant_id}/step", json=step_message(self.seq, levels)
            )
            assert response.status_code == 200, response.text
            reply = response.json()
            assert_valid_reply(reply, self.seq)
            self.seq += 1
        return reply

    def snapshot(self) -> dict[str, Any]:
        return self.client.get(f"/v1/plants/{self.plant_id}").json()


def step_until(plant: Plant, condition: Callable[[], bool], what: str, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{what} did not happen within {timeout} s"
        plant.step(8)


def wait_for(condition: Callable[[], bool], timeout: float = 60.0) -> bool:
    """Poll ``condition`` until it holds (True) or ``timeout`` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def library(client: httpx.Client) -> dict[int, str]:
    return {policy["id"]: policy["sha256"] for policy in client.get("/v1/policies").json()["policies"]}


@pytest.mark.slow
def test_kill_mid_adaptation_and_restart(seeded_database: tuple[str, int], tmp_path: Path) -> None:
    url, nominal_id = seeded_database
    first = LiveServer(database_url=url, data_dir=tmp_path / "data", env_overrides=RESTART_ENV)
    first.start()
    try:
        with httpx.Client(base_url=first.base_url, headers=first.headers, timeout=30) as client:
            adapting = Plant(client, "phoenix")
            adapting.step(4)
            event = client.post(
                "/v1/plants/phoenix/faults", json={"event_id": "phx-1", "diagnosis": DIAGNOSIS}
            )
            assert event.status_code == 202, event.text
            adaptation_id = event.json()["adaptation_id"]

            def checkpointed() -> bool:
                record = client.get(f"/v1/adaptations/{adaptation_id}").json()
                return record["status"] == "adapting" and record["checkpoint_policy_id"] is not None

            step_until(adapting, checkpointed, "the first checkpoint")

            buffering = Plant(client, "ember")
            buffering.step(2)
            ember_event = client.post("/v1/plants/ember/faults", json={"event_id": "emb-1"})
            ember_adaptation = ember_event.json()["adaptation_id"]
            buffering.step(3)
            assert buffering.snapshot()["mode"] == "buffering"

            learners = first.children()  # the learner process (and multiprocessing's resource tracker)
            assert learners
            before = {
                "phoenix": adapting.snapshot(),
                "ember": buffering.snapshot(),
                "adaptation": client.get(f"/v1/adaptations/{adaptation_id}").json(),
                "library": library(client),
            }
    finally:
        first.kill()
    # no orphan: the learner process sees its pipe close and exits with the server
    assert wait_for(lambda: all(process_gone(pid) for pid in learners)), learners

    second = LiveServer(database_url=url, data_dir=tmp_path / "data", env_overrides=RESTART_ENV)
    second.start()
    try:
        with httpx.Client(base_url=second.base_url, headers=second.headers, timeout=30) as client:
            # The library: every policy is still there, with the same bytes.
            after_library = library(client)
            assert set(before["library"]) <= set(after_library)
            for policy_id, sha256 in before["library"].items():
                assert after_library[policy_id] == sha256
                artifact = client.get(f"/v1/policies/{policy_id}/artifact").content
                assert hashlib.sha256(artifact).hexdigest() == sha256

            # The adapting plant: same active policy, same adaptation, resumed from its checkpoint.
            phoenix = Plant(client, "phoenix")
            snapshot = phoenix.snapshot()
            assert snapshot["active_policy_id"] == before["phoenix"]["active_policy_id"] == nominal_id
            assert snapshot["adaptation_id"] == adaptation_id
            record = client.get(f"/v1/adaptations/{adaptation_id}").json()
            assert record["chosen_policy_id"] == before["adaptation"]["chosen_policy_id"]
            assert record["scores"] == before["adaptation"]["scores"]
            checkpoint = record["checkpoint_policy_id"]
            assert checkpoint is not None and checkpoint in after_library

            def adapting_again() -> bool:
                return phoenix.snapshot()["mode"] == "adapting"

            phoenix.seq = 10_000  # a new stream: the simulator starts counting again higher up
            step_until(phoenix, adapting_again, "resuming the adaptation")
            finetune = phoenix.snapshot()["finetune"]
            checkpoint_steps = before["adaptation"]["progress"]["checkpoint_steps"]
            assert checkpoint_steps > 0
            assert finetune["steps"] >= checkpoint_steps  # the fine-tuning went on from the checkpoint
            assert phoenix.step()["mode"] == "adapting"
            # The event is still known: the same event_id gives the same adaptation.
            again = client.post(
                "/v1/plants/phoenix/faults", json={"event_id": "phx-1", "diagnosis": DIAGNOSIS}
            )
            assert again.json()["adaptation_id"] == adaptation_id

            # The buffering plant: restarted from buffering under the same adaptation id.
            ember = Plant(client, "ember")
            ember_snapshot = ember.snapshot()
            assert ember_snapshot["active_policy_id"] == before["ember"]["active_policy_id"]
            assert ember_snapshot["adaptation_id"] == ember_adaptation
            assert ember_snapshot["mode"] == "buffering"
            ember_record = client.get(f"/v1/adaptations/{ember_adaptation}").json()
            assert ember_record["progress"]["restarts"] == 1
            learners = second.children()
            assert learners
    finally:
        second.stop()
    # a clean stop stops the learner process too
    assert wait_for(lambda: all(process_gone(pid) for pid in learners)), learners

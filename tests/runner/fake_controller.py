"""A small controller speaking the step/fault protocol, served by a real uvicorn in a thread.

It lets the runner's tests exercise real HTTP and WebSocket traffic (keep-alive, refused connections,
restarts) without the learning controller: it answers a fixed valve pattern, walks through the modes
after a fault event (buffering -> adapting -> nominal, with a new policy id; optionally a rule flies the
adapting steps, and the reply names what flew) and records what it was sent.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import uvicorn
from fastapi import FastAPI, Header, HTTPException, WebSocket

KEY = "test-key"
VALVES = [1, 0, 0, 0, 0, 1]


@dataclass
class FakeState:
    """What the fake controller saw, shared across restarts of its server."""

    steps: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    buffer_steps: int = 20
    adapt_steps: int = 30
    fault_seen_at: int | None = None
    #: a rule that answers the adapting steps (policy_id null), as the twin adaptation's gate may choose
    rule: str | None = None
    #: send the step reply's ``flying`` (a newer controller's; the rule's name, else ``policy``)
    send_flying: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)

    def answer(self, message: dict[str, Any]) -> dict[str, Any]:
        with self.lock:
            self.steps.append(message)
            since = None if self.fault_seen_at is None else len(self.steps) - self.fault_seen_at
            if since is None or since >= self.buffer_steps + self.adapt_steps:
                mode = "nominal"
            elif since < self.buffer_steps:
                mode = "buffering"
            else:
                mode = "adapting"
            policy: int | None = 2 if since is not None and since >= self.buffer_steps else 1
            rule = self.rule if mode == "adapting" else None
            if rule is not None:
                policy = None
            reply: dict[str, Any] = {"seq": message["seq"], "valves": VALVES, "policy_id": policy}
            reply["mode"] = mode
            if self.send_flying:
                reply["flying"] = rule or "policy"
            return reply


def make_app(state: FakeState) -> FastAPI:
    app = FastAPI()

    def check(key: str | None) -> None:
        if key != KEY:
            raise HTTPException(status_code=401, detail="missing or wrong API key")

    @app.post("/v1/plants/{plant_id}/step")
    def step(
        plant_id: str, body: dict[str, Any], x_api_key: str | None = Header(default=None)
    ) -> dict[str, Any]:
        check(x_api_key)
        return state.answer({**body, "plant_id": plant_id})

    @app.post("/v1/plants/{plant_id}/faults", status_code=202)
    def fault(
        plant_id: str, body: dict[str, Any], x_api_key: str | None = Header(default=None)
    ) -> dict[str, Any]:
        check(x_api_key)
        with state.lock:
            known = [f for f in state.faults if f["event_id"] == body["event_id"]]
            if not known:
                state.faults.append({**body, "plant_id": plant_id})
                state.fault_seen_at = len(state.steps)
            adaptation = 1 + [f["event_id"] for f in state.faults].index(body["event_id"])
        return {"plant_id": plant_id, "event_id": body["event_id"], "adaptation_id": adaptation}

    @app.websocket("/v1/plants/{plant_id}/stream")
    async def stream(websocket: WebSocket, plant_id: str) -> None:
        if websocket.headers.get("x-api-key") != KEY:
            await websocket.close(code=1008)
            return
        await websocket.accept()
        while True:
            message = await websocket.receive_json()
            await websocket.send_json(state.answer({**message, "plant_id": plant_id}))

    return app


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class FakeServer:
    """A uvicorn server of the fake app in a thread; can be stopped and started again on its port."""

    def __init__(self, state: FakeState | None = None) -> None:
        self.state = state or FakeState()
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        config = uvicorn.Config(
            make_app(self.state),
            host="127.0.0.1",
            port=self.port,
            log_level="warning",
            ws="websockets-sansio",
            timeout_graceful_shutdown=1,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, daemon=True)
        self._thread.start()
        while not self._server.started:
            if not self._thread.is_alive():
                raise RuntimeError("fake controller did not start")
            time.sleep(0.01)

    def stop(self) -> None:
        assert self._server is not None and self._thread is not None
        self._server.should_exit = True
        self._thread.join(timeout=10)

"""The simulator process's access to the controller: the HTTP client, the step channels and their errors.

* :class:`ControllerClient`: one keep-alive HTTP connection for steps, fault events and snapshots.
* A step channel (:class:`StepChannel`) sends one step message and returns the answer:
  :class:`HttpStepChannel` (keep-alive POSTs through the client) or :class:`WebSocketStepChannel`
  (``/v1/plants/{plant_id}/stream``, one message each way per step).

Errors: a transient failure -- a timeout, a refused or reset connection, a 5xx -- raises
:class:`ControllerUnavailableError` (``timed_out`` says whether the deadline passed); a client error (401,
403, another 4xx) raises :class:`ControllerRejectedError`, which retrying cannot help. Retrying, backoff and
the fallback are the caller's (:mod:`simulator.flight`). No logging here.
"""

from __future__ import annotations

import json
from typing import Any, Literal, Protocol

import httpx

from simulator.protocol import API_KEY_HEADER

Transport = Literal["http", "ws"]


class RunnerError(RuntimeError):
    """The run cannot go on (not a transient controller outage)."""


class ControllerRejectedError(RunnerError):
    """The controller answered with a client error (bad key, bad message): retrying cannot help."""

    def __init__(self, status: int, detail: Any, what: str) -> None:
        hint = " (check the API key: --api-key or FTC_API_KEY)" if status in (401, 403) else ""
        super().__init__(f"controller rejected {what}: HTTP {status}: {detail}{hint}")
        self.status = status
        self.detail = detail


class ControllerUnavailableError(Exception):
    """No usable answer within the deadline (timeout, connection refused or reset, 5xx)."""

    def __init__(self, message: str, timed_out: bool = False) -> None:
        super().__init__(message)
        self.timed_out = timed_out


# --------------------------------------------------------------------------------------------- transport


class StepChannel(Protocol):
    """Sends one step message and returns the controller's answer (a dict with ``valves``)."""

    def step(self, message: dict[str, Any]) -> dict[str, Any]: ...

    def reset(self) -> None: ...

    def close(self) -> None: ...


class ControllerClient:
    """HTTP access to the controller: steps, fault events and snapshots (one keep-alive connection)."""

    def __init__(self, base_url: str, api_key: str | None, timeout_s: float = 2.0) -> None:
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.timeout_s = timeout_s
        self._client = self._new_client()

    def _new_client(self) -> httpx.Client:
        headers = {API_KEY_HEADER: self.api_key} if self.api_key else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=httpx.Timeout(self.timeout_s))

    def reset(self) -> None:
        """Drop the connection; the next request opens a fresh one."""
        self._client.close()
        self._client = self._new_client()

    def close(self) -> None:
        """Close the connection."""
        self._client.close()

    def request(self, method: str, path: str, what: str, **kwargs: Any) -> Any:
        """One request; transient failures raise :class:`ControllerUnavailableError`."""
        try:
            response = self._client.request(method, path, **kwargs)
        except httpx.HTTPError as exc:  # timeouts, refused and reset connections, protocol errors
            timed_out = isinstance(exc, httpx.TimeoutException)
            raise ControllerUnavailableError(f"{what}: {type(exc).__name__}: {exc}", timed_out) from exc
        if response.status_code >= 500:
            raise ControllerUnavailableError(f"{what}: HTTP {response.status_code}")
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise ControllerRejectedError(response.status_code, detail, what)
        return response.json()

    def step(self, plant_id: str, message: dict[str, Any]) -> dict[str, Any]:
        """``POST /v1/plants/{plant_id}/step``."""
        return self.request("POST", f"/v1/plants/{plant_id}/step", f"step {message['seq']}", json=message)

    def post_fault(self, plant_id: str, event_id: str, diagnosis: dict[str, Any] | None) -> dict[str, Any]:
        """``POST /v1/plants/{plant_id}/faults``; returns ``{plant_id, event_id, adaptation_id}``."""
        body: dict[str, Any] = {"event_id": event_id}
        if diagnosis is not None:
            body["diagnosis"] = diagnosis
        return self.request("POST", f"/v1/plants/{plant_id}/faults", f"fault event {event_id}", json=body)

    def plant(self, plant_id: str) -> dict[str, Any]:
        """``GET /v1/plants/{plant_id}``: the controller's snapshot of the plant."""
        return self.request("GET", f"/v1/plants/{plant_id}", f"plant {plant_id}")

    def adaptation(self, adaptation_id: int) -> dict[str, Any]:
        """``GET /v1/adaptations/{id}``: scores, choice, fine-tuning progress and outcome."""
        return self.request("GET", f"/v1/adaptations/{adaptation_id}", f"adaptation {adaptation_id}")

    def policies(self) -> Any:
        """``GET /v1/policies``."""
        return self.request("GET", "/v1/policies", "policies")


class HttpStepChannel:
    """Steps as keep-alive POSTs."""

    def __init__(self, client: ControllerClient, plant_id: str) -> None:
        self.client = client
        self.plant_id = plant_id

    def step(self, message: dict[str, Any]) -> dict[str, Any]:
        return self.client.step(self.plant_id, message)

    def reset(self) -> None:
        self.client.reset()

    def close(self) -> None:
        """The client is shared with the fault events; its owner closes it."""


class WebSocketStepChannel:
    """Steps over ``/v1/plants/{plant_id}/stream`` (one message each way per step)."""

    def __init__(self, base_url: str, plant_id: str, api_key: str | None, deadline_s: float) -> None:
        scheme, rest = base_url.rstrip("/").split("://", 1)
        self.url = f"{'wss' if scheme == 'https' else 'ws'}://{rest}/v1/plants/{plant_id}/stream"
        self.api_key = api_key
        self.deadline_s = deadline_s
        self._connection: Any = None

    def _connect(self) -> Any:
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        headers = {API_KEY_HEADER: self.api_key} if self.api_key else None
        try:
            connection = connect(
                self.url, additional_headers=headers, open_timeout=self.deadline_s, close_timeout=0.5
            )
            # entered as a context manager (websockets >= 17 warns otherwise); reset() closes it
            return connection.__enter__()
        except InvalidStatus as exc:
            status = exc.response.status_code
            if 400 <= status < 500:
                raise ControllerRejectedError(
                    status, (exc.response.body or b"").decode(errors="replace"), "stream"
                ) from exc
            raise ControllerUnavailableError(f"stream: HTTP {status}") from exc
        except (OSError, TimeoutError) as exc:
            raise ControllerUnavailableError(f"stream: {type(exc).__name__}: {exc}") from exc

    def step(self, message: dict[str, Any]) -> dict[str, Any]:
        from websockets.exceptions import WebSocketException

        if self._connection is None:
            self._connection = self._connect()
        try:
            self._connection.send(json.dumps(message))
            while True:
                answer = json.loads(self._connection.recv(timeout=self.deadline_s))
                if "error" in answer and "valves" not in answer:
                    error = (
                        answer["error"] if isinstance(answer["error"], dict) else {"detail": answer["error"]}
                    )
                    status = int(error.get("status", 400))
                    raise ControllerRejectedError(status, error.get("detail"), f"step {message['seq']}")
                if answer.get("seq") == message["seq"]:
                    return answer
                # an answer to an earlier, timed-out step: skip it
        except (WebSocketException, OSError, TimeoutError) as exc:
            self.reset()
            timed_out = isinstance(exc, TimeoutError)
            raise ControllerUnavailableError(
                f"step {message['seq']}: {type(exc).__name__}: {exc}", timed_out
            ) from exc

    def reset(self) -> None:
        if self._connection is not None:
            try:
                self._connection.close()
            except Exception:  # noqa: BLE001 - closing a broken socket may fail in many ways
                pass
            self._connection = None

    def close(self) -> None:
        self.reset()

"""The simulator process: plays the plant against a running controller, step by step.

The simulator owns the loop (as in RLlib's client-server setups). Each step it sends the measurement --
the post-step tank levels and the fuel supplied over the last step -- to
``POST /v1/plants/{plant_id}/step`` (or over the WebSocket ``/v1/plants/{plant_id}/stream``), applies the
valves that come back, and steps :class:`simulator.env.FuelTanksEnv`. It also plays the scenario: faults
are injected into the plant at their step and, separately, the diagnosis event is posted to
``/v1/plants/{plant_id}/faults`` after its delay.

Robustness (what an operator relies on):

* A step that gets no answer within ``deadline_s`` -- a timeout, a refused connection, a 5xx -- applies
  the safe fallback command (all valves closed), is counted, and the runner reconnects with exponential
  backoff. While the controller is away, realtime runs keep their pace on the fallback; as-fast-as-possible
  runs wait for each reconnection attempt, so the plant does not race through the scenario unattended.
  A controller restart therefore does not end the run. A connection error is retried once at once with a
  fresh connection (the step's ``seq`` is the idempotency key, so a retry cannot double-apply).
* Diagnosis events that cannot be delivered stay pending and are retried on later steps; their
  ``event_id`` makes the retry safe.
* Authentication or validation failures (401, 403, 4xx) are not transient: the run stops with
  :class:`ControllerRejectedError` naming the answer.

Episode protocol: the first message of an episode carries the reset levels and ``supplied = 0``; after
the step that ends an episode (``terminated`` or ``truncated``) the runner sends one more message with the
final levels and the flag set, so that the controller sees the last transition's outcome; that answer's
valves are not applied. A fault, once injected, stays in the plant across resets.

Sensor noise (the scenario's ``sensor_noise``): the controller is sent the levels as the sensors read them
(true levels plus noise, see :class:`simulator.env.FuelTanksEnv`); the telemetry records both the readings
and the true levels, and each episode's reset levels, so that every transition can be rebuilt from it.

Diagnoses: a one-component diagnosis goes out as ``{kind, tanks, magnitude}`` (what every controller
version accepts), a diagnosis of several components as ``{"components": [...]}``.

Pacing: ``realtime = F`` runs one step every ``dt / F`` wall-clock seconds (1 = one step per simulated
second); 0 runs as fast as the controller answers.

Library code: this module logs and never prints; :mod:`service.commands.simulate` prints.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import httpx
import numpy as np

from simulator.backoff import Backoff
from simulator.env import FuelTanksEnv
from simulator.faults import Fault
from simulator.plant import N_TANKS, NOMINAL_PARAMS
from simulator.protocol import API_KEY_HEADER, FINAL_ADAPTATION_STATUSES
from simulator.scenario import FaultEvent, Scenario
from simulator.telemetry import StepRecord, TelemetryWriter

logger = logging.getLogger(__name__)

FALLBACK_VALVES: tuple[int, ...] = (0,) * N_TANKS
Transport = Literal["http", "ws"]
#: Adaptation states after which the controller is done with a fault.
ADAPTATION_FINAL_STATUSES = FINAL_ADAPTATION_STATUSES
#: Steps between polls of the adaptation's state while the run waits for it to finish.
ADAPTATION_POLL_STEPS = 100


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


@dataclass(frozen=True)
class RunnerConfig:
    """How the runner talks to the controller.

    :param controller_url: base URL, such as ``http://127.0.0.1:8000``.
    :param api_key: value of the ``X-API-Key`` header (None sends none).
    :param transport: ``http`` (keep-alive POSTs) or ``ws`` (the stream WebSocket).
    :param realtime: pace factor; 0 = as fast as the controller answers.
    :param deadline_s: how long a step waits for its answer before the fallback applies.
    :param backoff_initial_s: first wait before reconnecting after a failure; doubles each failure.
    :param backoff_max_s: the longest wait between reconnection attempts.
    """

    controller_url: str
    api_key: str | None = None
    transport: Transport = "http"
    realtime: float = 0.0
    deadline_s: float = 2.0
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0

    def __post_init__(self) -> None:
        if self.transport not in ("http", "ws"):
            raise ValueError(f"transport: expected 'http' or 'ws', got {self.transport!r}")
        if self.realtime < 0:
            raise ValueError(f"realtime: must be >= 0, got {self.realtime}")
        if self.deadline_s <= 0:
            raise ValueError(f"deadline_s: must be > 0, got {self.deadline_s}")
        if not self.controller_url.startswith(("http://", "https://")):
            raise ValueError(
                f"controller URL must start with http:// or https://, got {self.controller_url!r}"
            )


@dataclass
class EpisodeSummary:
    """Return of one episode, and where it lies relative to the fault."""

    episode: int
    first_step: int
    steps: int
    episode_return: float
    phase: Literal["before fault", "fault onset", "after fault"]
    fallback_steps: int
    final_mode: str

    @property
    def last_step(self) -> int:
        """Run step of the episode's last step."""
        return self.first_step + self.steps - 1


@dataclass
class PlantRunResult:
    """Everything one plant's run produced."""

    plant_id: str
    records: list[StepRecord] = field(default_factory=list)
    episodes: list[EpisodeSummary] = field(default_factory=list)
    fallback_steps: int = 0
    reconnects: int = 0
    fault_steps: list[int] = field(default_factory=list)
    diagnosis_steps: list[int] = field(default_factory=list)
    adaptation_ids: list[int] = field(default_factory=list)
    adaptation_done_step: int | None = None
    #: The controller's record of each adaptation (``GET /v1/adaptations/{id}``) at the end of the run,
    #: identification included; those the controller could not give are missing.
    adaptations: dict[int, dict[str, Any]] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """Plant steps played."""
        return len(self.records)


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


# --------------------------------------------------------------------------------------------- the run


def diagnosis_payload(fault: Fault | None) -> dict[str, Any] | None:
    """The protocol's diagnosis, or None for 'unknown'.

    One component: ``{kind, tanks, magnitude}``; several: ``{"components": [{kind, tanks, magnitude},
    ...]}``.

    :raises ValueError: for a fault without components (the nominal plant is no diagnosis)
    """
    if fault is None:
        return None
    if not fault.components:
        raise ValueError(f"fault {fault.name!r}: a diagnosis names at least one fault component")
    components = [
        {"kind": c.kind, "tanks": list(c.tanks), "magnitude": float(c.magnitude)} for c in fault.components
    ]
    if len(components) == 1:
        return components[0]
    return {"components": components}


@dataclass
class _PendingDiagnosis:
    step: int
    event_id: str
    diagnosis: dict[str, Any] | None


class PlantRunner:
    """Plays one plant of a scenario against the controller.

    :param scenario: the validated scenario.
    :param plant_id: the plant's id at the controller.
    :param config: transport, pacing and deadlines.
    :param seed: seed of the plant's first reset (the scenario seed plus the plant's index by default).
    :param telemetry: where each step is written (optional; shared between plants).
    :param stop: set it to end the run early (after the current step).
    :param on_step: called with each record (progress display).
    """

    def __init__(
        self,
        scenario: Scenario,
        plant_id: str,
        config: RunnerConfig,
        *,
        seed: int | None = None,
        telemetry: TelemetryWriter | None = None,
        stop: threading.Event | None = None,
        on_step: Callable[[StepRecord], None] | None = None,
    ) -> None:
        self.scenario = scenario
        self.plant_id = plant_id
        self.config = config
        self.seed = scenario.seed if seed is None else seed
        self.telemetry = telemetry
        self.stop = stop or threading.Event()
        self.on_step = on_step
        self.log = logging.LoggerAdapter(logger, {"plant_id": plant_id})
        self.client = ControllerClient(config.controller_url, config.api_key, timeout_s=config.deadline_s)
        self.channel: StepChannel
        if config.transport == "ws":
            self.channel = WebSocketStepChannel(
                config.controller_url, plant_id, config.api_key, config.deadline_s
            )
        else:
            self.channel = HttpStepChannel(self.client, plant_id)
        self.result = PlantRunResult(plant_id=plant_id)
        self._run_token = uuid.uuid4().hex[:12]
        self._pending: list[_PendingDiagnosis] = []
        self._adaptations_unsupported = False
        self._backoff = Backoff(config.backoff_initial_s, config.backoff_max_s)
        self._next_attempt = 0.0
        self._failing = False
        # seq never decreases within a plant's stream, across runs too: start at the run's start time in
        # microseconds, so a second run of the same plant id against the same controller continues in order.
        self._seq = time.time_ns() // 1000

    # ------------------------------------------------------------------ talking to the controller

    def _exchange(self, message: dict[str, Any]) -> tuple[dict[str, Any] | None, float | None]:
        """Send one step; None when the controller did not answer usefully (the caller falls back)."""
        now = time.monotonic()
        if self._failing and now < self._next_attempt:
            if self.config.realtime > 0:
                return None, None  # keep the plant's pace; try again once the backoff has passed
            time.sleep(self._next_attempt - now)
        started = time.monotonic()
        for attempt in range(2):
            try:
                answer = self.channel.step(message)
            except ControllerUnavailableError as exc:
                elapsed = time.monotonic() - started
                if attempt == 0 and not exc.timed_out and elapsed < self.config.deadline_s / 2:
                    self.channel.reset()  # a stale keep-alive connection: one fresh try within the deadline
                    continue
                self._note_failure(str(exc))
                return None, None
            break
        latency_ms = (time.monotonic() - started) * 1e3
        valves = answer.get("valves")
        if not isinstance(valves, list) or len(valves) != N_TANKS or any(v not in (0, 1) for v in valves):
            self._note_failure(f"step {message['seq']}: malformed valves {valves!r}")
            return None, None
        if self._failing:
            self._failing = False
            self._backoff.reset()
            self.result.reconnects += 1
            self.log.info("plant %s: controller answering again at seq %d", self.plant_id, message["seq"])
        return answer, latency_ms

    def _note_failure(self, reason: str) -> None:
        if not self._failing:
            self.log.warning(
                "plant %s: controller unavailable (%s); applying the safe fallback", self.plant_id, reason
            )
        else:
            self.log.debug("plant %s: still unavailable (%s)", self.plant_id, reason)
        self._failing = True
        self.channel.reset()
        self._next_attempt = time.monotonic() + self._backoff.next_delay()

    def _deliver_diagnoses(self, step: int) -> None:
        """Post every due diagnosis event; those that fail stay pending (the event_id makes retries safe)."""
        if self._failing:
            return
        for pending in list(self._pending):
            if pending.step > step:
                continue
            try:
                answer = self.client.post_fault(self.plant_id, pending.event_id, pending.diagnosis)
            except ControllerUnavailableError as exc:
                self.log.warning(
                    "plant %s: diagnosis %s not delivered yet (%s)", self.plant_id, pending.event_id, exc
                )
                return
            self._pending.remove(pending)
            adaptation_id = int(answer["adaptation_id"])
            self.result.diagnosis_steps.append(step)
            if adaptation_id not in self.result.adaptation_ids:
                self.result.adaptation_ids.append(adaptation_id)
            self.log.info(
                "plant %s: diagnosis %s sent at step %d -> adaptation %d",
                self.plant_id,
                pending.event_id,
                step,
                adaptation_id,
            )

    def _adaptation_finished(self) -> bool:
        """Whether the controller reports the latest adaptation in a final state (completed, failed, ...).

        Covers adaptations whose mode changes the step answers do not show (a known fault's policy reused
        at once). A controller without the adaptations route (or an unreachable one) just says no.
        """
        if not self.result.adaptation_ids or self._adaptations_unsupported:
            return False
        try:
            adaptation = self.client.adaptation(self.result.adaptation_ids[-1])
        except ControllerRejectedError:
            self._adaptations_unsupported = True
            return False
        except ControllerUnavailableError:
            return False
        return str(adaptation.get("status")) in ADAPTATION_FINAL_STATUSES

    def _fetch_adaptations(self) -> None:
        """Keep the controller's final record of each adaptation in the result (best effort)."""
        for adaptation_id in self.result.adaptation_ids:
            if self._adaptations_unsupported:
                return
            try:
                self.result.adaptations[adaptation_id] = self.client.adaptation(adaptation_id)
            except ControllerRejectedError:
                self._adaptations_unsupported = True
            except ControllerUnavailableError as exc:
                self.log.warning(
                    "plant %s: adaptation %d not fetched (%s)", self.plant_id, adaptation_id, exc
                )

    def _message(
        self,
        episode: int,
        levels: np.ndarray,
        supplied: float,
        terminated: bool = False,
        truncated: bool = False,
    ) -> dict[str, Any]:
        message = {
            "seq": self._seq,
            "episode": episode,
            "levels": [min(max(float(x), 0.0), 1.0) for x in levels],
            "supplied": max(float(supplied), 0.0),
            "terminated": terminated,
            "truncated": truncated,
        }
        self._seq += 1
        return message

    # ------------------------------------------------------------------ the loop

    def run(self) -> PlantRunResult:
        """Play the scenario to its end; returns the result (also kept in ``self.result``)."""
        try:
            return self._run()
        finally:
            self.channel.close()
            self.client.close()

    def _run(self) -> PlantRunResult:
        scenario = self.scenario
        env = FuelTanksEnv(sensor_noise=scenario.sensor_noise)
        options: dict[str, Any] = {}
        if scenario.initial_levels is not None:
            options["levels"] = list(scenario.initial_levels)
        levels, reset_info = env.reset(seed=self.seed, options=options or None)
        at_step: dict[int, list[tuple[int, FaultEvent]]] = {}
        at_episode: dict[int, list[tuple[int, FaultEvent]]] = {}
        for index, event in enumerate(scenario.events):
            if event.step is not None:
                at_step.setdefault(event.step, []).append((index, event))
            else:
                at_episode.setdefault(int(event.episode or 0), []).append((index, event))
        active_fault: Fault | None = None
        diagnosed = False
        episode, t, supplied = 0, 0, 0.0
        episode_return, episode_fallbacks = 0.0, 0
        episode_start_fault = False
        seen_adapting = False
        stop_after_episode: int | None = None
        pace = scenario_realtime(self)
        period = NOMINAL_PARAMS.dt / pace if pace > 0 else 0.0
        started = time.monotonic()
        step = 0
        known = False  # the controller has answered a step of this plant
        limit = scenario.step_limit
        mode = "nominal"
        self.log.info(
            "plant %s: run %s starts (%s, seed %d)",
            self.plant_id,
            scenario.name,
            self.config.transport,
            self.seed,
        )
        while not self.stop.is_set():
            if limit is not None and step >= limit:
                break
            due_events = at_step.get(step, []) + (at_episode.get(episode, []) if t == 0 else [])
            for index, event in due_events:
                active_fault = event.resolved_fault()
                env.inject_fault(active_fault)
                self.result.fault_steps.append(step)
                self.log.info(
                    "plant %s: fault %s injected at step %d", self.plant_id, active_fault.name, step
                )
                delay = event.diagnosis_delay()
                if delay is not None:
                    self._pending.append(
                        _PendingDiagnosis(
                            step=step + delay,
                            event_id=f"{scenario.name}-{self.plant_id}-{index}-{self._run_token}",
                            diagnosis=diagnosis_payload(event.diagnosed_fault()),
                        )
                    )
            if t == 0:
                episode_start_fault = active_fault is not None
            if self._pending and known:
                # (only once the controller has answered a step: before that it does not know the plant,
                # and a fault event naming it would be refused; a diagnosis due earlier waits for it)
                before = len(self.result.diagnosis_steps)
                self._deliver_diagnoses(step)
                diagnosed = diagnosed or len(self.result.diagnosis_steps) > before

            answer, latency_ms = self._exchange(self._message(episode, levels, supplied))
            if answer is None:
                valves = FALLBACK_VALVES
                policy_id: int | None = None
                fallback = True
                self.result.fallback_steps += 1
                episode_fallbacks += 1
            else:
                known = True
                valves = tuple(int(v) for v in answer["valves"])
                policy_id = answer.get("policy_id")
                mode = str(answer.get("mode", "nominal"))
                fallback = False
                if mode != "nominal" and diagnosed:
                    seen_adapting = True
                finished = seen_adapting and mode == "nominal"
                if not finished and diagnosed and step % ADAPTATION_POLL_STEPS == 0:
                    finished = self._adaptation_finished()
                if finished and self.result.adaptation_done_step is None:
                    self.result.adaptation_done_step = step
                    self.log.info("plant %s: adaptation finished at step %d", self.plant_id, step)
                    if scenario.after_adaptation is not None:
                        stop_after_episode = episode + scenario.after_adaptation.episodes

            reset_levels = tuple(float(x) for x in levels) if t == 0 else None
            reset_true = tuple(float(x) for x in reset_info["true_levels"]) if t == 0 else None
            levels, reward, terminated, truncated, info = env.step(np.asarray(valves, dtype=np.int8))
            components = {name: float(value) for name, value in info["components"].items()}
            supplied = float(info["supplied"])
            record = StepRecord(
                plant_id=self.plant_id,
                step=step,
                episode=episode,
                t=t,
                levels=tuple(float(x) for x in levels),
                valves=valves,
                reward=float(reward),
                components=components,
                supplied=supplied,
                terminated=bool(terminated),
                truncated=bool(truncated),
                mode="fallback" if fallback else mode,
                policy_id=policy_id,
                fault=active_fault.name if active_fault is not None else "",
                fault_active=active_fault is not None,
                diagnosed=diagnosed,
                fallback=fallback,
                latency_ms=latency_ms,
                true_levels=tuple(float(x) for x in info["true_levels"]),
                reset_levels=reset_levels,
                reset_true_levels=reset_true,
            )
            self.result.records.append(record)
            if self.telemetry is not None:
                self.telemetry.write(record)
            if self.on_step is not None:
                self.on_step(record)
            episode_return += float(reward)
            step += 1
            t += 1

            if terminated or truncated:
                # the episode's last transition: tell the controller, do not apply its answer
                self._exchange(self._message(episode, levels, supplied, bool(terminated), bool(truncated)))
                phase: Literal["before fault", "fault onset", "after fault"]
                if active_fault is None:
                    phase = "before fault"
                elif episode_start_fault:
                    phase = "after fault"
                else:
                    phase = "fault onset"
                self.result.episodes.append(
                    EpisodeSummary(
                        episode=episode,
                        first_step=step - t,
                        steps=t,
                        episode_return=episode_return,
                        phase=phase,
                        fallback_steps=episode_fallbacks,
                        final_mode=record.mode,
                    )
                )
                self.log.info(
                    "plant %s: episode %d ended after %d steps, return %.2f (%s)",
                    self.plant_id,
                    episode,
                    t,
                    episode_return,
                    phase,
                )
                if scenario.episodes is not None and episode + 1 >= scenario.episodes:
                    break
                if stop_after_episode is not None and episode >= stop_after_episode:
                    break
                episode += 1
                t, supplied, episode_return, episode_fallbacks = 0, 0.0, 0.0, 0
                levels, reset_info = env.reset(
                    options={"fault": active_fault} if active_fault is not None else None
                )

            if period > 0:
                pause = started + step * period - time.monotonic()
                if pause > 0:
                    self.stop.wait(pause)
        if self._pending and not self.stop.is_set():
            self._deliver_diagnoses(step)
        if not self.stop.is_set():
            self._fetch_adaptations()
        self.log.info(
            "plant %s: run ended after %d steps (%d on the fallback)",
            self.plant_id,
            step,
            self.result.fallback_steps,
        )
        return self.result


def scenario_realtime(runner: PlantRunner) -> float:
    """The pace factor in force: the scenario's, unless the runner's configuration sets one (> 0)."""
    if runner.config.realtime > 0 or runner.scenario.realtime is None:
        return runner.config.realtime
    return runner.scenario.realtime


def run_plants(
    scenario: Scenario,
    plant_ids: Sequence[str],
    config: RunnerConfig,
    *,
    telemetry: TelemetryWriter | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
    stop: threading.Event | None = None,
) -> list[PlantRunResult]:
    """Run several plants of one scenario at once, one thread each (plant ``i`` is seeded ``seed + i``).

    :raises RunnerError: the first error any plant's thread raised (the other plants are stopped).
    """
    if not plant_ids:
        raise ValueError("plant_ids: give at least one plant id")
    if len(set(plant_ids)) != len(plant_ids):
        raise ValueError(f"plant_ids: must be distinct, got {list(plant_ids)}")
    stop = stop or threading.Event()
    runners = [
        PlantRunner(
            scenario,
            plant_id,
            config,
            seed=scenario.seed + index,
            telemetry=telemetry,
            stop=stop,
            on_step=on_step,
        )
        for index, plant_id in enumerate(plant_ids)
    ]
    if len(runners) == 1:
        return [runners[0].run()]
    errors: list[BaseException] = []

    def play(runner: PlantRunner) -> None:
        try:
            runner.run()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller below
            errors.append(exc)
            stop.set()

    threads = [
        threading.Thread(target=play, args=(runner,), name=f"plant-{runner.plant_id}", daemon=True)
        for runner in runners
    ]
    for thread in threads:
        thread.start()
    try:
        for thread in threads:
            thread.join()
    except KeyboardInterrupt:
        stop.set()
        for thread in threads:
            thread.join()
        raise
    if errors:
        raise errors[0]
    return [runner.result for runner in runners]


PHASES = ("before fault", "right after fault", "after adaptation")


@dataclass(frozen=True)
class PhaseSummary:
    """Whole episodes of one phase of the run: how many, their mean return and mean reward per step."""

    episodes: int
    steps: int
    mean_return: float | None
    mean_reward: float | None


def phase_summary(result: PlantRunResult) -> dict[str, PhaseSummary]:
    """The run's finished episodes in three phases, for the before/after story.

    * ``before fault``: episodes that ended before the first fault;
    * ``right after fault``: episodes with the fault that ended before the adaptation finished (flown by
      the extant policy while buffering and ranking, then by the chosen one while it is fine-tuned);
    * ``after adaptation``: episodes that started after the adaptation finished (the consolidated policy).

    An episode during which the adaptation finished belongs to neither of the last two. Comparing whole
    episodes matters: the reward falls as the tanks drain, so part-episodes are not comparable.
    """
    fault = result.fault_steps[0] if result.fault_steps else None
    done = result.adaptation_done_step
    groups: dict[str, list[EpisodeSummary]] = {phase: [] for phase in PHASES}
    for episode in result.episodes:
        if fault is None or episode.last_step < fault:
            groups["before fault"].append(episode)
        elif done is None or episode.last_step < done:
            groups["right after fault"].append(episode)
        elif episode.first_step >= done:
            groups["after adaptation"].append(episode)
    rewards = np.array([record.reward for record in result.records])
    summary = {}
    for phase, episodes in groups.items():
        steps = sum(e.steps for e in episodes)
        total = sum(float(rewards[e.first_step : e.last_step + 1].sum()) for e in episodes)
        summary[phase] = PhaseSummary(
            episodes=len(episodes),
            steps=steps,
            mean_return=float(np.mean([e.episode_return for e in episodes])) if episodes else None,
            mean_reward=total / steps if steps else None,
        )
    return summary

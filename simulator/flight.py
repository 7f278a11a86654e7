"""One plant's flight against the controller: the step loop of the simulator process.

:class:`PlantRunner` plays one plant of a scenario: each step it injects the faults due, delivers the
diagnoses due, exchanges the measurement for the valves (or applies :data:`FALLBACK_VALVES` when no
usable answer came within the deadline), steps :class:`simulator.env.FuelTanksEnv`, records the step, and
at an episode's end sends the final message and resets the plant. Retries, backoff and reconnection are
here; the transports are in :mod:`simulator.controller_client`, the result types in
:mod:`simulator.results`. The behaviour an operator relies on (robustness, episode protocol, diagnoses,
pacing) is described in :mod:`simulator.runner`, which also runs several plants at once.

A diagnosis is delivered only once the controller has answered one of the plant's steps (before that it
does not know the plant and would refuse a fault event naming it); one due earlier waits for that answer.

Library code: logs under the ``simulator.runner`` logger (the simulator process's, as before the split)
and never prints.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from simulator.backoff import Backoff
from simulator.controller_client import (
    ControllerClient,
    ControllerRejectedError,
    ControllerUnavailableError,
    HttpStepChannel,
    StepChannel,
    Transport,
    WebSocketStepChannel,
)
from simulator.env import FuelTanksEnv
from simulator.faults import Fault
from simulator.plant import N_TANKS, NOMINAL_PARAMS
from simulator.protocol import FINAL_ADAPTATION_STATUSES
from simulator.results import EpisodeSummary, PlantRunResult
from simulator.scenario import FaultEvent, Scenario
from simulator.telemetry import StepRecord, TelemetryWriter, flying_of

#: The simulator process's logger (its records keep the name they had before the loop left runner.py).
logger = logging.getLogger("simulator.runner")

FALLBACK_VALVES: tuple[int, ...] = (0,) * N_TANKS
#: Adaptation states after which the controller is done with a fault.
ADAPTATION_FINAL_STATUSES = FINAL_ADAPTATION_STATUSES
#: Steps between polls of the adaptation's state while the run waits for it to finish.
ADAPTATION_POLL_STEPS = 100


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


@dataclass(frozen=True)
class _FaultSchedule:
    """The scenario's fault events by the run step, or the episode (at its first step), they are due at."""

    at_step: dict[int, list[tuple[int, FaultEvent]]]
    at_episode: dict[int, list[tuple[int, FaultEvent]]]

    @classmethod
    def of(cls, events: Sequence[FaultEvent]) -> _FaultSchedule:
        """Index the events (each kept with its position in the scenario, part of its event id)."""
        at_step: dict[int, list[tuple[int, FaultEvent]]] = {}
        at_episode: dict[int, list[tuple[int, FaultEvent]]] = {}
        for index, event in enumerate(events):
            if event.step is not None:
                at_step.setdefault(event.step, []).append((index, event))
            else:
                at_episode.setdefault(int(event.episode or 0), []).append((index, event))
        return cls(at_step, at_episode)

    def due(self, step: int, episode: int, t: int) -> list[tuple[int, FaultEvent]]:
        """The events due at run step ``step`` (step ``t`` of ``episode``): by step, then by episode."""
        return self.at_step.get(step, []) + (self.at_episode.get(episode, []) if t == 0 else [])


@dataclass
class _Flight:
    """Where one plant's run stands between two steps (the loop's state)."""

    #: The levels the sensors read after the last step (or the reset), sent as the next measurement.
    levels: np.ndarray
    #: The true levels of the episode's reset (recorded with its first step).
    reset_true_levels: np.ndarray
    step: int = 0
    episode: int = 0
    #: Step within the episode.
    t: int = 0
    #: Fuel supplied over the last step (0 at an episode's start).
    supplied: float = 0.0
    episode_return: float = 0.0
    episode_fallbacks: int = 0
    #: Whether a fault was in the plant when the episode started.
    episode_start_fault: bool = False
    active_fault: Fault | None = None
    #: Whether a diagnosis has been delivered.
    diagnosed: bool = False
    #: Whether the controller has answered a step of this plant.
    known: bool = False
    #: Whether a mode other than nominal was seen after the diagnosis.
    seen_adapting: bool = False
    #: The run ends after this episode (set when the adaptation finishes, with ``after_adaptation``).
    stop_after_episode: int | None = None


@dataclass(frozen=True)
class _Command:
    """What the step applies: the controller's answer, or the safe fallback (its mode ``fallback``)."""

    valves: tuple[int, ...]
    policy_id: int | None
    mode: str
    latency_ms: float | None
    fallback: bool = False
    #: what chose the valves (:func:`simulator.telemetry.flying_of`)
    flying: str = ""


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
        """The loop: faults due, diagnoses due, one exchange, one plant step, the episode's end, the pace."""
        scenario = self.scenario
        env = FuelTanksEnv(sensor_noise=scenario.sensor_noise)
        options: dict[str, Any] = {}
        if scenario.initial_levels is not None:
            options["levels"] = list(scenario.initial_levels)
        levels, reset_info = env.reset(seed=self.seed, options=options or None)
        flight = _Flight(levels=levels, reset_true_levels=reset_info["true_levels"])
        schedule = _FaultSchedule.of(scenario.events)
        pace = scenario_realtime(self)
        period = NOMINAL_PARAMS.dt / pace if pace > 0 else 0.0
        started = time.monotonic()
        self.log.info(
            "plant %s: run %s starts (%s, seed %d)",
            self.plant_id,
            scenario.name,
            self.config.transport,
            self.seed,
        )
        while not self.stop.is_set():
            if scenario.step_limit is not None and flight.step >= scenario.step_limit:
                break
            self._inject_due_faults(env, schedule, flight)
            if flight.t == 0:
                flight.episode_start_fault = flight.active_fault is not None
            if self._pending and flight.known:
                # (only once the controller has answered a step: before that it does not know the plant,
                # and a fault event naming it would be refused; a diagnosis due earlier waits for it)
                before = len(self.result.diagnosis_steps)
                self._deliver_diagnoses(flight.step)
                flight.diagnosed = flight.diagnosed or len(self.result.diagnosis_steps) > before
            command = self._command(flight)
            record = self._play_step(env, flight, command)
            if record.terminated or record.truncated:
                if self._end_episode(env, flight, record):
                    break
            if period > 0:
                pause = started + flight.step * period - time.monotonic()
                if pause > 0:
                    self.stop.wait(pause)
        if self._pending and not self.stop.is_set():
            self._deliver_diagnoses(flight.step)
        if not self.stop.is_set():
            self._fetch_adaptations()
        self.log.info(
            "plant %s: run ended after %d steps (%d on the fallback)",
            self.plant_id,
            flight.step,
            self.result.fallback_steps,
        )
        return self.result

    def _inject_due_faults(self, env: FuelTanksEnv, schedule: _FaultSchedule, flight: _Flight) -> None:
        """Inject the faults due at this step (or at this episode's start); queue each one's diagnosis."""
        for index, event in schedule.due(flight.step, flight.episode, flight.t):
            flight.active_fault = event.resolved_fault()
            env.inject_fault(flight.active_fault)
            self.result.fault_steps.append(flight.step)
            self.log.info(
                "plant %s: fault %s injected at step %d", self.plant_id, flight.active_fault.name, flight.step
            )
            delay = event.diagnosis_delay()
            if delay is not None:
                self._pending.append(
                    _PendingDiagnosis(
                        step=flight.step + delay,
                        event_id=f"{self.scenario.name}-{self.plant_id}-{index}-{self._run_token}",
                        diagnosis=diagnosis_payload(event.diagnosed_fault()),
                    )
                )

    def _command(self, flight: _Flight) -> _Command:
        """Send the measurement; the controller's valves, or the safe fallback when it did not answer."""
        answer, latency_ms = self._exchange(self._message(flight.episode, flight.levels, flight.supplied))
        if answer is None:
            self.result.fallback_steps += 1
            flight.episode_fallbacks += 1
            return _Command(
                FALLBACK_VALVES,
                None,
                mode="fallback",
                latency_ms=latency_ms,
                fallback=True,
                flying=flying_of(None, None, fallback=True),
            )
        flight.known = True
        mode = str(answer.get("mode", "nominal"))
        self._follow_adaptation(flight, mode)
        policy_id = answer.get("policy_id")
        return _Command(
            valves=tuple(int(v) for v in answer["valves"]),
            policy_id=policy_id,
            mode=mode,
            latency_ms=latency_ms,
            flying=flying_of(answer.get("flying"), policy_id, fallback=False),
        )

    def _follow_adaptation(self, flight: _Flight, mode: str) -> None:
        """Note the step at which the adaptation after a diagnosis finished (its mode back to nominal, or
        its record final); with ``after_adaptation`` the run then ends after that many more episodes."""
        if mode != "nominal" and flight.diagnosed:
            flight.seen_adapting = True
        finished = flight.seen_adapting and mode == "nominal"
        if not finished and flight.diagnosed and flight.step % ADAPTATION_POLL_STEPS == 0:
            finished = self._adaptation_finished()
        if finished and self.result.adaptation_done_step is None:
            self.result.adaptation_done_step = flight.step
            self.log.info("plant %s: adaptation finished at step %d", self.plant_id, flight.step)
            if self.scenario.after_adaptation is not None:
                flight.stop_after_episode = flight.episode + self.scenario.after_adaptation.episodes

    def _play_step(self, env: FuelTanksEnv, flight: _Flight, command: _Command) -> StepRecord:
        """Apply the valves to the plant, record the step (result, telemetry, ``on_step``) and advance."""
        reset_levels = tuple(float(x) for x in flight.levels) if flight.t == 0 else None
        reset_true = tuple(float(x) for x in flight.reset_true_levels) if flight.t == 0 else None
        levels, reward, terminated, truncated, info = env.step(np.asarray(command.valves, dtype=np.int8))
        flight.levels = levels
        flight.supplied = float(info["supplied"])
        active_fault = flight.active_fault
        record = StepRecord(
            plant_id=self.plant_id,
            step=flight.step,
            episode=flight.episode,
            t=flight.t,
            levels=tuple(float(x) for x in levels),
            valves=command.valves,
            reward=float(reward),
            components={name: float(value) for name, value in info["components"].items()},
            supplied=flight.supplied,
            terminated=bool(terminated),
            truncated=bool(truncated),
            mode=command.mode,
            policy_id=command.policy_id,
            flying=command.flying,
            fault=active_fault.name if active_fault is not None else "",
            fault_active=active_fault is not None,
            diagnosed=flight.diagnosed,
            fallback=command.fallback,
            latency_ms=command.latency_ms,
            true_levels=tuple(float(x) for x in info["true_levels"]),
            reset_levels=reset_levels,
            reset_true_levels=reset_true,
        )
        self.result.records.append(record)
        if self.telemetry is not None:
            self.telemetry.write(record)
        if self.on_step is not None:
            self.on_step(record)
        flight.episode_return += float(reward)
        flight.step += 1
        flight.t += 1
        return record

    def _end_episode(self, env: FuelTanksEnv, flight: _Flight, last: StepRecord) -> bool:
        """Close the episode that ``last`` ended: tell the controller, summarise it, then reset the plant.

        :returns: True when the run is over (the scenario's episodes played, or those after the adaptation).
        """
        # the episode's last transition: tell the controller, do not apply its answer
        self._exchange(
            self._message(flight.episode, flight.levels, flight.supplied, last.terminated, last.truncated)
        )
        phase: Literal["before fault", "fault onset", "after fault"]
        if flight.active_fault is None:
            phase = "before fault"
        elif flight.episode_start_fault:
            phase = "after fault"
        else:
            phase = "fault onset"
        self.result.episodes.append(
            EpisodeSummary(
                episode=flight.episode,
                first_step=flight.step - flight.t,
                steps=flight.t,
                episode_return=flight.episode_return,
                phase=phase,
                fallback_steps=flight.episode_fallbacks,
                final_mode=last.mode,
            )
        )
        self.log.info(
            "plant %s: episode %d ended after %d steps, return %.2f (%s)",
            self.plant_id,
            flight.episode,
            flight.t,
            flight.episode_return,
            phase,
        )
        if self.scenario.episodes is not None and flight.episode + 1 >= self.scenario.episodes:
            return True
        if flight.stop_after_episode is not None and flight.episode >= flight.stop_after_episode:
            return True
        flight.episode += 1
        flight.t, flight.supplied, flight.episode_return, flight.episode_fallbacks = 0, 0.0, 0.0, 0
        fault = flight.active_fault
        flight.levels, reset_info = env.reset(options={"fault": fault} if fault is not None else None)
        flight.reset_true_levels = reset_info["true_levels"]
        return False


def scenario_realtime(runner: PlantRunner) -> float:
    """The pace factor in force: the scenario's, unless the runner's configuration sets one (> 0)."""
    if runner.config.realtime > 0 or runner.scenario.realtime is None:
        return runner.config.realtime
    return runner.scenario.realtime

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
  ``event_id`` makes the retry safe. A diagnosis due before the controller has answered the plant's first
  step waits for that answer (until then the controller does not know the plant).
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

Where the parts live: this module runs the plants of a scenario at once (:func:`run_plants`, one thread
each); :mod:`simulator.flight` plays one plant (:class:`PlantRunner`, :class:`RunnerConfig`);
:mod:`simulator.controller_client` holds the HTTP and WebSocket transports and their errors;
:mod:`simulator.results` the results and :func:`phase_summary`. Every public name of those is importable
from here too, as before the split.

Library code: this module logs and never prints; :mod:`service.commands.simulate` prints.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

from simulator.controller_client import (
    ControllerClient,
    ControllerRejectedError,
    ControllerUnavailableError,
    HttpStepChannel,
    RunnerError,
    StepChannel,
    Transport,
    WebSocketStepChannel,
)
from simulator.flight import (
    ADAPTATION_FINAL_STATUSES,
    ADAPTATION_POLL_STEPS,
    FALLBACK_VALVES,
    PlantRunner,
    RunnerConfig,
    diagnosis_payload,
    scenario_realtime,
)
from simulator.results import PHASES, EpisodeSummary, PhaseSummary, PlantRunResult, phase_summary
from simulator.scenario import Scenario
from simulator.telemetry import StepRecord, TelemetryWriter

__all__ = [
    "ADAPTATION_FINAL_STATUSES",
    "ADAPTATION_POLL_STEPS",
    "FALLBACK_VALVES",
    "PHASES",
    "ControllerClient",
    "ControllerRejectedError",
    "ControllerUnavailableError",
    "EpisodeSummary",
    "HttpStepChannel",
    "PhaseSummary",
    "PlantRunResult",
    "PlantRunner",
    "RunnerConfig",
    "RunnerError",
    "StepChannel",
    "Transport",
    "WebSocketStepChannel",
    "diagnosis_payload",
    "phase_summary",
    "run_plants",
    "scenario_realtime",
]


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

"""Tests of service.control (the plant state machine, the hub, the pipeline); helpers shared by them.

:class:`PlantLoop` plays the real plant (FuelTanksEnv) against a controller object with the runner's episode
protocol (reset levels with ``supplied = 0`` first; one extra message with the final levels and the flag
after an episode ends, whose answer is not applied), so the tests exercise what a live plant sends.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from service.control.adaptation import FINAL_STATUSES
from service.control.plant import PlantController, StepReply, StepRequest
from service.rl.training import PPO_CONFIG, make_ppo
from simulator.env import FuelTanksEnv
from simulator.faults import CATALOGUE
from simulator.protocol import AdaptationStatus

ROLLOUT = int(PPO_CONFIG["rollout_steps"])
#: N, the transitions a test hub buffers after a fault event
BUFFER = 100
LEAK_0 = CATALOGUE[9]  # leak in tank 0, 0.005 m^3/s: the test library holds a policy for it
LEAK_1 = CATALOGUE[10]  # leak in tank 1
LEAK_4 = CATALOGUE[11]  # leak in tank 4
PUMP_1 = CATALOGUE[13]


def new_plant_id() -> str:
    """A fresh plant id (the tests of a module share one database)."""
    return f"plant-{uuid.uuid4().hex[:8]}"


def library_model(seed: int) -> Any:
    """A PPO of the one configuration (untrained, seeded): real weights, cheap to make."""
    return make_ppo(FuelTanksEnv(), seed=seed)


@dataclass
class PlantLoop:
    """A FuelTanksEnv driven by a controller, step after step."""

    controller: PlantController
    seed: int = 0
    fault: Any = None
    sensor_noise: float = 0.0  # standard deviation of the level sensors (m) the controller reads
    seq: int = 0
    episode: int = 0
    replies: list[StepReply] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.env = FuelTanksEnv(fault=self.fault, sensor_noise=self.sensor_noise)
        self.levels, _ = self.env.reset(seed=self.seed)
        self.supplied = 0.0

    def _send(self, terminated: bool = False, truncated: bool = False) -> StepReply:
        reply = self.controller.step(
            StepRequest(
                seq=self.seq,
                episode=self.episode,
                levels=tuple(float(x) for x in self.levels),
                supplied=self.supplied,
                terminated=terminated,
                truncated=truncated,
            )
        )
        self.seq += 1
        return reply

    def run(self, steps: int) -> list[StepReply]:
        """Play ``steps`` plant steps; returns the replies whose valves were applied."""
        applied = []
        for _ in range(steps):
            reply = self._send()
            applied.append(reply)
            self.levels, reward, terminated, truncated, info = self.env.step(np.asarray(reply.valves))
            self.supplied = float(info["supplied"])
            self.rewards.append(float(reward))
            if terminated or truncated:
                self._send(bool(terminated), bool(truncated))
                self.episode += 1
                # a fault, once injected, stays in the plant across resets (as in simulator.runner)
                options = {"fault": self.fault} if self.fault is not None else None
                self.levels, _ = self.env.reset(options=options)
                self.supplied = 0.0
        self.replies.extend(applied)
        return applied

    def inject(self, spec: Any) -> None:
        """An abrupt fault in the plant from now on (the controller is told separately)."""
        self.fault = self.env.inject_fault(spec)


def modes(replies: list[StepReply]) -> list[str]:
    """The run-length sequence of modes in ``replies`` (e.g. ['nominal', 'buffering', 'adapting'])."""
    sequence: list[str] = []
    for reply in replies:
        if not sequence or sequence[-1] != reply.mode.value:
            sequence.append(reply.mode.value)
    return sequence


def leak_fault(controller: PlantController, seed: int = 4) -> tuple[PlantLoop, int]:
    """A plant loop that flies 3 nominal steps, then has LEAK_1 injected and diagnosed (a fault event):
    the loop and the adaptation's id."""
    loop = PlantLoop(controller, seed=seed)
    loop.run(3)
    loop.inject(LEAK_1)
    return loop, controller.fault_event("leak", LEAK_1.to_dict())


def fly_the_fault(
    loop: PlantLoop, *, timeout_s: float, pause_s: float = 0.005,
    observe: Callable[[StepReply, float], None] | None = None,
) -> list[StepReply]:
    """Outside lockstep: fly ``loop``'s plant one step at a time through its controller's adaptation
    until what the gate chose flies (the adaptation ``adapting``, the plant's mode too) or the adaptation
    completed under it (interim steps, flown while a rehearsal ran, may spend the whole budget); the
    replies.

    ``observe(reply, seconds)`` sees each reply and how long its step took. Every step is followed by a
    ``pause_s`` sleep: identification, ranking and the gates run in this process, in the adaptation's
    worker thread, and a loop stepping flat out takes the interpreter (and a core) from them (in the
    rehearsal test on a loaded 2-core machine they took 2-3 times as long). Fails, saying where the
    adaptation stands, when it ends otherwise (failed, superseded) or ``timeout_s`` passes first. Returns
    once the transition is complete: the adaptation's state is set under the plant's lock just before its
    record is queued, so a ``hub.flush()`` right after the state changed could miss that write.
    """
    controller = loop.controller
    adaptation = controller._adaptation
    if adaptation is None:
        pytest.fail(f"no adaptation to fly through (mode {controller.mode.value})")
    started = time.monotonic()
    replies: list[StepReply] = []
    while adaptation.state not in (AdaptationStatus.ADAPTING, AdaptationStatus.COMPLETED):
        waited = time.monotonic() - started
        if adaptation.state in FINAL_STATUSES or waited > timeout_s:
            where = (f"ended {adaptation.state}" if adaptation.state in FINAL_STATUSES
                     else f"was still {adaptation.state} after {waited:.0f} s")
            pytest.fail(f"the adaptation {where} (mode {controller.mode.value}, {len(replies)} steps flown; "
                        f"rehearsal {adaptation.rehearsal})")
        step_started = time.perf_counter()
        reply = loop.run(1)[0]
        took = time.perf_counter() - step_started
        replies.append(reply)
        if observe is not None:
            observe(reply, took)
        time.sleep(pause_s)
    with controller._lock:  # (what set the state has released it: the record's write is queued)
        pass
    return replies

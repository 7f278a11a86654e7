"""F-matrix learning runs computed by the controller itself: a lockstep hub flying a simulated plant.

This is the ``sb3`` engine's executor of the runs that go through the adaptation pipeline (``buffer``,
``finetune`` and ``vanilla``): a :class:`~service.control.hub.ControllerHub` in lockstep, on a temporary
SQLite library holding the extant policy and the run's start, answers every step of one
:class:`~simulator.env.FuelTanksEnv` with the target fault, with the simulator's episode protocol (reset
levels with ``supplied = 0`` first; after an episode ends one more message with the final levels and
the flag, whose answer is not applied). The fault is present from the first step; the fault event,
with the true fault as its diagnosis, comes after it (a controller knows a plant once it has answered one
of its steps, and refuses a fault event naming a plant it does not know), so the run's curves start at
the second step, the first one the adaptation answers; the hub's ranking takes the run's start whatever
the scores (:attr:`~service.control.hub.ControllerHub.pick`). So a run is exactly what the service does
after a fault event, on the same seed (``settings.seed``; see :mod:`service.control.pipeline`), and the
curves are the plant's own rewards (equation 4 with the true fault), step by step from the event.
With sensor noise the plant's level sensors read with ``config.sensor_noise`` (the controller sees and
buffers the readings; the rewards are the true levels') and the controller's settings assume it.
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from library_store import LibraryStore
from library_store.migrate import upgrade
from service.control.hub import ControllerHub
from service.control.plant import PlantController, StepRequest
from service.experiments.protocol import EXTANT
from service.experiments.runs import COMPONENTS, ExperimentConfig, Run
from service.settings import Settings
from simulator.env import FuelTanksEnv
from simulator.faults import parse_fault

#: The fault event's id in every run.
EVENT_ID = "experiment"
#: The plant's id in every run.
PLANT_ID = "experiment-plant"
#: Checkpoints are not needed in a run that never restarts: one period longer than any budget.
_NO_CHECKPOINTS = 10**9


class PlantFlight:
    """One simulated plant with the target fault, flown by a plant controller step by step.

    Records, per applied step, the plant's reward and its components and whether the episode ended
    there, in the layout of the F-matrix's curves.
    """

    def __init__(self, controller: PlantController, target: Any, seed: int,
                 sensor_noise: float = 0.0) -> None:
        self.controller = controller
        self.fault = parse_fault(target)
        self.env = FuelTanksEnv(fault=self.fault, sensor_noise=sensor_noise)  # the controller sees readings
        self.levels, _ = self.env.reset(seed=int(seed))
        self.supplied = 0.0
        self.seq = 0
        self.episode = 0
        self.reward: list[float] = []
        self.components: dict[str, list[float]] = {name: [] for name in COMPONENTS}
        self.episode_end: list[bool] = []

    def _send(self, terminated: bool = False, truncated: bool = False) -> list[int]:
        reply = self.controller.step(StepRequest(
            seq=self.seq, episode=self.episode, levels=tuple(float(x) for x in self.levels),
            supplied=self.supplied, terminated=terminated, truncated=truncated,
        ))
        self.seq += 1
        return reply.valves

    def fly(self, steps: int) -> None:
        """Apply the controller's answer for ``steps`` plant steps."""
        for _ in range(steps):
            valves = self._send()
            self.levels, reward, terminated, truncated, info = self.env.step(np.asarray(valves))
            self.supplied = float(info["supplied"])
            self.reward.append(float(reward))
            for name in COMPONENTS:
                self.components[name].append(float(info["components"][name]))
            ended = bool(terminated or truncated)
            self.episode_end.append(ended)
            if ended:
                self._send(bool(terminated), bool(truncated))
                self.episode += 1
                self.levels, _ = self.env.reset(options={"fault": self.fault})
                self.supplied = 0.0

    def forget(self) -> None:
        """Drop what was recorded so far (the curves start from here)."""
        self.reward.clear()
        self.episode_end.clear()
        for values in self.components.values():
            values.clear()

    def measure(self) -> None:
        """Send the current levels without applying the answer: completes the last transition (a run
        that stops here, like the buffer run, needs its last command's outcome measured)."""
        self._send()

    def curves(self) -> dict[str, np.ndarray]:
        out = {"reward": np.asarray(self.reward, dtype=np.float32)}
        for name in COMPONENTS:
            out[name] = np.asarray(self.components[name], dtype=np.float32)
        out["episode_end"] = np.asarray(self.episode_end, dtype=bool)
        out["n_envs"] = np.array(1)
        return out


def _library(directory: Path, policies: Mapping[str, bytes], names: list[str]) -> LibraryStore:
    url = f"sqlite:///{directory / 'library.db'}"
    upgrade(url)
    store = LibraryStore.open(url)
    for name in names:
        fault = "nominal" if name == EXTANT else parse_fault(name)
        store.add_policy(policies[name], name=name, fault=fault, load_check=False)
    return store


def execute_live(run: Run, config: ExperimentConfig, policies: Mapping[str, bytes],
                 scorer: str = "seed-return") -> dict[str, np.ndarray]:
    """One ``buffer``, ``finetune`` or ``vanilla`` run through the controller (see the module docstring).

    ``vanilla`` is the pipeline whose pick is the extant policy; ``buffer`` stops when the buffer is
    full and returns its transitions (``buffer_*`` arrays) with the curves of those steps.
    """
    if run.kind not in ("buffer", "finetune", "vanilla"):
        raise ValueError(f"the controller computes buffer, finetune and vanilla runs, not {run.kind!r}")
    if config.plants != 1:
        raise ValueError("the controller flies one plant: the sb3 engine needs plants=1")
    start = EXTANT if run.kind in ("buffer", "vanilla") else run.start
    names = list(dict.fromkeys([EXTANT, start]))
    with tempfile.TemporaryDirectory(prefix="ftc-live-") as directory:
        store = _library(Path(directory), policies, names)
        settings = Settings(
            data_dir=Path(directory), buffer_steps=config.buffer_steps, finetune_steps=config.budget,
            checkpoint_every=_NO_CHECKPOINTS, lockstep=True, seed=run.seed, scorer=scorer,
            sensor_noise=config.sensor_noise,  # what its identification assumes: the plant's noise
        )
        hub = ControllerHub(store, settings, pick=start)
        try:
            controller = hub.get(PLANT_ID)
            flight = PlantFlight(controller, run.target, run.seed, config.sensor_noise)
            flight.fly(1)  # the plant's first step, under the extant policy's deterministic action
            flight.forget()
            controller.fault_event(EVENT_ID, parse_fault(run.target).to_dict())
            if run.kind == "buffer":
                flight.fly(config.buffer_steps)
                flight.measure()
                out = flight.curves()
                buffer = controller.buffered()
                if buffer is None or len(buffer) != config.buffer_steps:
                    raise RuntimeError("the controller's buffer did not fill in the buffer's steps")
                for key in ("levels", "valves", "rewards", "next_levels", "dones", "log_probs", "supplied"):
                    out[f"buffer_{key}"] = np.asarray(getattr(buffer, key), dtype=np.float64)
                return out
            flight.fly(config.span)
            flight.measure()  # the last fine-tuning step's outcome: the budget is spent, it consolidates
            hub.flush(timeout=60)
            return flight.curves()
        finally:
            hub.close()
            store.close()

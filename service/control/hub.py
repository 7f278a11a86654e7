"""The hub: every plant one controller process serves, the library and policy caches they share, the
learner process and the outbox.
"""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import Callable
from typing import Any

from library_store import serialization
from library_store.records import PolicyRecord
from library_store.store import LibraryStore
from service.control.adaptation import FINAL_STATUSES, stub_adaptation
from service.control.mpc_planner import MPCPlanner, PlannedMPC
from service.control.outbox import TRANSIENT_DB_ERRORS, IdRef, Outbox
from service.control.plant import WRITE_WAIT_S, PlantController, PlantLimitError, UnknownPlantError
from service.control.rehearsal_worker import RehearsalRunner
from service.rl.learner_process import LearnerProcess
from service.rl.online import BehaviourPolicy
from service.rl.training import PPO_CONFIG
from service.scheduling import resolve_helper_cpus
from service.settings import Settings

logger = logging.getLogger(__name__)

#: Interpreter switch interval of the serving process (Python's default is 5 ms). PPO updates run in the
#: learner process, but the serving process still does some work beside the steps (publishing the weights
#: of each update, writing checkpoints); with the default a step can wait a whole interval for such a
#: thread. Lowering it is process-wide and costs those threads a little throughput (more GIL hand-offs).
SWITCH_INTERVAL_S = 0.0005
#: Longest wait, at shutdown, for the learner process to stop (it finishes the update it is running).
LEARNER_JOIN_S = 10.0

class ControllerHub:
    """All the plants one controller process serves, the library they share, and its write outbox.

    :param store: the policy library (its schema at head)
    :param settings: buffer size N, fine-tuning budget, scorer, checkpoint period K, lockstep
    """

    def __init__(self, store: LibraryStore, settings: Settings, *, pick: str | None = None) -> None:
        from service.reuse.scorers import SCORERS

        if settings.untrusted_scorer not in SCORERS:
            raise ValueError(f"FTC_UNTRUSTED_SCORER names no scorer: {settings.untrusted_scorer!r} "
                             f"(known: {', '.join(sorted(SCORERS))})")
        self.store = store
        self.settings = settings
        #: the candidate (by library name) every ranking picks whatever the scores: the experiments
        #: fine-tune each candidate of a trial in its own run (None: the best score, as in service)
        self.pick: str | None = pick
        if not settings.lockstep and sys.getswitchinterval() > SWITCH_INTERVAL_S:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.outbox = Outbox(store)
        #: longest wait for a write whose id the controller wants to show (then it goes on provisionally)
        self.write_wait_s = WRITE_WAIT_S
        #: transitions per PPO update online (the one configuration's rollout size, on one stream)
        self.rollout_steps = int(PPO_CONFIG["rollout_steps"])
        self._lock = threading.RLock()
        self._plants: dict[str, PlantController] = {}
        self._actors: dict[int, BehaviourPolicy] = {}
        self._artifacts: dict[int, bytes] = {}
        self._scoring: dict[int, Any] = {}
        self._records: dict[int, PolicyRecord] = {}
        self._active_records: list[PolicyRecord] = []
        self._unknown_fault: Any = None
        self._learner: LearnerProcess | None = None
        self._planner: MPCPlanner | None = None
        #: the plants' rehearsals on the twin (``FTC_MAX_REHEARSALS`` at once; inline in lockstep)
        #: the CPUs the helper processes are kept on (``FTC_HELPER_CPUS``; service.scheduling)
        self.helper_cpus = resolve_helper_cpus(settings.helper_cpus)
        self.rehearsals = RehearsalRunner(settings.max_rehearsals, in_process=settings.lockstep,
                                          cpus=self.helper_cpus, policy=settings.background_scheduling)
        self._learner_lock = threading.Lock()
        self.nominal_policy_id: int | None = self._find_nominal()
        self.active_policies()  # remembered, so ranking and exact matches work while the database is away
        self._resume_plants()

    # ---------------------------------------------------------------------------------- database
    def _read(self, query: Callable[[LibraryStore], Any], default: Any = None) -> Any:
        """Run a read; when the database is unreachable, note it and return ``default``."""
        try:
            result = query(self.store)
        except TRANSIENT_DB_ERRORS as exc:
            logger.warning("library read failed (%s): going on from memory", type(exc).__name__)
            self.outbox.note_database(False)
            return default
        return result

    def database_ok(self) -> bool:
        """Whether the library database is reachable (reads and writes are getting through)."""
        if not self.outbox.database_ok():
            return False
        return True

    def pending_writes(self) -> int:
        """Library writes waiting in the outbox."""
        return self.outbox.pending()

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every queued library write is applied; True if done within ``timeout``."""
        return self.outbox.flush(timeout)

    # ------------------------------------------------------------------------------------ policies
    def _find_nominal(self) -> int | None:
        from library_store.fault_keys import canonical_fault

        nominal = canonical_fault("nominal")
        record = self._read(lambda store: store.find_policy_for_fault(nominal.key)) if nominal else None
        if record is None:
            logger.warning("the library holds no nominal policy: new plants answer with closed valves")
            return None
        self._records[record.id] = record
        try:
            self.actor_for(record.id)
        except TRANSIENT_DB_ERRORS:
            return None
        return record.id

    def policy_record(self, policy_id: int | None) -> PolicyRecord | None:
        """The library record of a policy (cached), None if unknown or unreachable."""
        if policy_id is None:
            return None
        if policy_id not in self._records:
            record = self._read(lambda store: store.get_policy(policy_id))
            if record is None:
                return None
            self._records[policy_id] = record
        return self._records[policy_id]

    def active_policies(self) -> list[PolicyRecord]:
        """The library's active policies (the last list read, while the database is away)."""
        records = self._read(lambda store: store.list_policies(status="active"))
        if records is not None:
            with self._lock:
                self._active_records = list(records)
                for record in records:
                    self._records[record.id] = record
        return list(self._active_records)

    def find_exact_policy(self, fault: Any) -> PolicyRecord | None:
        """The active policy learned for exactly ``fault`` (cached list while the database is away)."""
        key = fault.key
        record = self._read(lambda store: store.find_policy_for_fault(key), default=False)
        if record is False:
            matches = [r for r in self._active_records if r.fault_key == key]
            return matches[-1] if matches else None
        return record

    def _artifact(self, policy_id: int) -> bytes:
        with self._lock:
            content = self._artifacts.get(policy_id)
        if content is None:
            content = self.store.load_artifact(policy_id)  # sha256 checked
            with self._lock:
                self._artifacts[policy_id] = content
        return content

    def fresh_model(self, policy_id: int) -> Any:
        """A new PPO model of the policy (to be fine-tuned: never shared); from the cache when seen before."""
        content = self._artifact(policy_id)
        model = serialization.load_ppo(content)
        serialization.check_spaces(
            model.observation_space, model.action_space, self.store.expected_spaces, f"policy {policy_id}"
        )
        return model

    def scoring_policy(self, policy_id: int) -> Any:
        """The policy network of a library policy, for scoring (cached, read-only)."""
        with self._lock:
            model = self._scoring.get(policy_id)
        if model is None:
            model = self.fresh_model(policy_id)
            with self._lock:
                self._scoring[policy_id] = model
        return model.policy

    def actor_for(self, policy_id: int) -> BehaviourPolicy:
        """The shared behaviour copy answering for a library policy."""
        with self._lock:
            actor = self._actors.get(policy_id)
        if actor is None:
            actor = BehaviourPolicy(
                self.scoring_policy(policy_id), policy_id=policy_id, exact=self.settings.lockstep
            )
            with self._lock:
                self._actors[policy_id] = actor
        return actor

    def remember_actor(
        self, policy_id: int, actor: BehaviourPolicy, content: bytes, record: PolicyRecord
    ) -> None:
        """Cache a policy the controller itself consolidated (no need to read it back)."""
        with self._lock:
            self._actors[policy_id] = actor
            self._artifacts[policy_id] = content
            self._records[policy_id] = record

    def learner_process(self) -> LearnerProcess:
        """The learner process the plants' online fine-tuning shares: started on first use, and started
        again when it has died (the tuners it served have failed; see service.rl.learner_process)."""
        with self._learner_lock:
            if self._learner is None or not self._learner.alive:
                self._learner = LearnerProcess(name="ftc-learner", cpus=self.helper_cpus,
                                               policy=self.settings.background_scheduling)
            return self._learner

    def mpc_flight(self, mpc: Any) -> PlannedMPC | None:
        """A flight of ``mpc`` (a ModelPredictive a gate chose) through the MPC planner process, started on
        first use and again when it has died; None where MPC plans inline (lockstep, ``FTC_MPC_PLANNER``
        off). See :mod:`service.control.mpc_planner`."""
        planner = self.mpc_planner()
        if planner is None:
            return None
        return PlannedMPC(mpc, planner, tolerance=self.settings.mpc_plan_tolerance)

    def mpc_planner(self) -> MPCPlanner | None:
        """The MPC planner process (started now if it is not running; a twin fault event starts it, so its
        start-up overlaps buffering); None in lockstep, with ``FTC_MPC_PLANNER`` off, or no MPC allowed."""
        settings = self.settings
        if settings.lockstep or not settings.mpc_planner or settings.max_mpc_plants == 0:
            return None
        with self._learner_lock:
            if self._planner is None or not self._planner.alive:
                self._planner = MPCPlanner(cpus=self.helper_cpus)
            return self._planner

    # -------------------------------------------------------------------------------------- plants
    def _resume_plants(self) -> None:
        plants = self._read(lambda store: store.list_plants(), default=[])
        for plant in plants:
            actor = None
            if plant.active_policy_id is not None:
                try:
                    actor = self.actor_for(plant.active_policy_id)
                except Exception:  # noqa: BLE001 - a broken policy must not stop the other plants
                    logger.exception(
                        "plant %s: cannot load its active policy %d", plant.plant_id, plant.active_policy_id
                    )
            controller = PlantController(self, plant.plant_id, IdRef(plant.active_policy_id), actor)
            self._plants[plant.plant_id] = controller
            unfinished = [
                a for a in self._read(lambda store, p=plant.plant_id: store.list_adaptations(plant_id=p), [])
                if a.status not in FINAL_STATUSES
            ]
            for stale in unfinished[:-1]:
                stub = stub_adaptation(stale)
                controller._update_adaptation(
                    stub, status="interrupted", error="left unfinished by a restart"
                )
                controller._retire_checkpoints(stub, final=True)
            if unfinished:
                try:
                    controller._resume(unfinished[-1])
                except Exception as exc:  # noqa: BLE001
                    logger.exception(
                        "plant %s: cannot resume adaptation %d", plant.plant_id, unfinished[-1].id
                    )
                    controller._fail(controller._adaptation or stub_adaptation(unfinished[-1]), exc)

    def get(self, plant_id: str, create: bool = True) -> PlantController:
        """The controller of ``plant_id``; a new plant starts on the nominal policy (when ``create``).

        :raises UnknownPlantError: when the plant is unknown and ``create`` is False
        :raises PlantLimitError: when it is new and the controller already serves ``settings.max_plants``
        """
        with self._lock:
            controller = self._plants.get(plant_id)
            if controller is not None:
                return controller
            if not create:
                raise UnknownPlantError(plant_id)
            if len(self._plants) >= self.settings.max_plants:
                raise PlantLimitError(plant_id, self.settings.max_plants)
            nominal = self.nominal_policy_id
            actor = self._actors.get(nominal) if nominal is not None else None
            controller = PlantController(self, plant_id, IdRef(nominal), actor)
            self._plants[plant_id] = controller
        if nominal is not None:
            self.outbox.submit(
                f"new plant {plant_id}",
                lambda store: store.set_active_policy(plant_id, nominal)
                if store.get_active_policy(plant_id) is None else None,
            )
        return controller

    def plants(self) -> list[str]:
        """Every plant id this controller serves, sorted."""
        with self._lock:
            return sorted(self._plants)

    def mpc_plants(self) -> int:
        """Plants flying MPC now (``FTC_MAX_MPC_PLANTS`` caps them: each MPC step costs milliseconds)."""
        return sum(1 for controller in self.plant_controllers() if controller.flying == "mpc")

    def plant_controllers(self) -> list[PlantController]:
        """Every plant's controller, without taking the hub's lock (a copy of the dict's values, atomic in
        CPython): for the dashboard's reads, which must not wait on the step path's locks."""
        return list(self._plants.values())

    def close(self, timeout: float = 10.0) -> None:
        """Stop the plants' background work and flush the outbox (for up to ``timeout`` seconds)."""
        with self._lock:
            plants = list(self._plants.values())
        for controller in plants:
            controller.close()
        self.rehearsals.close()
        with self._learner_lock:
            learner, self._learner = self._learner, None
        if learner is not None:
            learner.stop(LEARNER_JOIN_S)  # what it was learning is dropped; checkpoints are in the library
        with self._learner_lock:
            planner, self._planner = self._planner, None
        if planner is not None:
            planner.stop()
        self.outbox.close(timeout)



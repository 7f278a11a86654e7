"""The per-plant controller state machine and the hub that serves many plants (transport-agnostic).

:class:`ControllerHub` keeps one :class:`PlantController` per ``plant_id``; the API (HTTP, WebSocket) drives
them: each answers control steps (:meth:`PlantController.step`) and takes fault-diagnosis events
(:meth:`PlantController.fault_event`). The narrative, with every case, is docs/protocol.md; the contract:

Modes (:class:`simulator.protocol.Mode`)::

    NOMINAL --fault event--> BUFFERING --N transitions--> IDENTIFYING --> RANKING --chosen--> ADAPTING
       ^                                                                                        |
       +---------------------- budget spent: fine-tuned policy consolidated --------------------+

* nominal, identifying, ranking and the consolidating steps fly the active (or chosen) policy's
  *deterministic* action; buffering and adapting *sample* it (the scorers and PPO need the
  log-probabilities of sampled actions). A buffered transition carries the fuel ``supplied`` over its step.
* identifying fits the fault's parameters to the buffer (:func:`service.reuse.identification.identify`,
  ``settings.sensor_noise``) and records them; when the fault family explains the data, the identified
  parameters replace the diagnosis's in the reward. A failed fit is recorded and ranking goes on.
* ranking scores the active library policies plus the extant one (``settings.scorer``) and records every
  score. A library policy for exactly the diagnosed fault flies and is fine-tuned at once (``exact-match``);
  its first N transitions are still identified, and a diagnosis the data contradict drops the match: the
  library is ranked on that buffer as for an unknown fault.
* adapting fine-tunes the chosen policy online (:class:`service.reuse.online.OnlineFineTuner`) for
  ``settings.finetune_steps`` transitions, checkpointing every ``settings.checkpoint_every`` updates, then
  consolidates it in one transaction (parent = the chosen policy; fault = the diagnosis, or the event's
  ``unknown`` fault when there was none or the data contradicted it). A new fault event supersedes a
  running adaptation.

Control never waits: steps run only a behaviour copy's network; PPO updates run in one learner process the
plants share (started by the first fault event; :mod:`service.reuse.learner_process`); identification,
ranking, loading, checkpoints and consolidation run in worker threads; every database write goes through
the :class:`Outbox` (retried with backoff while the database is away, so control goes on from memory).
``settings.lockstep`` runs all of it inside the step that triggers it: bit-reproducible runs.

Step protocol: each step carries the levels measured after the previous command and the fuel supplied
over it; the reward of that command is computed here (:mod:`simulator.reward`). A transition is formed only
between consecutive ``seq`` values of one episode; the same ``seq`` again returns the same reply, a lower
one raises :class:`SeqOutOfOrderError`. After the step that ends an episode, one more step carries the final
levels with ``terminated`` or ``truncated`` set; its answer is not applied.

Restart: every plant resumes its active policy; an adaptation that was adapting resumes from its last
checkpoint (same id, remaining budget), any other unfinished one restarts from buffering under its id.

Size: the plant's state machine and the hub that owns its caches, learner and outbox stay in one module
because they share the locks and the adaptation's state; splitting them is part of the adaptation pipeline
of issue 11.
"""

from __future__ import annotations

import itertools
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

from library_store import serialization
from library_store.records import AdaptationRecord, PolicyRecord
from library_store.store import LibraryStore
from service import metrics
from service.reuse import identification as fault_identification
from service.reuse.buffer import TransitionBuffer
from service.reuse.learner_process import LearnerProcess
from service.reuse.online import BehaviourPolicy, Decision, OnlineFineTuner, UpdateReport
from service.reuse.scorers import Candidate, get_scorer
from service.reuse.training import PPO_CONFIG, scale_reward
from service.settings import Settings
from service.telemetry_ring import TelemetryRing
from simulator.backoff import Backoff
from simulator.plant import NOMINAL_PARAMS, PlantParams
from simulator.protocol import FINAL_ADAPTATION_STATUSES, Mode
from simulator.reward import compute_reward_scalar

logger = logging.getLogger(__name__)

#: Errors that mean "the database is not reachable now" (retried by the outbox).
TRANSIENT_DB_ERRORS: tuple[type[BaseException], ...] = (
    OperationalError,
    InterfaceError,
    PoolTimeoutError,
    ConnectionError,
)
#: How long a fault event (or a consolidation) waits for the database to record it before going on with
#: a provisional id (the write stays queued).
WRITE_WAIT_S = 5.0
RECENT_STEPS = 100
#: Interpreter switch interval of the serving process (Python's default is 5 ms). PPO updates run in the
#: learner process, but the serving process still does some work beside the steps (publishing the weights
#: of each update, writing checkpoints); with the default a step can wait a whole interval for such a
#: thread. Lowering it is process-wide and costs those threads a little throughput (more GIL hand-offs).
SWITCH_INTERVAL_S = 0.0005
#: Longest wait, at shutdown, for the learner process to stop (it finishes the update it is running).
LEARNER_JOIN_S = 10.0
FINAL_STATUSES = FINAL_ADAPTATION_STATUSES
UNKNOWN_FAULT_NAME = "unknown"
CLOSED_VALVES = [0, 0, 0, 0, 0, 0]


@dataclass(frozen=True)
class StepRequest:
    """One measurement (already validated: 6 finite levels within [0, H], ``supplied`` finite >= 0)."""

    seq: int
    episode: int
    levels: tuple[float, ...]
    supplied: float
    terminated: bool = False
    truncated: bool = False


@dataclass(frozen=True)
class StepReply:
    """The valve command for a step, the policy that chose it and the plant's mode."""

    seq: int
    valves: list[int]
    policy_id: int | None
    mode: Mode


class SeqOutOfOrderError(ValueError):
    """A step's ``seq`` is lower than the last one answered (the field at fault is ``seq``)."""

    field = "seq"

    def __init__(self, seq: int, last: int) -> None:
        self.seq = seq
        self.last = last
        super().__init__(f"seq {seq} is lower than the last seq answered ({last}); seq must not go backwards")


class UnknownPlantError(LookupError):
    """No controller for that plant id (and the caller asked not to create one)."""

    def __init__(self, plant_id: str) -> None:
        self.plant_id = plant_id
        super().__init__(f"plant {plant_id!r} is not known to the controller")


class PlantLimitError(RuntimeError):
    """A new plant past ``settings.max_plants``: this controller serves no more plants."""

    def __init__(self, plant_id: str, limit: int) -> None:
        self.plant_id = plant_id
        self.limit = limit
        super().__init__(
            f"plant {plant_id!r} refused: this controller serves at most {limit} plants (FTC_MAX_PLANTS)"
        )


# ============================================================================================ outbox
class IdRef:
    """An id that the database assigns later: provisional (negative) until the outbox has written it."""

    _provisional = itertools.count(-1, -1)
    _lock = threading.Lock()

    def __init__(self, value: int | None = None) -> None:
        with IdRef._lock:
            self.provisional = next(IdRef._provisional)
        self.value = value

    @property
    def id(self) -> int:
        """The real id when known, else the provisional one."""
        return self.value if self.value is not None else self.provisional


class OutboxTicket:
    """One queued write; ``done`` is set once it has been applied (or has failed for good)."""

    def __init__(self, label: str, work: Callable[[LibraryStore], Any], key: str | None) -> None:
        self.label = label
        self.work = work
        self.key = key
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the write; True if it was applied or failed for good within ``timeout``."""
        return self.done.wait(timeout)


class Outbox:
    """Ordered, retried writes to the library, applied by one writer thread.

    A write that fails because the database is unreachable (:data:`TRANSIENT_DB_ERRORS`) stays at the head
    of the queue and is retried with exponential backoff; the writes behind it wait, so their order is
    kept. Any other error is logged and that write is dropped (it would fail again). Writes submitted with
    a ``key`` replace a still-queued write with the same key (used for checkpoints and progress, where only
    the latest matters), which bounds the queue during a long outage.

    :param store: the library
    :param retry_initial_s: first retry delay
    :param retry_max_s: longest retry delay
    """

    def __init__(
        self, store: LibraryStore, *, retry_initial_s: float = 0.1, retry_max_s: float = 2.0
    ) -> None:
        self.store = store
        self.retry_initial_s = retry_initial_s
        self.retry_max_s = retry_max_s
        self._queue: deque[OutboxTicket] = deque()
        self._current: OutboxTicket | None = None
        self._cond = threading.Condition()
        self._ok = True
        self._stopping = False
        metrics.DATABASE_UP.set(1)
        self._thread = threading.Thread(target=self._run, name="ftc-outbox", daemon=True)
        self._thread.start()

    def submit(
        self, label: str, work: Callable[[LibraryStore], Any], *, key: str | None = None
    ) -> OutboxTicket:
        """Queue ``work(store)``; returns its ticket (a queued write with the same ``key`` is replaced)."""
        with self._cond:
            if key is not None:
                for ticket in self._queue:
                    if ticket.key == key:
                        ticket.work, ticket.label = work, label
                        return ticket
            ticket = OutboxTicket(label, work, key)
            self._queue.append(ticket)
            metrics.PENDING_WRITES.set(self._pending_locked())
            self._cond.notify_all()
            return ticket

    def _pending_locked(self) -> int:
        return len(self._queue) + (1 if self._current is not None else 0)

    def pending(self) -> int:
        """Writes not yet applied."""
        with self._cond:
            return self._pending_locked()

    def database_ok(self) -> bool:
        """False while the last attempted write failed because the database was unreachable."""
        return self._ok

    def note_database(self, ok: bool) -> None:
        """Record what a read found about the database (a failed read marks it down until a write works)."""
        self._ok = ok
        metrics.DATABASE_UP.set(1 if ok else 0)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every queued write is applied; True if the queue emptied within ``timeout``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._pending_locked():
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def close(self, timeout: float = 10.0) -> None:
        """Flush for up to ``timeout`` seconds, then stop the writer (what is left is logged as lost)."""
        flushed = self.flush(timeout)
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join(timeout=max(1.0, self.retry_max_s * 2))
        if not flushed:
            logger.error("outbox closed with %d library writes not applied", self.pending())

    def _run(self) -> None:
        backoff = Backoff(self.retry_initial_s, self.retry_max_s)
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                ticket = self._queue.popleft()
                self._current = ticket
            try:
                ticket.result = ticket.work(self.store)
            except TRANSIENT_DB_ERRORS as exc:
                if self._ok:
                    logger.warning("library database unreachable (%s): writes are queued", type(exc).__name__)
                self.note_database(False)
                with self._cond:
                    self._queue.appendleft(ticket)
                    self._current = None
                    metrics.PENDING_WRITES.set(self._pending_locked())
                    self._cond.wait(backoff.next_delay())
                continue
            except Exception as exc:  # noqa: BLE001 - a write that can never succeed is dropped, loudly
                logger.exception("library write %r failed and is dropped", ticket.label)
                ticket.error = exc
            else:
                if not self._ok:
                    logger.info("library database reachable again: flushing %d queued writes", self.pending())
                self.note_database(True)
                backoff.reset()
            ticket.done.set()
            with self._cond:
                self._current = None
                metrics.PENDING_WRITES.set(self._pending_locked())
                self._cond.notify_all()


# ====================================================================================== plant state
@dataclass
class _Pending:
    """The last command sent, waiting for the measurement that shows its outcome."""

    seq: int
    episode: int
    levels: np.ndarray
    decision: Decision
    from_tuner: bool
    sampled: bool = True  # drawn from the policy's distribution (not its deterministic action)


@dataclass
class _Adaptation:
    """In-memory state of one adaptation (the database row mirrors it through the outbox)."""

    ref: IdRef
    event_id: str
    diagnosis: dict[str, Any] | None
    fault: Any  # simulator.faults.Fault | None
    reward_params: PlantParams
    token: int
    budget: int
    extant_policy_id: int | None
    levels: list[np.ndarray] = field(default_factory=list)
    valves: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    next_levels: list[np.ndarray] = field(default_factory=list)
    dones: list[float] = field(default_factory=list)
    log_probs: list[float] = field(default_factory=list)
    supplied: list[float] = field(default_factory=list)
    #: the identification's record (the adaptation's ``identification`` column), once identified
    identification: dict[str, Any] | None = None
    #: the data contradicted the diagnosis: the adaptation goes on as for an unknown fault
    diagnosis_rejected: bool = False
    #: exact match: still buffering the matched policy's transitions for the identification
    identify_pending: bool = False
    #: an identification job is running (exact match, while adapting)
    identifying: bool = False
    #: bumped when a tuner's fine-tuning is dropped: its checkpoints still queued are not written
    generation: int = 0
    scorer: str | None = None
    ranking: list[dict[str, Any]] | None = None
    chosen_policy_id: int | None = None
    tuner: OnlineFineTuner | None = None
    steps: int = 0
    steps_offset: int = 0  # fine-tuning steps done before a restart (resumed from a checkpoint)
    updates_offset: int = 0
    curve: list[dict[str, float]] = field(default_factory=list)
    finishing: bool = False
    restarts: int = 0
    checkpoint_ref: IdRef | None = None
    #: fine-tuning steps and updates of the checkpoint the library row links to (None: no checkpoint yet);
    #: set by the outbox's writer once that checkpoint is written, and carried by every progress write
    checkpoint_steps: int | None = None
    checkpoint_updates: int | None = None
    #: superseded or failed: it will never resume, so a checkpoint of it still queued is not written
    ended: bool = False

    @property
    def buffer_fill(self) -> int:
        return len(self.rewards)

    def buffer(self) -> TransitionBuffer:
        return TransitionBuffer.from_arrays(
            self.levels, self.valves, self.rewards, self.next_levels, self.dones, self.log_probs,
            supplied=self.supplied,
        )

    def record(
        self, levels: np.ndarray, valves: np.ndarray, reward: float, next_levels: np.ndarray, done: bool,
        log_prob: float, supplied: float,
    ) -> None:
        """Buffer one transition (``supplied``: the fuel delivered over its step, m^3)."""
        self.levels.append(levels)
        self.valves.append(valves.astype(np.float64))
        self.rewards.append(float(reward))
        self.next_levels.append(next_levels)
        self.dones.append(float(done))
        self.log_probs.append(log_prob)
        self.supplied.append(float(supplied))

    def progress(self) -> dict[str, Any]:
        """The adaptation's ``progress`` JSON (what a restart resumes from: budget, checkpoint figures)."""
        tuner = self.tuner
        progress = {
            "event_id": self.event_id,
            "diagnosis": self.diagnosis,
            "extant_policy_id": self.extant_policy_id,
            "budget": self.budget,
            "steps": self.steps_offset + self.steps,
            "updates": self.updates_offset + (tuner.updates if tuner else 0),
            "weights_version": tuner.version if tuner else 0,
            "dropped_transitions": tuner.dropped_transitions if tuner else 0,
            "restarts": self.restarts,
            "curve": list(self.curve),
        }
        if self.checkpoint_steps is not None:
            progress["checkpoint_steps"] = self.checkpoint_steps
            progress["checkpoint_updates"] = self.checkpoint_updates
        return progress


@dataclass(frozen=True)
class UnknownFault:
    """The library's record of a fault that was never diagnosed: one per fault event.

    Its key (``unknown:<plant_id>:<event_id>``) matches no catalogue or user fault, so a policy adapted to
    it is never taken for an exact match (nor for the nominal policy); it has no components.
    """

    plant_id: str
    event_id: str

    @property
    def name(self) -> str:
        return f"{UNKNOWN_FAULT_NAME}-{self.event_id}"

    @property
    def category(self) -> str:
        return UNKNOWN_FAULT_NAME

    @property
    def key(self) -> str:
        return f"{UNKNOWN_FAULT_NAME}:{self.plant_id}:{self.event_id}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "category": self.category, "index": None, "key": self.key, "components": [],
        }


def _fault_of(diagnosis: dict[str, Any] | None) -> Any:
    if diagnosis is None:
        return None
    from simulator.faults import parse_fault

    return parse_fault(diagnosis)


class PlantController:
    """The controller of one plant: answers steps, takes fault events, adapts. Thread-safe.

    Built by :class:`ControllerHub`; not meant to be constructed directly.
    """

    def __init__(
        self,
        hub: ControllerHub,
        plant_id: str,
        active_policy: IdRef,
        actor: BehaviourPolicy | None,
    ) -> None:
        self.hub = hub
        self.plant_id = plant_id
        self._lock = threading.RLock()
        self._events_lock = threading.Lock()
        self._mode = Mode.NOMINAL
        self._active_policy = active_policy
        self._actor = actor
        self._last_seq: int | None = None
        self._last_reply: StepReply | None = None
        self._pending: _Pending | None = None
        #: (reward, components) of the last steps
        self._recent: deque[tuple[float, dict[str, float]]] = deque(maxlen=RECENT_STEPS)
        self._reward_params: PlantParams = NOMINAL_PARAMS
        self._adaptation: _Adaptation | None = None
        self._events: dict[str, IdRef] = {}
        self._tokens = itertools.count(1)
        self.steps = 0
        #: the plant's recent steps, episode returns and marks (own lock; read by the dashboard)
        self.telemetry = TelemetryRing()
        #: (reward, components) of the transition the step in progress completed, if it completed one
        self._step_reward: tuple[float, dict[str, float]] | None = None
        self._set_mode(Mode.NOMINAL)

    # ----------------------------------------------------------------------------------- reading
    @property
    def mode(self) -> Mode:
        """The current mode."""
        return self._mode

    @property
    def active_policy_id(self) -> int | None:
        """The library id of the plant's active policy (None while a new one awaits the database)."""
        return self._active_policy.value

    @property
    def adaptation_id(self) -> int | None:
        """The running adaptation's id (provisional while the database is away), or None."""
        adaptation = self._adaptation
        return adaptation.ref.id if adaptation is not None else None

    def live_view(self) -> dict[str, Any]:
        """What the dashboard shows of the plant, read without the control step's lock.

        Each attribute is read once (an atomic reference read), so a step in progress is never waited
        for; the fields may straddle a step (a mode of one step beside a buffer fill of the next), which
        a view refreshed several times a second does not mind.
        """
        adaptation = self._adaptation
        tuner = adaptation.tuner if adaptation is not None else None
        finetune = None
        if adaptation is not None and tuner is not None:
            finetune = {
                "steps": adaptation.steps_offset + adaptation.steps,
                "budget": adaptation.budget,
                "updates": adaptation.updates_offset + tuner.updates,
            }
        return {
            "plant_id": self.plant_id,
            "mode": self._mode.value,
            "active_policy_id": self._active_policy.value,
            "adaptation_id": adaptation.ref.id if adaptation is not None else None,
            "buffer_fill": adaptation.buffer_fill if adaptation is not None else 0,
            "buffer_size": self.hub.settings.buffer_steps,
            "chosen_policy_id": adaptation.chosen_policy_id if adaptation is not None else None,
            "finetune": finetune,
            "steps": self.steps,
        }

    def snapshot(self) -> dict[str, Any]:
        """The plant's state as plain data (for ``GET /v1/plants/{plant_id}``)."""
        with self._lock:
            adaptation = self._adaptation
            recent: dict[str, float] = {}
            if self._recent:
                recent["reward"] = float(np.mean([reward for reward, _ in self._recent]))
                for name in self._recent[0][1]:
                    recent[name] = float(np.mean([float(parts[name]) for _, parts in self._recent]))
            finetune = None
            ranking = None
            buffer_fill = 0
            if adaptation is not None:
                buffer_fill = adaptation.buffer_fill
                ranking = [dict(entry) for entry in adaptation.ranking] if adaptation.ranking else None
                if adaptation.tuner is not None:
                    finetune = {
                        "steps": adaptation.steps_offset + adaptation.steps,
                        "budget": adaptation.budget,
                        "updates": adaptation.updates_offset + adaptation.tuner.updates,
                        "weights_version": adaptation.tuner.version,
                    }
            return {
                "plant_id": self.plant_id,
                "mode": self._mode.value,
                "active_policy_id": self._active_policy.value,
                "buffer_fill": buffer_fill,
                "buffer_size": self.hub.settings.buffer_steps,
                "adaptation_id": adaptation.ref.id if adaptation is not None else None,
                "ranking": ranking,
                "finetune": finetune,
                "recent_components": recent,
                "steps": self.steps,
            }

    # ------------------------------------------------------------------------------------ stepping
    def step(self, req: StepRequest) -> StepReply:
        """Answer one measurement with a valve command (see the module docstring for the protocol)."""
        started = time.perf_counter()
        with self._lock:
            if self._last_seq is not None:
                if req.seq == self._last_seq and self._last_reply is not None:
                    return self._last_reply
                if req.seq < self._last_seq:
                    raise SeqOutOfOrderError(req.seq, self._last_seq)
            levels = np.asarray(req.levels, dtype=np.float64)
            self._step_reward = None
            self._complete_transition(req, levels)
            reply = self._command(req, levels)
            self._last_seq, self._last_reply = req.seq, reply
            self.steps += 1
            rewarded = self._step_reward
            self.telemetry.record(
                req.seq, req.episode, req.levels, req.supplied, reply.valves, reply.policy_id, reply.mode,
                rewarded[0] if rewarded is not None else None, rewarded[1] if rewarded is not None else None,
                req.terminated or req.truncated,
            )
        metrics.STEPS.inc()
        metrics.STEP_LATENCY.observe(time.perf_counter() - started)
        return reply

    def _complete_transition(self, req: StepRequest, levels: np.ndarray) -> None:
        pending, self._pending = self._pending, None
        if pending is None or req.seq != pending.seq + 1 or req.episode != pending.episode:
            return
        valves = pending.decision.valves
        reward, components = compute_reward_scalar(
            req.levels, valves.tolist(), req.supplied, self._reward_params
        )
        self._recent.append((float(reward), components))  # plain floats; averaged when a snapshot asks
        self._step_reward = self._recent[-1]
        adaptation = self._adaptation
        if adaptation is None:
            return
        done = bool(req.terminated or req.truncated)
        if self._mode is Mode.BUFFERING and pending.sampled:
            # (a command given in nominal mode, just before the fault event, was not sampled: left out)
            adaptation.record(
                pending.levels, valves, reward, levels, done, pending.decision.log_prob, req.supplied
            )
            if adaptation.buffer_fill >= self.hub.settings.buffer_steps:
                self._start_ranking(adaptation)
        elif self._mode is Mode.ADAPTING and pending.from_tuner and adaptation.tuner is not None:
            if adaptation.finishing:
                return
            if adaptation.tuner.error is not None:
                # the learner failed (an update raised, or its process died): the adaptation fails and
                # the plant's active policy takes over from this step on
                logger.error(
                    "plant %s: adaptation %d failed: the PPO learner failed (%s)", self.plant_id,
                    adaptation.ref.id, adaptation.tuner.error,
                )
                self._fail(adaptation, RuntimeError(f"the PPO learner failed: {adaptation.tuner.error}"))
                return
            adaptation.steps += 1  # before observe: an update it triggers sees the step counted
            tuner = adaptation.tuner
            tuner.observe(
                pending.levels, pending.decision, scale_reward(reward), levels,
                bool(req.terminated), bool(req.truncated),
            )
            if adaptation.identify_pending:  # an exact match: its first N transitions are identified
                adaptation.record(
                    pending.levels, valves, reward, levels, done, pending.decision.log_prob, req.supplied
                )
                if adaptation.buffer_fill >= self.hub.settings.buffer_steps:
                    self._start_checking_diagnosis(adaptation)
                    if not self._current(adaptation) or adaptation.tuner is not tuner:
                        return  # (lockstep) the diagnosis was rejected: another policy adapts from now on
            if adaptation.steps_offset + adaptation.steps >= adaptation.budget:
                self._start_finish(adaptation)

    def _command(self, req: StepRequest, levels: np.ndarray) -> StepReply:
        adaptation = self._adaptation
        tuner = adaptation.tuner if adaptation is not None and self._mode is Mode.ADAPTING else None
        if tuner is not None and not adaptation.finishing:  # type: ignore[union-attr]
            decision, from_tuner, sampled = tuner.act(levels), True, True  # PPO learns from it
            policy_id = adaptation.chosen_policy_id  # type: ignore[union-attr]
        elif tuner is not None:
            decision, from_tuner, sampled = tuner.act(levels, deterministic=True, score=False), False, False
            policy_id = adaptation.chosen_policy_id  # type: ignore[union-attr]
        elif self._actor is not None:
            # sampled only while buffering (the scorers need the log-probabilities of sampled actions)
            sampled = self._mode is Mode.BUFFERING
            decision = self._actor.act(levels, deterministic=not sampled, score=sampled)
            from_tuner = False
            policy_id = self._active_policy.value
        else:
            return StepReply(req.seq, list(CLOSED_VALVES), None, self._mode)
        if not (req.terminated or req.truncated):
            self._pending = _Pending(req.seq, req.episode, levels, decision, from_tuner, sampled)
        return StepReply(req.seq, decision.valves.tolist(), policy_id, self._mode)

    def _set_mode(self, mode: Mode) -> None:
        if mode is not self._mode:
            self.telemetry.mark("mode", mode.value)
        self._mode = mode
        for each in Mode:
            metrics.PLANT_MODE.labels(plant_id=self.plant_id, mode=each.value).set(1 if each is mode else 0)

    # ----------------------------------------------------------------------------------- fault events
    def fault_event(self, event_id: str, diagnosis: dict[str, Any] | None) -> int:
        """Start an adaptation for a diagnosed (or unknown, ``diagnosis`` None) fault; returns its id.

        The same ``event_id`` again returns the same adaptation id and starts nothing. An adaptation that
        is running is superseded. Raises ``simulator.faults.FaultSpecError`` for a bad diagnosis.
        """
        fault = _fault_of(diagnosis)
        with self._events_lock:
            known = self._events.get(event_id)
            if known is not None:
                return known.id
            recorded = self.hub._read(lambda store: store.get_fault_event(self.plant_id, event_id))
            if recorded is not None and recorded.adaptation_id is not None:
                self._events[event_id] = IdRef(recorded.adaptation_id)
                return recorded.adaptation_id
            exact = self.hub.find_exact_policy(fault) if fault is not None else None
            with self._lock:
                ref = IdRef()
                self._events[event_id] = ref
                self._supersede()
                adaptation = _Adaptation(
                    ref=ref,
                    event_id=event_id,
                    diagnosis=diagnosis,
                    fault=fault,
                    reward_params=fault.apply() if fault is not None else NOMINAL_PARAMS,
                    token=next(self._tokens),
                    budget=self.hub.settings.finetune_steps,
                    extant_policy_id=self._active_policy.value,
                )
                self._reward_params = adaptation.reward_params
                self._adaptation = adaptation
                status = "ranking" if exact is not None else "buffering"
                scorer = "exact-match" if exact is not None else self.hub.settings.scorer
                adaptation.scorer = scorer
                ticket = self.hub.outbox.submit(
                    f"fault event {event_id} of {self.plant_id}",
                    self._create_adaptation_work(ref, event_id, diagnosis, status, scorer, adaptation),
                )
                metrics.ADAPTATIONS.labels(state="started").inc()
                self.telemetry.mark(
                    "diagnosis", fault.name if fault is not None else "unknown fault",
                    {"event_id": event_id, "diagnosis": diagnosis},
                )
                logger.info(
                    "plant %s: fault event %s (%s): %s", self.plant_id, event_id,
                    fault.name if fault is not None else "unknown fault", status,
                )
                self._begin(adaptation, exact)
        if not self.hub.settings.lockstep:
            # Start the shared learner process now, if it is not running: its start-up (a fresh
            # interpreter importing torch, seconds on a loaded machine) then overlaps buffering,
            # identification and ranking instead of delaying the first PPO update.
            self.hub.learner_process()
        ticket.wait(self.hub.write_wait_s)
        return ref.id

    def _begin(self, adaptation: _Adaptation, exact: PolicyRecord | None) -> None:
        """Reuse the policy of exactly the diagnosed fault (load it), or start buffering for a ranking."""
        if exact is not None:
            adaptation.scorer = "exact-match"
            adaptation.ranking = [{"policy_id": exact.id, "name": exact.name, "score": None}]
            adaptation.identify_pending = adaptation.identification is None
            self._set_mode(Mode.RANKING)
            self._launch(adaptation, lambda: self._prepare_tuner(adaptation, exact.id))
        elif self._actor is None:
            self._fail(
                adaptation,
                RuntimeError(
                    "the plant has no active policy to buffer transitions with and the library holds no "
                    "policy for this fault: train or import a nominal policy (`ftc train`)"
                ),
            )
        else:
            adaptation.scorer = self.hub.settings.scorer
            adaptation.ranking = None
            self._set_mode(Mode.BUFFERING)
            metrics.ADAPTATIONS.labels(state="buffering").inc()

    def _create_adaptation_work(
        self,
        ref: IdRef,
        event_id: str,
        diagnosis: dict[str, Any] | None,
        status: str,
        scorer: str,
        adaptation: _Adaptation,
    ) -> Callable[[LibraryStore], int]:
        plant_id = self.plant_id

        def work(store: LibraryStore) -> int:
            event, _created = store.record_fault_event(plant_id, event_id, diagnosis)
            if event.adaptation_id is not None:
                ref.value = event.adaptation_id
                return event.adaptation_id
            record = store.create_adaptation(
                plant_id, fault_event_id=event.id, status=status, scorer=scorer,
                progress=adaptation.progress(),
            )
            ref.value = record.id
            return record.id

        return work

    def _supersede(self) -> None:
        """End the running adaptation (if any) as superseded; the plant's active policy takes over."""
        adaptation = self._adaptation
        if adaptation is None:
            return
        self._adaptation = None
        adaptation.token = -1  # workers holding it see it is no longer current
        adaptation.ended = True
        if adaptation.tuner is not None:
            adaptation.tuner.close(wait=False)
        self._pending = None
        self._update_adaptation(adaptation, status="superseded", progress=adaptation.progress())
        self._retire_checkpoints(adaptation, final=True)
        metrics.ADAPTATIONS.labels(state="superseded").inc()
        logger.info("plant %s: adaptation %d superseded", self.plant_id, adaptation.ref.id)

    def _update_adaptation(self, adaptation: _Adaptation, *, key: str | None = None, **fields: Any) -> None:
        ref = adaptation.ref

        def work(store: LibraryStore) -> AdaptationRecord | None:
            if ref.value is None:
                return None  # its creation failed for good; nothing to update
            return store.update_adaptation(ref.value, **fields)

        self.hub.outbox.submit(f"adaptation {ref.id} of {self.plant_id}", work, key=key)

    # -------------------------------------------------------------------------- ranking and loading
    def _current(self, adaptation: _Adaptation) -> bool:
        return self._adaptation is adaptation and adaptation.token > 0

    def _launch(self, adaptation: _Adaptation, job: Callable[[], None]) -> None:
        """Run ``job`` now (lockstep) or in a worker thread; a failure ends the adaptation as failed."""

        def guarded() -> None:
            try:
                job()
            except Exception as exc:  # noqa: BLE001 - the plant must keep control whatever happens here
                logger.exception("plant %s: adaptation %d failed", self.plant_id, adaptation.ref.id)
                with self._lock:
                    if self._current(adaptation):
                        self._fail(adaptation, exc)

        if self.hub.settings.lockstep:
            guarded()
        else:
            threading.Thread(target=guarded, name=f"adaptation-{self.plant_id}", daemon=True).start()

    def _fail(self, adaptation: _Adaptation, exc: BaseException) -> None:
        self._adaptation = None
        adaptation.token = -1
        adaptation.ended = True
        if adaptation.tuner is not None:
            adaptation.tuner.close(wait=False)
        self._pending = None
        self._update_adaptation(adaptation, status="failed", error=f"{type(exc).__name__}: {exc}")
        self._retire_checkpoints(adaptation, final=True)
        metrics.ADAPTATIONS.labels(state="failed").inc()
        self._set_mode(Mode.NOMINAL)

    def _start_ranking(self, adaptation: _Adaptation) -> None:
        """The buffer is full: identify the fault, then rank (a worker thread; inline in lockstep)."""
        self._set_mode(Mode.IDENTIFYING)
        metrics.ADAPTATIONS.labels(state="identifying").inc()
        buffer = adaptation.buffer()
        self._update_adaptation(adaptation, status="identifying", buffer_summary=_buffer_summary(buffer))
        extant = self._actor
        self._launch(adaptation, lambda: self._identify_and_rank(adaptation, buffer, extant))

    def _identify_and_rank(
        self, adaptation: _Adaptation, buffer: TransitionBuffer, extant: BehaviourPolicy | None
    ) -> None:
        """IDENTIFYING, then RANKING on the same buffer."""
        self._identify(adaptation, buffer)
        with self._lock:
            if not self._current(adaptation):
                return
            self._set_mode(Mode.RANKING)
        metrics.ADAPTATIONS.labels(state="ranking").inc()
        self._update_adaptation(adaptation, status="ranking")
        self._rank(adaptation, buffer, extant)

    def _identify(self, adaptation: _Adaptation, buffer: TransitionBuffer) -> dict[str, Any] | None:
        """Identify the fault from ``buffer`` and record it; never raises (a failure is recorded).

        Once the fault family explains the data, the identified fault's parameters are the reward's. A
        diagnosis the data contradict (``diagnosis_agrees`` False) marks the adaptation as one of an
        unknown fault. Returns the record, or None when the adaptation ended meanwhile.
        """
        settings = self.hub.settings
        started = time.perf_counter()
        params: PlantParams | None = None
        rejected = False
        try:
            result = fault_identification.identify(
                buffer, adaptation.fault,
                fault_identification.IdentificationSettings(sensor_noise=settings.sensor_noise), seed=0,
            )
            record = _identification_record(result)
            if record["explained"]:
                params = result.fault.apply()
            rejected = adaptation.fault is not None and record["diagnosis_agrees"] is False
        except Exception as exc:  # noqa: BLE001 - the adaptation goes on without it
            logger.exception(
                "plant %s: identification failed for adaptation %d", self.plant_id, adaptation.ref.id
            )
            record = {"error": f"{type(exc).__name__}: {exc}"}
        if params is not None:
            source = "identified"
        else:
            source = "diagnosis" if adaptation.fault is not None else "nominal"
        record.update(
            reward_params=source, sensor_noise=settings.sensor_noise, buffer_steps=len(buffer),
            wall_s=round(time.perf_counter() - started, 6),
        )
        with self._lock:
            if not self._current(adaptation):
                return None
            adaptation.identification = record
            if params is not None:
                adaptation.reward_params = params
                self._reward_params = params
            adaptation.diagnosis_rejected = rejected
        self._update_adaptation(adaptation, identification=record)
        logger.info(
            "plant %s: adaptation %d identified %s (explained %s, diagnosis agrees %s) in %.3f s",
            self.plant_id, adaptation.ref.id, (record.get("fault") or {}).get("name", "nothing"),
            record.get("explained"), record.get("diagnosis_agrees"), record["wall_s"],
        )
        return record

    def _start_checking_diagnosis(self, adaptation: _Adaptation) -> None:
        """An exact match's buffer is full: identify it while the matched policy goes on adapting."""
        adaptation.identify_pending = False
        adaptation.identifying = True
        buffer = adaptation.buffer()
        self._update_adaptation(adaptation, buffer_summary=_buffer_summary(buffer))
        extant = self._actor
        self._launch(adaptation, lambda: self._check_diagnosis(adaptation, buffer, extant))

    def _check_diagnosis(
        self, adaptation: _Adaptation, buffer: TransitionBuffer, extant: BehaviourPolicy | None
    ) -> None:
        """Identify an exact match's buffer; when the data contradict the diagnosis, drop the matched
        policy's fine-tuning and rank the library on that buffer, as for an unknown fault."""
        try:
            self._identify(adaptation, buffer)
            with self._lock:
                if not self._current(adaptation) or not adaptation.diagnosis_rejected or adaptation.finishing:
                    return  # the diagnosis agrees (or the adaptation ended, or is being consolidated)
                dropped = adaptation.tuner
                adaptation.tuner = None
                adaptation.token = next(self._tokens)  # the dropped tuner's updates are ignored from now on
                adaptation.generation += 1
                discarded_steps = adaptation.steps_offset + adaptation.steps
                adaptation.steps = adaptation.steps_offset = adaptation.updates_offset = 0
                adaptation.curve = []
                adaptation.chosen_policy_id = None
                adaptation.scorer = self.hub.settings.scorer
                adaptation.ranking = None
                self._pending = None
                self._set_mode(Mode.RANKING)
        finally:
            adaptation.identifying = False
        if dropped is not None:
            dropped.close(wait=False)
        metrics.ADAPTATIONS.labels(state="ranking").inc()
        logger.info(
            "plant %s: the data contradict the diagnosis of adaptation %d: %d fine-tuning steps of the "
            "matched policy dropped, ranking the library on the buffer", self.plant_id, adaptation.ref.id,
            discarded_steps,
        )
        self._unlink_checkpoint(adaptation, scorer=adaptation.scorer)
        self._retire_checkpoints(adaptation)  # none is linked now: every one of the matched policy's
        self._rank(adaptation, buffer, extant)

    def _unlink_checkpoint(self, adaptation: _Adaptation, *, scorer: str | None) -> None:
        """Queue the write that makes the adaptation a ranking one again, with no checkpoint to resume from
        (the in-memory checkpoint figures are cleared by the writer, in order with the checkpoint writes)."""
        ref = adaptation.ref

        def work(store: LibraryStore) -> AdaptationRecord | None:
            if ref.value is None:
                return None
            adaptation.checkpoint_steps = adaptation.checkpoint_updates = None
            return store.update_adaptation(
                ref.value, status="ranking", scorer=scorer, chosen_policy_id=None, checkpoint_policy_id=None,
                progress=adaptation.progress(),
            )

        self.hub.outbox.submit(f"adaptation {ref.id} of {self.plant_id} ranks again", work)

    def _rank(
        self, adaptation: _Adaptation, buffer: TransitionBuffer, extant: BehaviourPolicy | None
    ) -> None:
        """Score the library plus the extant policy on the buffer, record every score, adapt the best."""
        records = [r for r in self.hub.active_policies() if r.id != adaptation.extant_policy_id]
        candidates: list[Candidate] = []
        if extant is not None:
            extant_record = self.hub.policy_record(adaptation.extant_policy_id)
            name = extant_record.name if extant_record is not None else "extant"
            candidates.append(Candidate(adaptation.extant_policy_id, extant.policy, name))
        for record in records:
            try:
                candidates.append(Candidate(record.id, self.hub.scoring_policy(record.id), record.name))
            except TRANSIENT_DB_ERRORS:
                logger.warning("plant %s: policy %d unavailable for ranking", self.plant_id, record.id)
        if not candidates:
            raise RuntimeError("no policy to adapt: the library is empty and the plant has no active policy")
        scorer = get_scorer(adaptation.scorer or self.hub.settings.scorer)
        result = scorer.score(candidates, buffer)
        ranking = [
            {"policy_id": c.policy_id, "name": c.name, "score": float(s)}
            for c, s in zip(candidates, result.scores, strict=True)
        ]
        best = candidates[result.best_index()]
        with self._lock:
            if not self._current(adaptation):
                return
            adaptation.ranking = ranking
        logger.info(
            "plant %s: ranked %d candidates with %s, chose %s (policy %s)", self.plant_id, len(candidates),
            scorer.name, best.name, best.policy_id,
        )
        if best.policy_id is None:
            raise RuntimeError("the chosen (extant) policy is not in the library, so it cannot be fine-tuned")
        self._prepare_tuner(adaptation, best.policy_id)

    def _prepare_tuner(
        self, adaptation: _Adaptation, chosen_id: int | None, *, checkpoint_policy_id: int | None = None
    ) -> None:
        """Load a fresh copy of the chosen policy (or of a checkpoint), wrap it in a tuner, start ADAPTING."""
        source_id = checkpoint_policy_id if checkpoint_policy_id is not None else chosen_id
        if source_id is None:
            raise RuntimeError("no policy to fine-tune")
        model = self.hub.fresh_model(source_id)
        token = adaptation.token
        tuner = OnlineFineTuner(
            model,
            lockstep=self.hub.settings.lockstep,
            total_timesteps=max(adaptation.budget - adaptation.steps_offset, 1),
            on_update=lambda report: self._on_update(adaptation, token, report),
            plant_id=self.plant_id,
            policy_id=chosen_id,
            n_steps=self.hub.rollout_steps,
            learner=None if self.hub.settings.lockstep else self.hub.learner_process(),
            archive_every=self.hub.settings.checkpoint_every,
            archive_offset=adaptation.updates_offset,
        )
        with self._lock:
            if not self._current(adaptation):
                tuner.close(wait=False)
                return
            adaptation.chosen_policy_id = chosen_id
            adaptation.tuner = tuner
            self._pending = None
            self._set_mode(Mode.ADAPTING)
            metrics.ADAPTATIONS.labels(state="adapting").inc()
            fields: dict[str, Any] = {"status": "adapting", "chosen_policy_id": chosen_id}
            if adaptation.ranking is not None and adaptation.scorer != "exact-match":
                fields["scores"] = adaptation.ranking
            fields["progress"] = adaptation.progress()
            self._update_adaptation(adaptation, **fields)
            if adaptation.steps_offset >= adaptation.budget:
                self._start_finish(adaptation)

    # ------------------------------------------------------------------------------------ fine-tuning
    def _on_update(self, adaptation: _Adaptation, token: int, report: UpdateReport) -> None:
        """After each PPO update (learner process's receiver thread, or the step in lockstep): curve,
        progress, checkpoints."""
        if adaptation.token != token:
            return  # superseded meanwhile: ignore this update
        adaptation.curve.append(
            {"steps": adaptation.steps_offset + report.timesteps, "mean_reward": report.rollout_reward}
        )
        updates = adaptation.updates_offset + report.updates
        self._write_progress(adaptation)
        if updates % self.hub.settings.checkpoint_every == 0 and adaptation.tuner is not None:
            self._checkpoint(adaptation, adaptation.tuner, updates, report.timesteps)

    def _write_progress(self, adaptation: _Adaptation) -> None:
        """Queue a progress write built when the writer applies it (so it names the latest checkpoint).

        Queued progress writes replace one another (only the latest matters). Building the JSON at apply
        time keeps ``checkpoint_steps``/``checkpoint_updates`` consistent with the row's
        ``checkpoint_policy_id``: both are written by the one writer thread, in order.
        """
        ref = adaptation.ref

        def work(store: LibraryStore) -> AdaptationRecord | None:
            if ref.value is None:
                return None
            return store.update_adaptation(ref.value, progress=adaptation.progress())

        self.hub.outbox.submit(
            f"progress of adaptation {ref.id} of {self.plant_id}", work, key=f"progress-{id(adaptation)}"
        )

    def _checkpoint(
        self, adaptation: _Adaptation, tuner: OnlineFineTuner, updates: int, timesteps: int
    ) -> None:
        """Save the weights just updated as a ``checkpoint`` policy and link it from the adaptation."""
        content = tuner.model_bytes()  # written by the learner process when it runs apart
        progress = adaptation.progress()
        checkpoint_steps = adaptation.steps_offset + timesteps
        progress["checkpoint_steps"] = checkpoint_steps
        progress["checkpoint_updates"] = updates
        ref, parent, fault = adaptation.ref, adaptation.chosen_policy_id, self._library_fault(adaptation)
        name = self._policy_name(adaptation) + "-checkpoint"
        plant_id = self.plant_id
        generation = adaptation.generation

        def work(store: LibraryStore) -> int | None:
            if ref.value is None or adaptation.ended or adaptation.generation != generation:
                # not created, or it ended meanwhile, or this fine-tuning was dropped: never resumed from
                return None
            record = store.add_policy(
                content, name=name, fault=fault, parent_id=parent, status="checkpoint", load_check=False,
                training={"plant_id": plant_id, "adaptation_id": ref.value, **_summary(progress)},
            )
            store.update_adaptation(ref.value, checkpoint_policy_id=record.id, progress=progress)
            # from now on every progress write names this checkpoint (the writer applies them in order)
            adaptation.checkpoint_steps, adaptation.checkpoint_updates = checkpoint_steps, updates
            return record.id

        self.hub.outbox.submit(
            f"checkpoint of adaptation {ref.id}", work, key=f"checkpoint-{id(adaptation)}-{generation}"
        )
        self._retire_checkpoints(adaptation)  # the ones before this one

    def _retire_checkpoints(self, adaptation: _Adaptation, *, final: bool = False) -> None:
        """Queue the retirement of the adaptation's checkpoints it no longer needs (see ``_retire_work``).

        Queued after the write that makes them unneeded (a newer checkpoint, or the final status), so the
        writer, which applies writes in order, finds that write done. ``final``: queued after the final
        status (a write of its own, never merged with the earlier ones).
        """
        key = f"retire-{'final' if final else 'older'}-{id(adaptation)}"
        self.hub.outbox.submit(
            f"retire checkpoints of adaptation {adaptation.ref.id}", _retire_work(adaptation.ref), key=key
        )

    def _library_fault(self, adaptation: _Adaptation) -> Any:
        """The fault a policy of this adaptation is stored under: the diagnosis, unless there was none or
        the data contradicted it (then the event's ``unknown`` fault)."""
        if adaptation.fault is not None and not adaptation.diagnosis_rejected:
            return adaptation.fault
        return UnknownFault(self.plant_id, adaptation.event_id)

    def _policy_name(self, adaptation: _Adaptation) -> str:
        known = adaptation.fault is not None and not adaptation.diagnosis_rejected
        fault_name = adaptation.fault.name if known else UNKNOWN_FAULT_NAME
        return f"{self.plant_id}-{fault_name}"

    def _start_finish(self, adaptation: _Adaptation) -> None:
        adaptation.finishing = True
        self._launch(adaptation, lambda: self._finish(adaptation))

    def _finish(self, adaptation: _Adaptation) -> None:
        """Budget spent: wait for the last update, consolidate, make the fine-tuned policy active."""
        tuner = adaptation.tuner
        assert tuner is not None
        tuner.close(wait=True)
        if tuner.error is not None:
            raise RuntimeError("the PPO learner failed") from tuner.error
        final_actor = BehaviourPolicy(
            tuner.model.policy, version=tuner.version, exact=self.hub.settings.lockstep
        )
        content = tuner.model_bytes()
        policy_ref = IdRef()
        ref, parent, fault = adaptation.ref, adaptation.chosen_policy_id, self._library_fault(adaptation)
        name, plant_id = self._policy_name(adaptation), self.plant_id
        progress = adaptation.progress()
        hub = self.hub

        def work(store: LibraryStore) -> int | None:
            if ref.value is None:
                return None
            store.update_adaptation(ref.value, progress=progress)
            record = store.consolidate(
                ref.value, content, name=name, fault=fault, parent_id=parent, plant_id=plant_id,
                training={"plant_id": plant_id, "adaptation_id": ref.value, **_summary(progress)},
            )
            policy_ref.value = record.id
            final_actor.policy_id = record.id
            hub.remember_actor(record.id, final_actor, content, record)
            return record.id

        if not self._current(adaptation):
            return
        ticket = self.hub.outbox.submit(f"consolidation of adaptation {ref.id}", work)
        # after the consolidation, and after every checkpoint (the learner is done: none comes later)
        self._retire_checkpoints(adaptation, final=True)
        # the new policy answers with its library id when the database is there to give one
        ticket.wait(self.hub.write_wait_s)
        with self._lock:
            if not self._current(adaptation):
                return
            self._adaptation = None
            self._actor = final_actor
            self._active_policy = policy_ref
            self._pending = None
            self._set_mode(Mode.NOMINAL)
            metrics.ADAPTATIONS.labels(state="completed").inc()
        logger.info(
            "plant %s: adaptation %d done after %d steps, %d updates", plant_id, ref.id,
            progress["steps"], progress["updates"],
        )

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until no identification, ranking, loading, update or consolidation is in progress (tests,
        experiments)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._lock:
                adaptation = self._adaptation
                busy = adaptation is not None and (
                    self._mode in (Mode.IDENTIFYING, Mode.RANKING)
                    or adaptation.identifying
                    or adaptation.finishing
                    or (adaptation.tuner is not None and adaptation.tuner.pending_rollouts > 0)
                )
            if not busy:
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.01)

    # ------------------------------------------------------------------------------------ restart
    def _resume(self, record: AdaptationRecord) -> None:
        """Pick up an adaptation a stopped controller left unfinished (see the module docstring)."""
        progress = dict(record.progress or {})
        diagnosis = progress.get("diagnosis")
        fault = _fault_of(diagnosis)
        adaptation = _Adaptation(
            ref=IdRef(record.id),
            event_id=str(progress.get("event_id", "")),
            diagnosis=diagnosis,
            fault=fault,
            reward_params=fault.apply() if fault is not None else NOMINAL_PARAMS,
            token=next(self._tokens),
            budget=int(progress.get("budget", self.hub.settings.finetune_steps)),
            extant_policy_id=self._active_policy.value,
            scorer=record.scorer,
            ranking=record.scores,
            restarts=int(progress.get("restarts", 0)),
            curve=list(progress.get("curve", [])),
        )
        if adaptation.event_id:
            self._events[adaptation.event_id] = adaptation.ref
        if record.identification:  # what was identified before the stop still holds
            adaptation.identification = dict(record.identification)
            adaptation.diagnosis_rejected = (
                fault is not None and record.identification.get("diagnosis_agrees") is False
            )
            if record.identification.get("reward_params") == "identified":
                adaptation.reward_params = _fault_of(record.identification["fault"]).apply()
        self._reward_params = adaptation.reward_params
        self._adaptation = adaptation
        if record.status == "adapting" and record.checkpoint_policy_id is not None:
            # an exact match resumed before its buffer was identified buffers again
            adaptation.identify_pending = record.scorer == "exact-match" and adaptation.identification is None
            adaptation.steps_offset = int(progress.get("checkpoint_steps", 0))
            adaptation.updates_offset = int(progress.get("checkpoint_updates", 0))
            adaptation.checkpoint_steps = adaptation.steps_offset
            adaptation.checkpoint_updates = adaptation.updates_offset
            adaptation.curve = [p for p in adaptation.curve if p.get("steps", 0) <= adaptation.steps_offset]
            logger.info(
                "plant %s: resuming adaptation %d from checkpoint %d (%d of %d steps done)", self.plant_id,
                record.id, record.checkpoint_policy_id, adaptation.steps_offset, adaptation.budget,
            )
            self._set_mode(Mode.RANKING)
            self._launch(
                adaptation,
                lambda: self._prepare_tuner(
                    adaptation, record.chosen_policy_id, checkpoint_policy_id=record.checkpoint_policy_id
                ),
            )
            return
        adaptation.restarts += 1
        known = fault is not None and not adaptation.diagnosis_rejected  # a rejected diagnosis is not reused
        exact = self.hub.find_exact_policy(fault) if known else None
        status = "ranking" if exact is not None else "buffering"
        logger.info("plant %s: restarting adaptation %d (%s)", self.plant_id, record.id, status)
        scorer = "exact-match" if exact is not None else self.hub.settings.scorer
        self._update_adaptation(adaptation, status=status, scorer=scorer, progress=adaptation.progress())
        self._retire_checkpoints(adaptation)  # fine-tuning starts afresh: none of its checkpoints is needed
        self._begin(adaptation, exact)

    def close(self) -> OnlineFineTuner | None:
        """Stop this plant's background work (an adaptation in progress stays unfinished in the library).

        :return: the stopped tuner, if one was running (the learner process may still be finishing an
            update for it, which is ignored)
        """
        with self._lock:
            adaptation = self._adaptation
            if adaptation is not None:
                adaptation.token = -1
                if adaptation.tuner is not None:
                    adaptation.tuner.close(wait=False)
                    return adaptation.tuner
        return None


def _retire_work(ref: IdRef) -> Callable[[LibraryStore], list[int]]:
    """The write that retires the checkpoint policies of adaptation ``ref`` it no longer needs.

    Decided when the writer applies it, from the adaptation's row: once the adaptation has a final status
    (completed and consolidated, superseded, interrupted, failed) none of its checkpoints is needed; while
    it may still resume, only the one its row links to is. Retired policies stay in the library with
    their artifacts (lineage); the consolidated policy's parent is the chosen policy, not a checkpoint.
    """

    def work(store: LibraryStore) -> list[int]:
        if ref.value is None:
            return []
        row = store.get_adaptation(ref.value)
        keep = None if row.status in FINAL_STATUSES else row.checkpoint_policy_id
        retired = []
        for record in store.list_policies(status="checkpoint"):
            if (record.training or {}).get("adaptation_id") == ref.value and record.id != keep:
                store.retire_policy(record.id)
                retired.append(record.id)
        if retired:
            logger.info("adaptation %d: retired checkpoint policies %s", ref.value, retired)
        return retired

    return work


def _buffer_summary(buffer: TransitionBuffer) -> dict[str, Any]:
    """The adaptation's ``buffer_summary``: transitions, their mean reward, the episode ends among them."""
    return {
        "steps": len(buffer),
        "mean_reward": float(np.mean(buffer.rewards)) if len(buffer) else None,
        "episode_ends": int(buffer.dones.sum()),
    }


def _plain(value: Any) -> Any:
    """``value`` as JSON both databases take: numpy scalars and arrays as numbers and lists, tuples as
    lists, non-finite floats as None (PostgreSQL's JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    return value


def _identification_record(result: Any) -> dict[str, Any]:
    """The adaptation's ``identification`` from a ``service.reuse.identification.Identification``: its own
    JSON record, with the identified fault in the form the fault routes take and the verdicts as booleans
    (``diagnosis_agrees`` None when there was no diagnosis)."""
    record = _plain(dict(result.to_dict()))
    record["fault"] = _plain(result.fault.to_dict())
    record["explained"] = bool(result.explained)
    agrees = result.diagnosis_agrees
    record["diagnosis_agrees"] = None if agrees is None else bool(agrees)
    record["unidentified"] = _plain(list(result.unidentified))
    record["residuals"] = _plain(dict(result.residuals))
    record.pop("error", None)
    if "wall_s" in record:  # the fit's own time; ``wall_s`` becomes what the adaptation waited
        record["fit_wall_s"] = record.pop("wall_s")
    return record


def _summary(progress: dict[str, Any]) -> dict[str, Any]:
    """The fine-tuning figures recorded with a policy (no curve)."""
    return {k: v for k, v in progress.items() if k in ("steps", "updates", "budget", "event_id", "restarts")}


# ============================================================================================== hub
class ControllerHub:
    """All the plants one controller process serves, the library they share, and its write outbox.

    :param store: the policy library (its schema at head)
    :param settings: buffer size N, fine-tuning budget, scorer, checkpoint period K, lockstep
    """

    def __init__(self, store: LibraryStore, settings: Settings) -> None:
        self.store = store
        self.settings = settings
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
        again when it has died (the tuners it served have failed; see service.reuse.learner_process)."""
        with self._learner_lock:
            if self._learner is None or not self._learner.alive:
                self._learner = LearnerProcess(name="ftc-learner")
            return self._learner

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
                stub = _stub_adaptation(stale)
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
                    controller._fail(controller._adaptation or _stub_adaptation(unfinished[-1]), exc)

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
        with self._learner_lock:
            learner, self._learner = self._learner, None
        if learner is not None:
            learner.stop(LEARNER_JOIN_S)  # what it was learning is dropped; checkpoints are in the library
        self.outbox.close(timeout)


def _stub_adaptation(record: AdaptationRecord) -> _Adaptation:
    """A minimal in-memory adaptation standing for a row (to update it through the outbox)."""
    return _Adaptation(
        ref=IdRef(record.id), event_id="", diagnosis=None, fault=None, reward_params=NOMINAL_PARAMS,
        token=-1, budget=0, extant_policy_id=None,
    )

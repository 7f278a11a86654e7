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
* adapting fine-tunes the chosen policy online (:class:`service.rl.online.OnlineFineTuner`) for
  ``settings.finetune_steps`` transitions, checkpointing every ``settings.checkpoint_every`` updates, then
  consolidates it in one transaction (parent = the chosen policy; fault = the diagnosis, or the event's
  ``unknown`` fault when there was none or the data contradicted it). A new fault event supersedes a
  running adaptation.

Control never waits: steps run only a behaviour copy's network; PPO updates run in one learner process the
plants share (started by the first fault event; :mod:`service.rl.learner_process`); identification,
ranking, loading, checkpoints and consolidation run in worker threads; every database write goes through
the :class:`Outbox` (retried with backoff while the database is away, so control goes on from memory).
``settings.lockstep`` runs all of it inside the step that triggers it: bit-reproducible runs.

Step protocol: each step carries the levels measured after the previous command and the fuel supplied
over it; the reward of that command is computed here (:mod:`simulator.reward`). A transition is formed only
between consecutive ``seq`` values of one episode; the same ``seq`` again returns the same reply, a lower
one raises :class:`SeqOutOfOrderError`. After the step that ends an episode, one more step carries the final
levels with ``terminated`` or ``truncated`` set; its answer is not applied.

``FTC_ADAPTATION=twin`` (the default; ``paper`` is the paper's path above) ranks on the twin and adds, after
ranking (the plant's mode stays ``ranking``; the adaptation's status says ``rehearsing``, then ``gating``):
a gate (:class:`~service.control.pipeline.TwinGate`: every candidate re-scored on the twin over
``settings.gate_horizon`` steps, in the adaptation's worker) chooses what flies while the best-ranked PPO
policy is rehearsed on the twin in a rehearsal process (:mod:`service.control.rehearsal_worker`); the gate
then chooses among the rehearsed policy, its unrehearsed start, the rules and the extant policy; what it
chose is fine-tuned live, or (``settings.live_exploration`` off) flies unchanged, as a rule does, watched by
the live monitor, which rolls back to the gate's fallback (docs/protocol.md has every case). While a rule or
(no live exploration) a PPO policy flies unchanged, the rehearsed policy goes on learning on the twin for
``settings.twin_learning_rounds`` rounds in the rehearsal process (in lockstep: one round inline at each
live episode end), each followed by the gate; a policy the gate chooses takes over from a rule, and a
round's policy takes over from a flying policy when its gate score beats that policy's. A PPO policy
fine-tuned live is put to the gate again every ``settings.finetune_check_every`` live steps (the
fine-tuning check, in the adaptation's worker; inline in lockstep): when a rule now beats it beyond the
margin, the tuner is dropped and that rule flies unchanged, watched as a rule the gate chose. Meanwhile, every
``settings.reidentify_every`` live steps (K; 0: never) the fault is re-identified from the latest
``settings.buffer_steps`` live transitions (:class:`~service.control.pipeline.ReidentifyStage`, in the
adaptation's worker; inline in lockstep), the parameters the window did not excite carried from the current
twin; an explained fit becomes the twin (the reward's parameters, the monitor's predicted returns and the
later rounds' gate are recomputed on it), an unexplained or failed one is recorded and the twin kept
(``progress.reidentification``: the latest entries). The controller that flies is not changed by a
re-identification, but MPC on the twin plans with the new twin from the next step (``mpc_replanned`` in the
entry; so do a fallback MPC and the rounds' gate). When identification failed or the fault family does not
explain the buffer, the twin is not trusted: the library is ranked model-free
(``settings.untrusted_scorer``), the pick flies as in the paper's path, and a live gate (the monitor,
judging its episodes against the extant policy's reward per step in the buffer) rolls back to the extant
policy.

Restart: every plant resumes its active policy; an adaptation that was adapting resumes from its last
checkpoint (same id, remaining budget), any other unfinished one (rehearsing, gating, or flying a
controller unchanged among them, twin learning rounds or re-identifications or not) restarts from
buffering under its id (the live window and the count of K steps start afresh with it).

The hub is :mod:`service.control.hub`, the write-behind queue :mod:`service.control.outbox`, an
adaptation's in-memory state :mod:`service.control.adaptation`, the stages themselves
:mod:`service.control.pipeline`. Size: what is left here is one state machine, every transition of which
runs under the plant's lock and checks that the adaptation it belongs to is still the current one; its
parts (stepping, events, ranking, fine-tuning, consolidation, restart) read as sections of one class.
"""

from __future__ import annotations

import copy
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from library_store.records import AdaptationRecord, PolicyRecord
from library_store.store import LibraryStore
from service import metrics
from service.control.adaptation import (
    UNKNOWN_FAULT_NAME,
    Adaptation,
    PendingCommand,
    TwinLearning,
    UnknownFault,
    buffer_summary,
    fault_of,
    finetune_summary,
    retire_checkpoints_work,
)
from service.control.mpc_planner import PlannedMPC
from service.control.outbox import TRANSIENT_DB_ERRORS, IdRef
from service.control.pipeline import (
    REIDENTIFICATIONS_KEPT,
    ConsolidateStage,
    FineTuneStage,
    Gate,
    Identified,
    IdentifyStage,
    LiveWindow,
    Ranking,
    RankStage,
    ReidentifyStage,
    StageInput,
    TwinGate,
    clearly_worse,
    finetune_check,
    gate_fallback,
    monitor_prediction,
    predicted_episode_returns,
    seed_everything,
)
from service.control.rehearsal import RehearsalSettings
from service.control.rehearsal_worker import (
    RehearsalCancelled,
    RehearsalError,
    RehearsalJob,
    RehearsalOutcome,
    RehearsalTimeout,
)
from service.control.telemetry_ring import TelemetryRing
from service.reuse.buffer import TransitionBuffer
from service.reuse.rules import ModelPredictive
from service.reuse.scorers import Candidate, get_scorer
from service.rl.online import BehaviourPolicy, Decision, OnlineFineTuner, UpdateReport
from service.rl.training import scale_reward
from service.vocabulary import AdaptationMethod
from simulator.episode import MAX_EPISODE_STEPS
from simulator.plant import NOMINAL_PARAMS, PlantParams
from simulator.protocol import AdaptationStatus, Mode
from simulator.reward import compute_reward_scalar

if TYPE_CHECKING:
    from service.control.hub import ControllerHub

logger = logging.getLogger(__name__)

#: How long a fault event (or a consolidation) waits for the database to record it before going on with
#: a provisional id (the write stays queued).
WRITE_WAIT_S = 5.0
RECENT_STEPS = 100
CLOSED_VALVES = [0, 0, 0, 0, 0, 0]
#: ``FTC_ADAPTATION=twin``: the scorer, and the rules it ranks beside the library's policies
TWIN_SCORER = "twin"
TWIN_RULES = ("closed", "mpc")
#: the live monitor's judged episodes kept in the adaptation's record (the latest)
MONITOR_KEPT = 20
#: ``FTC_ADAPTATION=twin`` with an untrusted twin: the model-free scorer when ``FTC_UNTRUSTED_SCORER`` names
#: the twin's (which needs the twin)
UNTRUSTED_SCORER = "extant"


@dataclass
class LiveReidentification:
    """``FTC_REIDENTIFY_EVERY`` over one adaptation: while a controller flies unchanged on a trusted twin,
    the latest ``buffer_steps`` live transitions (``window``) and, every ``every`` of them, a
    re-identification in the adaptation's worker (:meth:`PlantController._reidentify`).

    ``twin`` is the current twin's :class:`~service.reuse.identification.Identification` (at first the
    buffer's); ``flying`` and ``fallback`` the controllers (a PPO model or a rule's policy) whose twin
    returns the live monitor predicts; ``entries`` the latest re-identifications' records (the
    adaptation's ``progress.reidentification``); ``active`` False once nothing flies unchanged any more.
    """

    every: int
    window: LiveWindow
    twin: Any
    flying: Any = None
    fallback: Any = None
    since: int = 0
    done: int = 0
    running: bool = False
    active: bool = True
    entries: list[dict[str, Any]] = field(default_factory=list)

    def record(self, entry: dict[str, Any]) -> None:
        """Keep ``entry`` (numbered), the latest ``REIDENTIFICATIONS_KEPT`` only."""
        self.done += 1
        self.entries.append({"n": self.done, **entry})
        del self.entries[:-REIDENTIFICATIONS_KEPT]


@dataclass
class PlantAdaptation(Adaptation):
    """An :class:`~service.control.adaptation.Adaptation` with the live re-identification's state, whose
    ``progress`` adds its record (``reidentification``, a list of the latest entries, once one ran)."""

    reidentification: LiveReidentification | None = None

    def progress(self) -> dict[str, Any]:
        progress = super().progress()
        if self.reidentification is not None and self.reidentification.entries:
            progress["reidentification"] = copy.deepcopy(self.reidentification.entries)
        return progress


def live_reidentification(adaptation: Adaptation) -> LiveReidentification | None:
    """The adaptation's live re-identification, if it has one."""
    return adaptation.reidentification if isinstance(adaptation, PlantAdaptation) else None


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
    """The valve command for a step, the policy that chose it, the plant's mode, and what flies:
    ``"policy"`` (``policy_id`` names it) or a rule's name (``"mpc"``, ``"closed"``; ``policy_id`` None)."""

    seq: int
    valves: list[int]
    policy_id: int | None
    mode: Mode
    flying: str = "policy"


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
        self._pending: PendingCommand | None = None
        #: (reward, components) of the last steps
        self._recent: deque[tuple[float, dict[str, float]]] = deque(maxlen=RECENT_STEPS)
        self._reward_params: PlantParams = NOMINAL_PARAMS
        self._adaptation: Adaptation | None = None
        #: a rule (a gate's choice) that goes on flying after its adaptation ended, until the next event
        self._rule: Any = None
        #: the MPC flight through the hub's planner process, while an MPC rule flies (None: none, or inline)
        self._mpc_flight: PlannedMPC | None = None
        self._events: dict[str, IdRef] = {}
        self._tokens = itertools.count(1)
        self.steps = 0
        #: the plant's recent steps, episode returns and marks (own lock; read by the dashboard)
        self.telemetry = TelemetryRing()
        #: (reward, components) of the transition the step in progress completed, if it completed one
        self._step_reward: tuple[float, dict[str, float]] | None = None
        #: transitions of the plant's episode so far (the live gate's accounting of early episode ends)
        self._episode_steps = 0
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
            "flying": self.flying,
            "steps": self.steps,
        }

    @property
    def flying(self) -> str:
        """What answers the steps now: ``"policy"`` or the name of the rule the gate chose."""
        adaptation = self._adaptation
        rule = adaptation.rule if adaptation is not None and adaptation.rule is not None else self._rule
        return rule.name if rule is not None else "policy"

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
                "flying": self.flying,
                "mpc_planning": self._mpc_planning(),
            }

    def _mpc_planning(self) -> dict[str, int] | None:
        """How the MPC flight's steps were planned (None: MPC does not fly through the planner)."""
        flight = self._mpc_flight
        return dict(flight.counts) if flight is not None and self.flying == "mpc" else None

    def buffered(self) -> TransitionBuffer | None:
        """The transitions the current (or last running) adaptation buffered after its event, if any."""
        adaptation = self._adaptation
        return adaptation.buffer() if adaptation is not None else None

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
        # the steps of the episode so far; an episode that ends early (a wing empty) misses the rest of
        # a whole one (the untrusted twin's live gate counts them as steps of no reward)
        self._episode_steps += 1
        early = req.terminated and not req.truncated
        missing = max(MAX_EPISODE_STEPS - self._episode_steps, 0) if early else 0
        if req.terminated or req.truncated:
            self._episode_steps = 0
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
            adaptation.buffer_missing_steps += missing
            if adaptation.buffer_fill >= self.hub.settings.buffer_steps:
                self._start_ranking(adaptation)
        elif adaptation.rule is not None or adaptation.fixed_policy is not None:
            # a controller flies unchanged (a rule; a PPO policy while rehearsing or without live
            # exploration): nothing learns live; the budget still runs, and the monitor watches
            if adaptation.finishing or pending.from_tuner:
                return
            if adaptation.state in (AdaptationStatus.REHEARSING, AdaptationStatus.GATING):
                adaptation.steps += 1  # interim steps: the gate decides what flies next
            elif self._mode is Mode.ADAPTING:
                adaptation.steps += 1
                self._monitor_step(adaptation, reward, done, missing)
                if adaptation.steps_offset + adaptation.steps >= adaptation.budget:
                    self._finish_fixed(adaptation)
                    return
                self._live_window_step(
                    adaptation, pending.levels, valves, reward, levels, done, req.supplied
                )
                if not self._current(adaptation):
                    return  # (lockstep) the re-identification failed the adaptation
                if done and adaptation.twin_learner is not None and self.hub.settings.lockstep:
                    # lockstep: one twin learning round inline at each end of a live episode (a
                    # failure fails the adaptation, as a worker's does)
                    learning = adaptation.twin_learner
                    self._launch(adaptation, lambda: self._twin_round(adaptation, learning))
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
            if adaptation.monitor is not None:  # the live gate of an untrusted twin
                self._monitor_step(adaptation, reward, done, missing)
                if adaptation.tuner is not tuner:  # rolled back: the extant policy flies unchanged
                    if adaptation.steps_offset + adaptation.steps >= adaptation.budget:
                        self._finish_fixed(adaptation)
                    return
            self._due_finetune_check(adaptation, tuner)
            if adaptation.tuner is not tuner:  # (lockstep) switched to a rule: it flies from the next step
                return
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
        rule = adaptation.rule if adaptation is not None else self._rule
        # a controller the gate (or, while rehearsing, the ranking) chose flies unchanged
        unchanged = adaptation is not None and (
            self._mode is Mode.ADAPTING or adaptation.state in (AdaptationStatus.REHEARSING,
                                                                AdaptationStatus.GATING))
        if rule is not None and (adaptation is None or unchanged):
            valves = self._rule_valves(rule, levels, bool(req.terminated or req.truncated))
            decision = Decision(valves, valves.astype(np.float32), 0.0, 0.0, 0)
            if not (req.terminated or req.truncated):
                self._pending = PendingCommand(req.seq, req.episode, levels, decision, False, False)
            return StepReply(req.seq, valves.tolist(), None, self._mode, rule.name)
        fixed = adaptation.fixed_policy if adaptation is not None and unchanged else None
        if fixed is not None:
            decision = fixed.act(levels, deterministic=True, score=False)
            if not (req.terminated or req.truncated):
                self._pending = PendingCommand(req.seq, req.episode, levels, decision, False, False)
            return StepReply(req.seq, decision.valves.tolist(), fixed.policy_id, self._mode)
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
            return StepReply(req.seq, list(CLOSED_VALVES), None, self._mode, "closed")
        if not (req.terminated or req.truncated):
            self._pending = PendingCommand(req.seq, req.episode, levels, decision, from_tuner, sampled)
        return StepReply(req.seq, decision.valves.tolist(), policy_id, self._mode)

    def _rule_valves(self, rule: Any, levels: np.ndarray, final: bool) -> np.ndarray:
        """The valves (6,) a rule candidate chooses: MPC through the hub's planner process where there is
        one (planned a step ahead, off the serving process; service.control.mpc_planner), else inline."""
        policy = rule.policy
        if isinstance(policy, ModelPredictive) and policy.plant_params is None:
            flight = self._mpc_flight
            if flight is None or flight.mpc is not policy:
                if flight is not None:
                    flight.close()
                flight = self._mpc_flight = self.hub.mpc_flight(policy)
            if flight is not None:
                return flight.act(levels, final)
        return np.asarray(policy.act(levels.reshape(1, -1)), dtype=np.int8).reshape(-1)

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
        fault = fault_of(diagnosis)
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
                self._rule = None  # a rule a gate chose for the last fault stops: the extant policy buffers
                adaptation = PlantAdaptation(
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
                status = AdaptationStatus.RANKING if exact is not None else AdaptationStatus.BUFFERING
                scorer = "exact-match" if exact is not None else self._scorer_name()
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
            settings = self.hub.settings
            if settings.adaptation is AdaptationMethod.TWIN and settings.rehearsal_steps > 0:
                self.hub.rehearsals.warm()  # the same for the rehearsal processes
            if settings.adaptation is AdaptationMethod.TWIN:
                self.hub.mpc_planner()  # and for the MPC planner, should the gate choose MPC
        ticket.wait(self.hub.write_wait_s)
        return ref.id

    def _begin(self, adaptation: Adaptation, exact: PolicyRecord | None) -> None:
        """Reuse the policy of exactly the diagnosed fault (load it), or start buffering for a ranking.

        In lockstep with ``settings.seed``, the global generators are seeded with it here (the pipeline's
        random streams, :mod:`service.control.pipeline`).
        """
        if self.hub.settings.lockstep and self.hub.settings.seed is not None:
            seed_everything(self.hub.settings.seed)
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
            adaptation.scorer = self._scorer_name()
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
        adaptation: Adaptation,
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
        self._stop_twin_learning(adaptation, "superseded")
        if adaptation.tuner is not None:
            adaptation.tuner.close(wait=False)
        self._pending = None
        self._update_adaptation(
            adaptation, status=AdaptationStatus.SUPERSEDED, progress=adaptation.progress()
        )
        self._retire_checkpoints(adaptation, final=True)
        metrics.ADAPTATIONS.labels(state="superseded").inc()
        logger.info("plant %s: adaptation %d superseded", self.plant_id, adaptation.ref.id)

    def _update_adaptation(self, adaptation: Adaptation, *, key: str | None = None, **fields: Any) -> None:
        """Queue a write of ``fields`` to the adaptation's row; a ``status`` is its new state too."""
        ref = adaptation.ref
        if "status" in fields:
            adaptation.state = AdaptationStatus(fields["status"])

        def work(store: LibraryStore) -> AdaptationRecord | None:
            if ref.value is None:
                return None  # its creation failed for good; nothing to update
            return store.update_adaptation(ref.value, **fields)

        self.hub.outbox.submit(f"adaptation {ref.id} of {self.plant_id}", work, key=key)

    # -------------------------------------------------------------------------- ranking and loading
    def _current(self, adaptation: Adaptation) -> bool:
        return self._adaptation is adaptation and adaptation.token > 0

    def _launch(self, adaptation: Adaptation, job: Callable[[], None]) -> None:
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

    def _fail(self, adaptation: Adaptation, exc: BaseException) -> None:
        self._adaptation = None
        adaptation.token = -1
        adaptation.ended = True
        if adaptation.tuner is not None:
            adaptation.tuner.close(wait=False)
        self._pending = None
        self._update_adaptation(
            adaptation, status=AdaptationStatus.FAILED, error=f"{type(exc).__name__}: {exc}"
        )
        self._retire_checkpoints(adaptation, final=True)
        metrics.ADAPTATIONS.labels(state="failed").inc()
        self._set_mode(Mode.NOMINAL)

    def _start_ranking(self, adaptation: Adaptation) -> None:
        """The buffer is full: identify the fault, then rank (a worker thread; inline in lockstep)."""
        self._set_mode(Mode.IDENTIFYING)
        metrics.ADAPTATIONS.labels(state="identifying").inc()
        buffer = adaptation.buffer()
        self._update_adaptation(
            adaptation, status=AdaptationStatus.IDENTIFYING, buffer_summary=buffer_summary(buffer)
        )
        extant = self._actor
        self._launch(adaptation, lambda: self._identify_and_rank(adaptation, buffer, extant))

    def _identify_and_rank(
        self, adaptation: Adaptation, buffer: TransitionBuffer, extant: BehaviourPolicy | None
    ) -> None:
        """IDENTIFYING, then RANKING on the same buffer."""
        self._identify(adaptation, buffer)
        with self._lock:
            if not self._current(adaptation):
                return
            self._set_mode(Mode.RANKING)
        metrics.ADAPTATIONS.labels(state="ranking").inc()
        self._update_adaptation(adaptation, status=AdaptationStatus.RANKING)
        self._rank(adaptation, buffer, extant)

    def _identify(self, adaptation: Adaptation, buffer: TransitionBuffer) -> dict[str, Any] | None:
        """Identify the fault from ``buffer`` and record it; never raises (a failure is recorded).

        Once the fault family explains the data, the identified fault's parameters are the reward's. A
        diagnosis the data contradict (``diagnosis_agrees`` False) marks the adaptation as one of an
        unknown fault. Returns the record, or None when the adaptation ended meanwhile.
        """
        identified = IdentifyStage(self.hub.settings.sensor_noise).run(
            StageInput(buffer, diagnosis=adaptation.fault)
        )
        record, params, rejected = identified.record, identified.reward_params, identified.diagnosis_rejected
        if "error" in record:
            logger.error("plant %s: identification failed for adaptation %d: %s", self.plant_id,
                         adaptation.ref.id, record["error"])
        with self._lock:
            if not self._current(adaptation):
                return None
            adaptation.identification = record
            adaptation.identified = identified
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

    def _start_checking_diagnosis(self, adaptation: Adaptation) -> None:
        """An exact match's buffer is full: identify it while the matched policy goes on adapting."""
        adaptation.identify_pending = False
        adaptation.identifying = True
        buffer = adaptation.buffer()
        self._update_adaptation(adaptation, buffer_summary=buffer_summary(buffer))
        extant = self._actor
        self._launch(adaptation, lambda: self._check_diagnosis(adaptation, buffer, extant))

    def _check_diagnosis(
        self, adaptation: Adaptation, buffer: TransitionBuffer, extant: BehaviourPolicy | None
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
                adaptation.scorer = self._scorer_name()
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

    def _unlink_checkpoint(self, adaptation: Adaptation, *, scorer: str | None) -> None:
        """Queue the write that makes the adaptation a ranking one again, with no checkpoint to resume from
        (the in-memory checkpoint figures are cleared by the writer, in order with the checkpoint writes)."""
        ref = adaptation.ref

        def work(store: LibraryStore) -> AdaptationRecord | None:
            if ref.value is None:
                return None
            adaptation.checkpoint_steps = adaptation.checkpoint_updates = None
            return store.update_adaptation(
                ref.value, status=AdaptationStatus.RANKING, scorer=scorer, chosen_policy_id=None,
                checkpoint_policy_id=None, progress=adaptation.progress(),
            )

        self.hub.outbox.submit(f"adaptation {ref.id} of {self.plant_id} ranks again", work)

    def _rank(
        self, adaptation: Adaptation, buffer: TransitionBuffer, extant: BehaviourPolicy | None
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
        settings = self.hub.settings
        twin = settings.adaptation is AdaptationMethod.TWIN and self.hub.pick is None
        scorer = adaptation.scorer or self._scorer_name()
        identification = adaptation.identified.result if adaptation.identified is not None else None
        if twin and (identification is None or not identification.explained):
            self._rank_untrusted(adaptation, buffer, candidates, extant is not None)
            return
        stage = RankStage(scorer, pick=self.hub.pick, rules=TWIN_RULES if twin else ())
        ranking = stage.run(StageInput(buffer, adaptation.fault, identification), candidates)
        best = ranking.chosen
        gate = twin_gate = None
        if twin:
            # a PPO policy is scored as it will fly: sampled when it is fine-tuned live (exploring)
            twin_gate = TwinGate(buffer, identification, horizon=settings.gate_horizon,
                                 margin=settings.gate_margin, evidence=settings.gate_evidence,
                                 rules=[c for c in ranking.candidates if c.kind == "rule"],
                                 policy_actions="sampled" if settings.live_exploration else "deterministic")
            twin_gate.adopt(ranking)  # scored as the gate scores (the default settings): not rolled out again
            gate, scored = self._gate(twin_gate, ranking.candidates, self._ranked_scores(ranking))
            best = gate.choice
        with self._lock:
            if not self._current(adaptation):
                return
            adaptation.ranking = ranking.records
            if gate is not None:
                adaptation.gate = gate.record
        logger.info(
            "plant %s: ranked %d candidates with %s, chose %s (%s)", self.plant_id, len(ranking.candidates),
            ranking.scorer, best.name, f"policy {best.policy_id}" if best.kind == "policy" else "a rule",
        )
        if gate is not None:
            assert twin_gate is not None
            extant_candidate = candidates[0] if extant is not None else None
            skip = self._rehearsal_skipped(ranking, identification)
            if skip is None:
                self._rehearse(adaptation, buffer, ranking, gate, identification, extant_candidate,
                               twin_gate=twin_gate, scored=scored)
            else:
                with self._lock:
                    if not self._current(adaptation):
                        return
                    adaptation.rehearsal = {"status": "skipped", "reason": skip}
                self._gated(adaptation, scored, gate, identification, twin_gate=twin_gate)
            return
        if best.policy_id is None:
            raise RuntimeError("the chosen (extant) policy is not in the library, so it cannot be fine-tuned")
        self._prepare_tuner(adaptation, best.policy_id)

    def _rank_untrusted(
        self, adaptation: Adaptation, buffer: TransitionBuffer, candidates: list[Candidate], has_extant: bool,
    ) -> None:
        """``FTC_ADAPTATION=twin`` when identification failed or the fault family does not explain the
        buffer (issue 13, point 5): the twin is not trusted, so neither its ranking, its rules, its
        rehearsal nor its gate are. The library and the extant policy are ranked model-free with
        ``FTC_UNTRUSTED_SCORER`` (``extant`` by default, and when that names the twin's: the extant
        policy keeps the plant; ``importance`` swaps when the buffer shows another is better), the pick
        flies as the paper's path does (fine-tuned live; or, without live exploration, its deterministic
        action), and a live gate against the extant policy watches it (:meth:`_new_live_gate`)."""
        settings = self.hub.settings
        named = settings.untrusted_scorer
        scorer = named if named != TWIN_SCORER else UNTRUSTED_SCORER
        ranking = RankStage(scorer).run(StageInput(buffer, adaptation.fault), candidates)
        pick = ranking.chosen
        extant = candidates[0] if has_extant else None
        record = adaptation.identification or {}
        reason = (f"identification failed ({record['error']})" if "error" in record
                  else "the fault family does not explain the buffer")
        monitor = None
        if extant is not None and pick is not extant:
            monitor = self._new_live_gate(adaptation, pick, extant, buffer)
        gate: dict[str, Any] = {
            "choice": pick.name, "kind": pick.kind, "policy_id": pick.policy_id, "twin_trusted": False,
            "reason": f"{reason}: the twin is not trusted; ranked with {scorer}, gated live against the "
                      "extant policy",
            "scorer": scorer,
            "live_gate": None if monitor is None else {
                k: monitor[k] for k in ("against", "basis", "extant_reward_per_step", "extant_missing_steps",
                                        "tolerance", "episodes_needed")},
        }
        if monitor is None:
            gate["live_gate_off"] = ("the pick is the extant policy" if extant is not None and pick is extant
                                     else "FTC_MONITOR_EPISODES is 0" if extant is not None
                                     else "no extant policy")
        with self._lock:
            if not self._current(adaptation):
                return
            adaptation.scorer = scorer
            adaptation.ranking = ranking.records
            adaptation.gate = gate
            adaptation.rehearsal = {"status": "skipped", "reason": f"{reason}: there is no twin to trust"}
            adaptation.fallback = (extant, None, None) if monitor is not None else None
            adaptation.monitor = monitor
        self._update_adaptation(adaptation, scorer=scorer, scores=ranking.records)
        logger.info("plant %s: adaptation %d: %s; ranked %d candidates with %s, chose %s", self.plant_id,
                    adaptation.ref.id, reason, len(ranking.candidates), scorer, pick.name)
        if not settings.live_exploration:
            self._fly_policy(adaptation, pick.policy_id, None)
            return
        if pick.policy_id is None:
            raise RuntimeError("the chosen (extant) policy is not in the library, so it cannot be fine-tuned")
        self._prepare_tuner(adaptation, pick.policy_id)

    def _new_live_gate(
        self, adaptation: Adaptation, pick: Candidate, extant: Candidate, buffer: TransitionBuffer,
    ) -> dict[str, Any] | None:
        """The live gate of an untrusted twin (None when ``FTC_MONITOR_EPISODES`` is 0): the live monitor,
        judging each live episode the pick flew whole against the extant policy's own live record on the
        same fault, the buffer.

        The basis is the reward per step, counted the same way on both sides: an episode that ends early
        (a wing empty) counts the steps it missed, up to a whole episode (``MAX_EPISODE_STEPS``), as
        steps of no reward, so ending early is never a gain. The extant policy's is its buffer's (its N
        sampled transitions right after the event: their rewards over N plus the missed steps of the
        episodes that ended early in it); a live episode's is its return over its steps plus its missed
        ones. Clearly worse: below the extant's by more than ``FTC_MONITOR_TOLERANCE`` of its magnitude;
        M in a row roll back to the extant policy. Per step rather than per episode because the buffer
        need not hold a whole episode; its states should span one (N >= 300, as the default 500 does)
        for the two to cover the same levels."""
        settings = self.hub.settings
        if settings.monitor_episodes <= 0 or len(buffer) == 0:
            return None
        missing = adaptation.buffer_missing_steps
        return {
            "flying": pick.name, "basis": "extant", "against": extant.name,
            "extant_reward_per_step": float(np.sum(buffer.rewards)) / (len(buffer) + missing),
            "extant_missing_steps": missing,
            "tolerance": settings.monitor_tolerance, "episodes_needed": settings.monitor_episodes,
            "episodes": [], "consecutive_worse": 0, "rollback": None,
            "_return": 0.0, "_steps": 0, "_whole": False,
        }

    def _mpc_allowed(self) -> bool:
        """Whether one more plant may fly MPC (``FTC_MAX_MPC_PLANTS``; this plant's own MPC counts)."""
        return self.hub.mpc_plants() - (self.flying == "mpc") < self.hub.settings.max_mpc_plants

    # -------------------------------------------------------------------------- rehearsal and gate
    @staticmethod
    def _ranked_scores(ranking: Ranking) -> dict[int, float]:
        """The ranking's score of each of its candidates, by the candidate's identity."""
        assert ranking.result is not None
        scores = ranking.result.scores
        return {id(c): float(score) for c, score in zip(ranking.candidates, scores, strict=True)}

    def _gate(
        self, twin_gate: TwinGate, candidates: list[Candidate], ranked: dict[int, float],
    ) -> tuple[Gate, Ranking]:
        """The gate's decision among the PPO policies of ``candidates`` and the rules, every one scored by
        the twin over ``FTC_GATE_HORIZON`` steps (in the adaptation's worker, never the control thread),
        and the pool it chose from with those scores (the fallback is chosen on them too). The record lists
        every candidate's gate score beside its ranking score (``ranked``, by candidate identity) and the
        gate's wall time."""
        started = time.perf_counter()
        gate, scored = twin_gate.run([c for c in candidates if c.kind == "policy"],
                                     allow_mpc=self._mpc_allowed())
        gate.record["wall_s"] = round(time.perf_counter() - started, 6)
        assert scored.result is not None
        intervals = scored.result.intervals or [None] * len(scored.candidates)
        gate.record["candidates"] = [
            {"name": c.name, "kind": c.kind, "policy_id": c.policy_id, "score": ranked.get(id(c)),
             "gate_score": float(score),
             "gate_interval": None if interval is None else [float(v) for v in interval]}
            for c, score, interval in zip(scored.candidates, scored.result.scores, intervals, strict=True)
        ]
        return gate, scored

    def _rehearsal_skipped(self, ranking: Ranking, identification: Any) -> str | None:
        """Why no rehearsal follows this ranking (None: one does)."""
        if self.hub.settings.rehearsal_steps <= 0:
            return "FTC_REHEARSAL_STEPS is 0"
        if identification is None:
            return "no identification: there is no twin to rehearse on"
        if not identification.explained:
            return "the fault family does not explain the buffer: the twin is not trusted"
        if ranking.chosen.kind != "policy":
            return "the ranking holds no PPO policy"
        if ranking.chosen.policy_id is None:
            return "the best-ranked policy (the extant one) is not in the library yet"
        return None

    def _fly_interim(self, adaptation: Adaptation, choice: Candidate, actor: BehaviourPolicy | None) -> None:
        """While the rehearsal runs, the ranking's best controller flies (under the plant's lock): a rule,
        or (``actor``) a library policy's deterministic action. The steps count in the budget."""
        adaptation.rule = choice if choice.kind == "rule" else None
        adaptation.fixed_policy = None if choice.kind == "rule" else actor
        self._pending = None
        self.telemetry.mark("interim", choice.name, {"kind": choice.kind, "policy_id": choice.policy_id})
        self._update_adaptation(adaptation, status=AdaptationStatus.REHEARSING, scores=adaptation.ranking,
                                progress=adaptation.progress())

    def _fixed_actor(self, policy_id: int | None, model: Any) -> BehaviourPolicy:
        """The behaviour copy that flies a policy unchanged: ``model``'s (not in the library), else the
        library policy's shared one, else (the extant policy, not stored) the plant's own."""
        if model is not None:
            return BehaviourPolicy(model, policy_id=policy_id, exact=self.hub.settings.lockstep)
        if policy_id is not None:
            return self.hub.actor_for(policy_id)
        if self._actor is None:
            raise RuntimeError("no policy to fly")
        return self._actor

    def _rehearse(
        self, adaptation: Adaptation, buffer: TransitionBuffer, ranking: Ranking, gate: Gate,
        identification: Any, extant: Candidate | None, *, twin_gate: TwinGate, scored: Ranking,
    ) -> None:
        """REHEARSING: fine-tune the best-ranked PPO policy on the twin, off the serving thread and the
        plant's lock (a process of its own; inline in lockstep), while the first gate's choice flies;
        then GATING among the rehearsed policy, its start, the rules and the extant policy (``twin_gate``:
        scored over the gate's horizon; ``scored``: the first gate's pool, what flies when no rehearsal
        comes back)."""
        settings = self.hub.settings
        start = ranking.chosen
        interim = None if gate.choice.kind == "rule" else self._fixed_actor(gate.choice.policy_id, None)
        with self._lock:
            if not self._current(adaptation):
                return
            self._fly_interim(adaptation, gate.choice, interim)
        metrics.ADAPTATIONS.labels(state="rehearsing").inc()
        runner = self.hub.rehearsals
        if not runner.acquire():
            with self._lock:
                if not self._current(adaptation):
                    return
                adaptation.rehearsal = {
                    "status": "skipped", "start": start.name,
                    "reason": f"{runner.running} rehearsals already run (FTC_MAX_REHEARSALS={runner.slots})",
                }
            logger.info("plant %s: adaptation %d skips its rehearsal (%s)", self.plant_id, adaptation.ref.id,
                        adaptation.rehearsal["reason"])
            self._gated(adaptation, scored, gate, identification, twin_gate=twin_gate)
            return
        job = RehearsalJob(
            start=self._start_archive(start), start_name=start.name, identification=identification,
            buffer=buffer,
            settings=RehearsalSettings(
                steps=settings.rehearsal_steps, wall_s=settings.rehearsal_wall_s,
                imitation=settings.rehearsal_imitation,
                imitation_rounds=settings.rehearsal_imitation_rounds,
                seed=settings.seed if settings.seed is not None else 0,
            ),
            score_settings=get_scorer(TWIN_SCORER).settings,
        )
        outcome: RehearsalOutcome | None = None
        try:
            outcome, wall = runner.run(job, cancelled=lambda: not self._current(adaptation))
            record: dict[str, Any] = {"status": "done", **outcome.record, "process_wall_s": wall,
                                      "score": outcome.score, "interval": list(outcome.interval)}
        except RehearsalCancelled:
            return
        except RehearsalError as exc:
            logger.error("plant %s: the rehearsal of adaptation %d failed: %s", self.plant_id,
                         adaptation.ref.id, exc)
            record = {"status": "timed out" if isinstance(exc, RehearsalTimeout) else "failed",
                      "start": start.name, "error": str(exc)[-2000:]}
        finally:
            runner.release()
        with self._lock:
            if not self._current(adaptation):
                return
            record["interim_steps"] = adaptation.steps
            adaptation.rehearsal = record
            adaptation.state = AdaptationStatus.GATING
        self._update_adaptation(adaptation, status=AdaptationStatus.GATING, progress=adaptation.progress())
        if outcome is None:
            self._gated(adaptation, scored, gate, identification, twin_gate=twin_gate)
            return
        from library_store import serialization

        model = serialization.load_ppo(outcome.archive)
        rehearsed = Candidate(start.policy_id, model, f"rehearsed {start.name}")
        ranked = {**self._ranked_scores(ranking), id(rehearsed): float(outcome.score)}
        # the start policy stays a candidate: a rehearsal only adds one (on 3 of 20 composite faults its
        # rehearsed copy scored below MPC on the twin while the start itself beat MPC live)
        pool = [rehearsed, start] + ([extant] if extant is not None and extant is not start else [])
        decision, final = self._gate(twin_gate, pool, ranked)
        decision.record.update(stage="after rehearsal", interim=gate.record)
        assert final.result is not None
        gate_scores = {id(c): float(s) for c, s in zip(final.candidates, final.result.scores, strict=True)}
        rehearsed_score = gate_scores[id(rehearsed)]
        best_policy = max(gate_scores[id(c)] for c in final.candidates if c.kind == "policy")
        with self._lock:
            if not self._current(adaptation):
                return
            adaptation.gate = decision.record
            if rehearsed_score >= best_policy:  # the rehearsed policy is the best PPO policy found
                adaptation.best_ppo = {
                    "archive": outcome.archive, "model": model, "parent_id": start.policy_id,
                    "twin": {"score": outcome.score, "interval": list(outcome.interval),
                             "gate_score": rehearsed_score, "gate_horizon": twin_gate.horizon,
                             "return_before": record.get("twin_return_before"),
                             "return_after": record.get("twin_return_after")},
                }
        logger.info(
            "plant %s: adaptation %d rehearsed %s on the twin (%s, %.1f s): score %.2f; the gate chose %s",
            self.plant_id, adaptation.ref.id, start.name, record.get("stopped_by"), record["process_wall_s"],
            outcome.score, decision.choice.name,
        )
        self._gated(adaptation, final, decision, identification, rehearsed=rehearsed, twin_gate=twin_gate)
        flies_unchanged = decision.choice.kind == "rule" or not settings.live_exploration
        if flies_unchanged and settings.twin_learning_rounds > 0:
            is_rule = decision.choice.kind == "rule"
            self._learn_on_twin(adaptation, TwinLearning(
                archive=outcome.archive, start=start, rule=decision.choice, twin_gate=twin_gate,
                identification=identification, buffer=buffer, extant=extant,
                ranked=self._ranked_scores(ranking),
                record={"rounds_planned": settings.twin_learning_rounds, "status": "learning",
                        "rule": decision.choice.name if is_rule else None, "flying": decision.choice.name,
                        "start": rehearsed.name, "rounds": [], "steps": 0, "wall_s": 0.0, "took_over": None,
                        "stopped_by": None},
            ))

    # ------------------------------------------- twin learning while a controller flies unchanged
    def _learn_on_twin(self, adaptation: Adaptation, learning: TwinLearning) -> None:
        """A controller flies unchanged after the rehearsal (a rule, or without live exploration a PPO
        policy's deterministic action; ``learning.rule`` is that controller's candidate, whichever it is):
        the rehearsed policy goes on learning on the twin, round after round (``FTC_TWIN_LEARNING_ROUNDS``),
        each a rehearsal from the previous round's policy (imitation off) followed by the gate, until a
        policy beats the flying controller there and takes over. The rounds run here, in the adaptation's
        worker (rehearsal process), back to back; in lockstep one round runs inline at each end of a live
        episode the controller flew (:meth:`_complete_transition`)."""
        with self._lock:
            if not self._current(adaptation) or adaptation.finishing or not self._flies(adaptation, learning):
                return
            adaptation.twin_learning = learning.record
            adaptation.twin_learner = learning
        self._write_progress(adaptation)
        if self.hub.settings.lockstep:
            return
        while self._twin_round(adaptation, learning):
            pass

    def _twin_stop_reason(self, adaptation: Adaptation, learning: TwinLearning) -> str | None:
        """Why the twin learning rounds must stop now (None: they may go on)."""
        if not self._current(adaptation):
            return "cancelled"  # superseded by a new fault event, or the controller is closing
        if adaptation.twin_learner is not learning:
            return learning.record.get("stopped_by") or "stopped"
        if adaptation.finishing:
            return "budget"
        if not self._flies(adaptation, learning) or (adaptation.monitor or {}).get("rollback") is not None:
            return "rollback"
        return None

    @staticmethod
    def _flies(adaptation: Adaptation, learning: TwinLearning) -> bool:
        """Whether the controller the twin learning rounds started under still flies unchanged: the rule
        itself, or (a PPO policy flying its deterministic action) a policy with no live fine-tuning (a
        rollback, which changes the policy, is told by the monitor)."""
        if learning.rule.kind == "rule":
            return adaptation.rule is learning.rule
        return adaptation.rule is None and adaptation.fixed_policy is not None and adaptation.tuner is None

    def _stop_twin_learning(self, adaptation: Adaptation, reason: str) -> None:
        """End the twin learning rounds (under the plant's lock): ``reason`` is recorded as ``stopped_by``;
        a round in flight is cancelled (its rehearsal process killed)."""
        learning = adaptation.twin_learner
        if learning is None:
            return
        adaptation.twin_learner = None
        if learning.record["status"] == "learning":
            learning.record.update(status="stopped", stopped_by=reason,
                                   stopped_after_steps=adaptation.steps_offset + adaptation.steps)

    def _twin_round(self, adaptation: Adaptation, learning: TwinLearning) -> bool:
        """One twin learning round, then the gate over its policy, the rules (their scores reused), the
        extant policy and, when a PPO policy flies, that policy; under a rule the gate's choice takes over
        when it is a policy; under a PPO policy the round's policy takes over when the gate chooses it and
        its gate score beats the flying policy's (PPO against PPO: no margin). True: another round may
        follow. The gate is the twin's current one (a re-identification may have replaced it)."""
        settings = self.hub.settings
        record = learning.record
        round_ = learning.done + 1
        with self._lock:
            reason = self._twin_stop_reason(adaptation, learning)
            if reason is not None:
                self._stop_twin_learning(adaptation, reason)
                return False
        runner = self.hub.rehearsals
        if not runner.acquire():
            with self._lock:
                record["rounds"].append({"round": round_, "status": "skipped", "reason":
                                         f"{runner.running} rehearsals already run "
                                         f"(FTC_MAX_REHEARSALS={runner.slots})"})
                self._stop_twin_learning(adaptation, "skipped")
            self._write_progress(adaptation)
            return False
        seed = settings.seed if settings.seed is not None else 0
        job = RehearsalJob(
            start=learning.archive, start_name=f"{learning.start.name}, twin round {round_ - 1}",
            identification=learning.identification, buffer=learning.buffer,
            settings=RehearsalSettings(steps=settings.rehearsal_steps, wall_s=settings.rehearsal_wall_s,
                                       imitation=False, seed=seed + round_),
            score_settings=get_scorer(TWIN_SCORER).settings,
        )
        try:
            outcome, wall = runner.run(
                job, cancelled=lambda: self._twin_stop_reason(adaptation, learning) is not None)
        except RehearsalCancelled:
            with self._lock:
                reason = self._twin_stop_reason(adaptation, learning) or "cancelled"
                self._stop_twin_learning(adaptation, reason)
            self._write_progress(adaptation)
            return False
        except RehearsalError as exc:
            logger.error("plant %s: twin learning round %d of adaptation %d failed: %s", self.plant_id,
                         round_, adaptation.ref.id, exc)
            with self._lock:
                record["rounds"].append({
                    "round": round_, "status": "timed out" if isinstance(exc, RehearsalTimeout) else "failed",
                    "error": str(exc)[-2000:]})
                self._stop_twin_learning(adaptation, "failed")
            self._write_progress(adaptation)
            return False
        finally:
            runner.release()
        from library_store import serialization

        model = serialization.load_ppo(outcome.archive)
        policy = Candidate(learning.start.policy_id, model, f"{learning.start.name}, twin round {round_}")
        flying = learning.rule  # the controller flying unchanged: a rule, or a PPO policy
        under_rule = flying.kind == "rule"
        pool = [policy] + ([flying] if not under_rule and flying is not learning.extant else [])
        pool += [learning.extant] if learning.extant is not None else []
        twin_gate = learning.twin_gate
        decision, final = self._gate(twin_gate, pool, {**learning.ranked, id(policy): outcome.score})
        assert final.result is not None
        gate_scores = {id(c): float(s) for c, s in zip(final.candidates, final.result.scores, strict=True)}
        policy_score = gate_scores[id(policy)]
        flying_score = gate_scores.get(id(flying))
        entry: dict[str, Any] = {
            "round": round_, "status": "done", "twin_score": policy_score,
            "rule": flying.name if under_rule else None, "rule_score": flying_score if under_rule else None,
            "flying": flying.name, "flying_score": flying_score, "choice": decision.choice.name,
            "score": outcome.score, "interval": list(outcome.interval),
            "twin_return_before": outcome.record.get("twin_return_before"),
            "twin_return_after": outcome.record.get("twin_return_after"),
            "steps": outcome.record.get("steps"), "updates": outcome.record.get("updates"),
            "stopped_by": outcome.record.get("stopped_by"), "wall_s": outcome.record.get("wall_s"),
            "process_wall_s": wall, "gate_wall_s": decision.record.get("wall_s"),
        }
        take = False
        with self._lock:
            reason = self._twin_stop_reason(adaptation, learning)
            entry["after_steps"] = adaptation.steps_offset + adaptation.steps
            record["rounds"].append(entry)
            record["steps"] += int(entry["steps"] or 0)
            record["wall_s"] += float(wall)
            if reason is not None:  # it ended meanwhile: its result is recorded, nothing more
                entry["status"] = "done, not used"
                self._stop_twin_learning(adaptation, reason)
                return False
            learning.done, learning.archive = round_, outcome.archive
            best = adaptation.best_ppo
            extant_score = (gate_scores.get(id(learning.extant), -np.inf) if learning.extant is not None
                            else -np.inf)
            best_score = best["twin"].get("gate_score", -np.inf) if best is not None else -np.inf
            if under_rule:
                take = decision.choice.kind == "policy"
            else:
                take = decision.choice is policy and policy_score > (flying_score or -np.inf)
            if (take and decision.choice is policy) or policy_score >= max(extant_score, best_score):
                adaptation.best_ppo = {
                    "archive": outcome.archive, "model": model, "parent_id": learning.start.policy_id,
                    "twin": {"score": outcome.score, "interval": list(outcome.interval),
                             "gate_score": policy_score, "gate_horizon": twin_gate.horizon,
                             "return_before": entry["twin_return_before"],
                             "return_after": entry["twin_return_after"], "twin_learning_round": round_},
                }
                entry["best_ppo"] = True
            if take:
                record.update(status="took over", took_over={
                    "round": round_, "after_steps": entry["after_steps"], "policy": decision.choice.name,
                    "from": flying.name})
                previous = adaptation.monitor
                if previous is not None:  # the monitor of what flew before (a rule's, or a policy's)
                    record["rule_monitor" if under_rule else "flying_monitor"] = copy.deepcopy(
                        {k: v for k, v in previous.items() if not k.startswith("_")})
                decision.record.update(stage=f"twin learning round {round_}", after_rehearsal=adaptation.gate)
                adaptation.gate = decision.record
                adaptation.twin_learner = None
            elif round_ >= record["rounds_planned"]:
                record.update(status="rule kept" if under_rule else "policy kept", stopped_by="rounds")
                adaptation.twin_learner = None
        self._write_progress(adaptation)
        logger.info("plant %s: adaptation %d: twin learning round %d: the policy scores %.2f on the twin "
                    "against %s's %s; the gate chose %s", self.plant_id, adaptation.ref.id, round_,
                    policy_score, flying.name, flying_score, decision.choice.name)
        if take:
            self.telemetry.mark("takeover", decision.choice.name, dict(record["took_over"]))
            self._gated(adaptation, final, decision, learning.identification, rehearsed=policy,
                        twin_gate=twin_gate)
            return False
        return round_ < record["rounds_planned"]

    def _start_archive(self, start: Candidate) -> bytes:
        """The SB3 zip of a ranking's library candidate (its artifact, sha256 checked when first read)."""
        if start.policy_id is None:
            raise ValueError(f"candidate {start.name!r} is not in the library: it has no artifact")
        return self.hub._artifact(start.policy_id)

    def _gated(
        self, adaptation: Adaptation, ranking: Ranking, gate: Gate, identification: Any, *,
        rehearsed: Candidate | None = None, twin_gate: TwinGate | None = None,
    ) -> None:
        """What the gate chose flies: a rule; a PPO policy fine-tuned live (put to ``twin_gate`` again by
        the fine-tuning check); or, without live exploration, a PPO policy's deterministic action. The
        gate's best other controller is the monitor's fallback."""
        choice = gate.choice
        fallback = None
        other = gate_fallback(ranking, choice, self.hub.settings.gate_margin,
                              allow_mpc=gate.record.get("mpc_allowed", True))
        if other is not None:
            candidate, score = other
            fallback = (candidate, score, candidate.policy if candidate is rehearsed else None)
        model = rehearsed.policy if rehearsed is not None and choice is rehearsed else None
        watched = choice.kind == "rule" or not self.hub.settings.live_exploration
        monitor = self._new_monitor(choice, fallback, identification) if watched else None
        with self._lock:
            if not self._current(adaptation):
                return
            adaptation.fallback = fallback
            if fallback is not None:
                adaptation.gate = {**(adaptation.gate or {}), "fallback": {
                    "name": fallback[0].name, "kind": fallback[0].kind, "policy_id": fallback[0].policy_id,
                    "score": fallback[1]}}
            adaptation.steps_offset += adaptation.steps  # the interim steps are spent budget
            adaptation.steps = 0
            adaptation.monitor = monitor
            if watched:  # it flies unchanged on the trusted twin: re-identified from live data
                self._watch_twin(adaptation, identification, choice.policy,
                                 fallback[0].policy if fallback is not None else None)
            elif (state := live_reidentification(adaptation)) is not None:
                state.active = False  # PPO explores live from now on (a takeover): no more refits
        if choice.kind == "rule":
            self._fly_rule(adaptation, choice)
        elif not self.hub.settings.live_exploration:
            self._fly_policy(adaptation, choice.policy_id, model)
        else:  # no monitor: PPO explores live, and its sampled returns are not what the twin predicts
            if model is None and choice.policy_id is None:
                raise RuntimeError(
                    "the chosen (extant) policy is not in the library, so it cannot be fine-tuned"
                )
            self._prepare_tuner(adaptation, choice.policy_id, model=model)
            self._start_finetune_checks(adaptation, twin_gate, choice, identification)

    def _fly_policy(self, adaptation: Adaptation, policy_id: int | None, model: Any) -> None:
        """No live exploration: the gated PPO policy flies its deterministic action for the budget (nothing
        learns on live data); at its end the best PPO policy found is consolidated, or the flown library
        policy becomes the plant's active one."""
        self._fly_unchanged(adaptation, None, self._fixed_actor(policy_id, model), policy_id)

    def _fly_unchanged(self, adaptation: Adaptation, rule: Any, actor: Any, policy_id: int | None) -> None:
        """What the gate chose flies unchanged from now on (a rule, or a PPO policy's deterministic
        ``actor``): the plant's mode, the telemetry's mark, the adaptation's record; a budget already
        spent finishes at once."""
        with self._lock:
            if not self._current(adaptation) or adaptation.finishing:
                return
            adaptation.rule, adaptation.fixed_policy = rule, actor
            adaptation.chosen_policy_id = policy_id
            self._pending = None
            self._set_mode(Mode.ADAPTING)
            flying = rule.name if rule is not None else "policy"
            self.telemetry.mark("gate", flying, dict(adaptation.gate or {}))
            metrics.ADAPTATIONS.labels(state="adapting").inc()
            self._update_adaptation(
                adaptation, status=AdaptationStatus.ADAPTING, chosen_policy_id=policy_id,
                scores=adaptation.ranking, progress=adaptation.progress(),
            )
            if adaptation.steps_offset + adaptation.steps >= adaptation.budget:
                self._finish_fixed(adaptation)

    # ------------------------------------------------------------------------ fine-tuning check
    def _start_finetune_checks(
        self, adaptation: Adaptation, twin_gate: TwinGate | None, choice: Candidate, identification: Any
    ) -> None:
        """The gated PPO policy is fine-tuned live on the trusted twin: every ``FTC_FINETUNE_CHECK_EVERY``
        live steps (0: never) its gate is asked again (:meth:`_finetune_check`)."""
        every = self.hub.settings.finetune_check_every
        if every <= 0 or twin_gate is None or identification is None:
            return
        with self._lock:
            if not self._current(adaptation) or adaptation.tuner is None or adaptation.finishing:
                return
            adaptation.check_gate, adaptation.check_identification = twin_gate, identification
            adaptation.check_next = adaptation.steps + every
            adaptation.finetune_check = {
                "every": every, "policy": choice.name, "policy_id": choice.policy_id,
                "margin": self._check_margin(twin_gate), "checks": [], "switch": None,
            }

    def _check_margin(self, twin_gate: TwinGate) -> float:
        margin = self.hub.settings.finetune_check_margin
        return twin_gate.margin if margin is None else float(margin)

    def _due_finetune_check(self, adaptation: Adaptation, tuner: OnlineFineTuner) -> None:
        """Count a fine-tuned live step for the check (under the plant's lock); launch one when it is due
        and none runs (in the adaptation's worker; inline in lockstep)."""
        if adaptation.check_gate is None or adaptation.checking or adaptation.steps < adaptation.check_next:
            return
        if adaptation.steps_offset + adaptation.steps >= adaptation.budget:
            return  # the budget is spent: fine-tuning ends here anyway
        record = adaptation.finetune_check
        assert record is not None
        adaptation.checking = True
        adaptation.check_next = adaptation.steps + int(record["every"])
        behaviour, steps = tuner.behaviour, adaptation.steps_offset + adaptation.steps
        self._launch(adaptation, lambda: self._finetune_check(adaptation, tuner, behaviour, steps))

    def _finetune_check(
        self, adaptation: Adaptation, tuner: OnlineFineTuner, behaviour: BehaviourPolicy, steps: int
    ) -> None:
        """One fine-tuning check (:func:`~service.control.pipeline.finetune_check`): the policy as PPO has
        moved it (the weights answering steps when it was due) against the rules on the twin; when a
        rule now beats it beyond the margin, fine-tuning stops and the rule flies, watched by the live
        monitor, for the rest of the budget (recorded in ``finetune_check``, the telemetry and the log)."""
        gate, record = adaptation.check_gate, adaptation.finetune_check
        if gate is None or record is None:
            return
        try:
            candidate = Candidate(record["policy_id"], behaviour.policy, record["policy"])
            rule, outcome = finetune_check(gate, candidate, allow_mpc=self._mpc_allowed(),
                                           margin=record["margin"])
            monitor = None
            if rule is not None:  # the rule's live monitor: its prediction, off the plant's lock
                monitor = self._new_monitor(rule, None, adaptation.check_identification)
        except Exception as exc:  # noqa: BLE001 - a check that cannot run leaves the fine-tuning as it is
            logger.exception("plant %s: adaptation %d: the fine-tuning check failed; no more checks",
                             self.plant_id, adaptation.ref.id)
            with self._lock:
                adaptation.checking = False
                if self._current(adaptation):
                    adaptation.check_gate = None
                    record["error"] = f"{type(exc).__name__}: {exc}"[-2000:]
            return
        with self._lock:
            adaptation.checking = False
            if not self._current(adaptation) or adaptation.tuner is not tuner or adaptation.finishing:
                return
            entry = {"after_steps": steps, "weights_version": behaviour.version, **outcome}
            record["checks"].append(entry)
            del record["checks"][:-MONITOR_KEPT]
            if rule is None:
                self._write_progress(adaptation)
                return
            self._switch_to_rule(adaptation, rule, entry, monitor)

    def _switch_to_rule(
        self, adaptation: Adaptation, rule: Candidate, entry: dict[str, Any], monitor: dict[str, Any] | None
    ) -> None:
        """A fine-tuning check found a rule ahead (under the plant's lock): the tuner is dropped and the
        rule flies unchanged from the next step, as a rule the gate chose does (the live monitor, the
        re-identification from live data); the best PPO policy found is still consolidated at the end."""
        record = adaptation.finetune_check
        assert record is not None
        event = {"after_steps": entry["after_steps"], "from": record["policy"], "to": rule.name,
                 "score": entry["score"], "rule_score": entry["rule_score"], "paired_se": entry["paired_se"],
                 "margin": entry["margin"], "weights_version": entry["weights_version"]}
        record["switch"] = event
        identification = adaptation.check_identification
        adaptation.check_gate = None  # nothing more to check: nothing learns live from now on
        adaptation.rule, adaptation.fixed_policy = rule, None
        adaptation.fallback = None
        adaptation.monitor = monitor
        self._drop_tuner(adaptation)  # (its write carries the record)
        self._watch_twin(adaptation, identification, rule.policy, None)
        self._pending = None
        self.telemetry.mark("switch", rule.name, dict(event))
        metrics.ADAPTATIONS.labels(state="switched").inc()
        logger.warning("plant %s: adaptation %d stops fine-tuning %s after %d steps: on the twin %s now "
                       "beats it beyond the margin (%.2f against %.2f); %s flies", self.plant_id,
                       adaptation.ref.id, record["policy"], event["after_steps"], rule.name,
                       event["rule_score"], event["score"], rule.name)
        if adaptation.steps_offset + adaptation.steps >= adaptation.budget:
            self._finish_fixed(adaptation)

    # ------------------------------------------------------------------------------ live monitor
    def _new_monitor(self, choice: Candidate, fallback: Any, identification: Any) -> dict[str, Any] | None:
        """The live monitor of a controller flying unchanged (None when ``FTC_MONITOR_EPISODES`` is 0 or
        there is no twin): the twin's prediction of its live episode return and of the fallback's
        (:func:`predicted_episode_returns`), computed here, off the plant's lock."""
        settings = self.hub.settings
        if settings.monitor_episodes <= 0 or identification is None:
            return None
        return {
            **monitor_prediction(choice, fallback[0] if fallback is not None else None, identification),
            "tolerance": settings.monitor_tolerance, "episodes_needed": settings.monitor_episodes,
            "episodes": [], "consecutive_worse": 0, "rollback": None,
            "_return": 0.0, "_steps": 0, "_whole": False,
        }

    def _monitor_step(self, adaptation: Adaptation, reward: float, done: bool, missing: int = 0) -> None:
        """Count one live transition of the controller flying unchanged; at the end of an episode it flew
        whole, compare its return with the twin's prediction; roll back to the gate's fallback after M
        clearly worse episodes in a row (under the plant's lock)."""
        monitor = adaptation.monitor
        if monitor is None:
            return
        monitor["_return"] += float(reward)
        monitor["_steps"] += 1
        if not done:
            return
        steps, total, whole = monitor["_steps"], monitor["_return"], monitor["_whole"]
        monitor.update(_return=0.0, _steps=0, _whole=True)  # the next episode starts under it
        if not whole:
            return  # it started under another controller
        if monitor.get("basis") == "extant":  # the live gate of an untrusted twin
            if monitor["rollback"] is not None:
                return  # the extant policy flies again: it is its own reference
            reference = monitor["extant_reward_per_step"]
            per_step = total / (steps + missing)
            worse = clearly_worse(per_step, reference, monitor["tolerance"])
            monitor["episodes"].append({"steps": steps, "missing_steps": missing, "live_return": total,
                                        "reward_per_step": per_step, "extant_reward_per_step": reference,
                                        "clearly_worse": worse, "flying": monitor["flying"]})
        else:
            predicted = monitor["predicted_return"]
            worse = clearly_worse(total, predicted, monitor["tolerance"])
            monitor["episodes"].append({"steps": steps, "live_return": total, "predicted_return": predicted,
                                        "clearly_worse": worse, "flying": monitor["flying"]})
        del monitor["episodes"][:-MONITOR_KEPT]
        monitor["consecutive_worse"] = monitor["consecutive_worse"] + 1 if worse else 0
        if monitor["consecutive_worse"] >= monitor["episodes_needed"] and monitor["rollback"] is None:
            self._roll_back(adaptation, monitor)
        self._write_progress(adaptation)

    def _roll_back(self, adaptation: Adaptation, monitor: dict[str, Any]) -> None:
        """The live plant did clearly worse than the twin predicted: the gate's fallback flies unchanged
        from now on (once per adaptation; recorded in the monitor and the telemetry)."""
        fallback = adaptation.fallback
        self._stop_twin_learning(adaptation, "rollback")  # what flies now is the fallback
        judged = monitor["episodes"][-monitor["consecutive_worse"]:]
        event: dict[str, Any] = {
            "after_steps": adaptation.steps_offset + adaptation.steps, "from": monitor["flying"],
            "episodes": monitor["consecutive_worse"],
            "live_returns": [e["live_return"] for e in judged],
        }
        if monitor.get("basis") == "extant":
            event["reward_per_step"] = [e["reward_per_step"] for e in judged]
            event["extant_reward_per_step"] = monitor["extant_reward_per_step"]
        else:
            event["predicted_return"] = monitor["predicted_return"]
        if fallback is None:
            event["to"] = None
            event["note"] = "the gate had no other controller: nothing to roll back to"
            monitor["rollback"] = event
            return
        candidate, score, model = fallback
        if candidate.kind == "rule":
            adaptation.rule, adaptation.fixed_policy = candidate, None
        else:
            if model is None and candidate.policy_id is None:
                model = candidate.policy  # the extant policy, not stored
            adaptation.rule = None
            adaptation.fixed_policy = self._fixed_actor(candidate.policy_id, model)
            adaptation.chosen_policy_id = candidate.policy_id
        if adaptation.tuner is not None:  # it was fine-tuned live: that fine-tuning stops here
            self._drop_tuner(adaptation)  # (its write names the policy that flies now)
        elif candidate.kind != "rule":
            self._update_adaptation(adaptation, chosen_policy_id=candidate.policy_id)
        self._pending = None
        event.update(to=candidate.name, kind=candidate.kind, policy_id=candidate.policy_id, score=score)
        # from now on the fallback is watched against its own prediction (the rollback comes at an episode
        # end, so the next episode is the fallback's whole); the extant policy of a live gate is not
        monitor.update(rollback=event, flying=candidate.name, consecutive_worse=0)
        if monitor.get("basis") != "extant":
            monitor["predicted_return"] = monitor["fallback_predicted_return"]
        self.telemetry.mark("rollback", candidate.name, dict(event))
        metrics.ADAPTATIONS.labels(state="rolled_back").inc()
        against = "the extant policy" if monitor.get("basis") == "extant" else "the twin predicted"
        logger.warning("plant %s: adaptation %d rolled back from %s to %s: the live plant did clearly worse "
                       "than %s for %d episodes", self.plant_id, adaptation.ref.id,
                       event["from"], candidate.name, against, event["episodes"])

    def _drop_tuner(self, adaptation: Adaptation) -> None:
        """Stop the adaptation's live fine-tuning (a rollback, under the plant's lock): its updates still
        in flight are ignored, its checkpoints are unlinked and retired (a restart does not resume it)."""
        dropped = adaptation.tuner
        assert dropped is not None
        adaptation.tuner = None
        adaptation.updates_offset += dropped.updates  # the updates it made stay counted
        adaptation.token = next(self._tokens)  # the dropped tuner's updates are ignored from now on
        adaptation.generation += 1  # and its queued checkpoints are not written
        dropped.close(wait=False)
        ref = adaptation.ref

        def work(store: LibraryStore) -> AdaptationRecord | None:
            if ref.value is None:
                return None
            adaptation.checkpoint_steps = adaptation.checkpoint_updates = None
            return store.update_adaptation(
                ref.value, checkpoint_policy_id=None, chosen_policy_id=adaptation.chosen_policy_id,
                progress=adaptation.progress(),
            )

        self.hub.outbox.submit(f"adaptation {ref.id} of {self.plant_id} stops fine-tuning", work)
        self._retire_checkpoints(adaptation)

    # ------------------------------------------------------------- re-identification from live data
    def _watch_twin(self, adaptation: Adaptation, identification: Any, flying: Any, fallback: Any) -> None:
        """A controller flies unchanged on the trusted twin ``identification`` (under the plant's lock):
        re-identify from the live window every ``FTC_REIDENTIFY_EVERY`` steps (0: never). After a takeover
        the window, the step count and the record go on; the monitor's controllers are the new ones."""
        every = self.hub.settings.reidentify_every
        if every <= 0 or identification is None or not isinstance(adaptation, PlantAdaptation):
            return
        state = adaptation.reidentification
        if state is None:
            state = LiveReidentification(every, LiveWindow(self.hub.settings.buffer_steps), identification)
            adaptation.reidentification = state
        state.flying, state.fallback, state.active = flying, fallback, True

    def _live_window_step(
        self, adaptation: Adaptation, levels: np.ndarray, valves: np.ndarray, reward: float,
        next_levels: np.ndarray, done: bool, supplied: float,
    ) -> None:
        """Keep one live transition of a controller flying unchanged in the live window (under the plant's
        lock); every K of them, start a re-identification from the window in the adaptation's worker
        (inline in lockstep), unless the last one still runs (recorded as skipped)."""
        state = live_reidentification(adaptation)
        if state is None or not state.active:
            return
        state.window.add(levels, valves, reward, next_levels, done, 0.0, supplied)
        state.since += 1
        if state.since < state.every:
            return
        state.since = 0
        after = adaptation.steps_offset + adaptation.steps
        if state.running:
            state.record({"after_steps": after, "status": "skipped",
                          "reason": "the last re-identification still runs"})
            self._write_progress(adaptation)
            return
        state.running = True
        window = state.window.buffer()
        self._launch(adaptation, lambda: self._reidentify(adaptation, state, window, after))

    def _reidentify(
        self, adaptation: Adaptation, state: LiveReidentification, window: TransitionBuffer, after: int,
    ) -> None:
        """Re-identify the fault from the live ``window`` (:class:`ReidentifyStage`, off the plant's lock)
        and record it; an explained fit becomes the twin (:meth:`_adopt_twin`), an unexplained or failed
        one is recorded and the twin kept. Never fails the adaptation: an error is recorded."""
        settings = self.hub.settings
        started = time.perf_counter()
        try:
            out = ReidentifyStage(settings.sensor_noise).run(window, state.twin)
            entry = {"after_steps": after, "status": "replaced" if out.identification is not None else "kept",
                     **out.record}
            entry["fit_wall_s"] = entry.pop("wall_s")
            predictions = gate = None
            replanned: dict[int, Any] = {}
            monitor = adaptation.monitor
            if out.identification is not None:
                # MPC on the twin plans with the new twin from now on (flying, fallback, the rounds' gate)
                replanned = self._replanned_mpc(adaptation, out.identification.fault)
            if out.identification is not None and monitor is not None and monitor.get("basis") != "extant":
                predicting = time.perf_counter()  # (MPC's whole episodes: most of a refit's time)
                controllers = [state.flying] + ([state.fallback] if state.fallback is not None else [])
                controllers = [replanned[id(c)].policy if id(c) in replanned else c for c in controllers]
                predictions = predicted_episode_returns(controllers, out.identification)
                entry["prediction_s"] = round(time.perf_counter() - predicting, 6)
            if out.identification is not None:
                learning = adaptation.twin_learner
                if learning is not None:  # the next rounds' gate: the same controllers on the new twin
                    old = learning.twin_gate
                    rules = [replanned.get(id(c.policy), c) for c in old.rules]
                    gate = TwinGate(window, out.identification, horizon=old.horizon, margin=old.margin,
                                    rules=rules, policy_actions=old.policy_actions, objective=old.objective,
                                    evidence=old.evidence)
        except Exception as exc:  # noqa: BLE001 - the plant flies on whatever a refit does
            logger.exception("plant %s: re-identification of adaptation %d failed", self.plant_id,
                             adaptation.ref.id)
            out, entry = None, {"after_steps": after, "status": "failed", "error": f"{type(exc).__name__}: "
                                f"{exc}", "explained": False, "changed": None}
        entry["wall_s"] = round(time.perf_counter() - started, 6)
        with self._lock:
            state.running = False
            if not self._current(adaptation) or adaptation.finishing or not state.active:
                return  # it ended (or nothing flies unchanged any more) meanwhile: nothing to record
            if out is not None and out.identification is not None:
                self._adopt_twin(adaptation, state, out.identification, window, predictions or [], gate,
                                 entry, replanned)
            state.record(entry)
        self._write_progress(adaptation)
        logger.info("plant %s: adaptation %d re-identified %s from %d live steps after %d (explained %s, "
                    "changed %s): twin %s", self.plant_id, adaptation.ref.id,
                    (entry.get("fault") or {}).get("name", "nothing"), len(window), after,
                    entry.get("explained"), entry.get("changed"), entry["status"])

    def _replanned_mpc(self, adaptation: Adaptation, fault: Any) -> dict[int, Candidate]:
        """A new MPC rule candidate planning with ``fault`` for each MPC (on the twin) the adaptation may
        fly or gate with (what flies, the fallback, the twin learning rounds' rules), keyed by the id of
        the old one's policy."""
        olds = [adaptation.rule, adaptation.fallback[0] if adaptation.fallback is not None else None]
        if adaptation.twin_learner is not None:
            olds += list(adaptation.twin_learner.twin_gate.rules)
        replanned: dict[int, Candidate] = {}
        for old in olds:
            policy = getattr(old, "policy", None)
            if old is None or not isinstance(policy, ModelPredictive) or policy.plant_params is not None:
                continue
            if id(policy) not in replanned:
                mpc = ModelPredictive(fault, horizon=policy.horizon, hold=policy.hold, gamma=policy.gamma)
                replanned[id(policy)] = replace(old, policy=mpc)
        return replanned

    def _adopt_twin(
        self, adaptation: Adaptation, state: LiveReidentification, twin: Any, window: TransitionBuffer,
        predictions: list[dict[str, float]], gate: TwinGate | None, entry: dict[str, Any],
        replanned: dict[int, Candidate] | None = None,
    ) -> None:
        """``twin`` becomes the adaptation's twin (under the plant's lock): the reward's parameters, MPC's
        plans (``replanned``: the MPC rules planning with the new twin, by the old ones' policy ids), the
        live monitor's predicted returns (the flying controller's and the fallback's), the twin learning
        rounds' identification, start states and gate. ``entry`` records the predictions before and after."""
        replanned = replanned or {}
        learning = adaptation.twin_learner
        if adaptation.rule is not None and id(adaptation.rule.policy) in replanned:
            if learning is not None and learning.rule is adaptation.rule:  # the rule the rounds fly under
                learning.rule = replanned[id(adaptation.rule.policy)]
            adaptation.rule = replanned[id(adaptation.rule.policy)]
            entry["mpc_replanned"] = True  # the flying MPC plans with the new twin from the next step
        if adaptation.fallback is not None and id(adaptation.fallback[0].policy) in replanned:
            adaptation.fallback = (replanned[id(adaptation.fallback[0].policy)], *adaptation.fallback[1:])
        state.flying = replanned[id(state.flying)].policy if id(state.flying) in replanned else state.flying
        if state.fallback is not None and id(state.fallback) in replanned:
            state.fallback = replanned[id(state.fallback)].policy
        state.twin = twin
        params = twin.fault.apply()
        adaptation.reward_params = params
        self._reward_params = params
        monitor = adaptation.monitor
        if monitor is not None and monitor.get("basis") != "extant" and predictions:
            flying = predictions[0]
            fallback = predictions[1] if state.fallback is not None and len(predictions) > 1 else None
            before = monitor["predicted_return"]
            if fallback is not None:
                monitor["fallback_predicted_return"] = fallback["low"]
            if monitor["rollback"] is None:
                monitor.update(predicted_return=flying["low"], predicted_mean=flying["mean"])
            elif fallback is not None:  # the fallback flies: its prediction is the one judged
                monitor["predicted_return"] = fallback["low"]
            entry["predicted_return"] = {"before": before, "after": monitor["predicted_return"]}
        if learning is not None and gate is not None:
            learning.identification, learning.buffer, learning.twin_gate = twin, window, gate

    def _scorer_name(self) -> str:
        """The scorer a ranking uses: the twin's under ``FTC_ADAPTATION=twin``, else ``FTC_SCORER``."""
        settings = self.hub.settings
        return TWIN_SCORER if settings.adaptation is AdaptationMethod.TWIN else settings.scorer

    def _fly_rule(self, adaptation: Adaptation, rule: Any) -> None:
        """The gate chose a rule: it flies the plant for the budget (nothing learns live meanwhile)."""
        self._fly_unchanged(adaptation, rule, None, None)

    def _finish_fixed(self, adaptation: Adaptation) -> None:
        """Budget spent under a controller flying unchanged (a rule, or a PPO policy without live
        exploration), under the plant's lock.

        A rule is never stored: it goes on flying the plant until the next fault event. The best PPO policy
        the adaptation found (the rehearsed one, when its twin score beat the extant's) is consolidated
        with its twin evaluation, in a worker (inline in lockstep), and becomes the plant's active policy;
        without one, a library policy that flew becomes the plant's active policy (no new policy).
        """
        adaptation.finishing = True
        self._pending = None
        self._stop_twin_learning(adaptation, "budget")
        if adaptation.best_ppo is not None:
            if adaptation.rule is not None:
                self._rule = adaptation.rule  # it goes on flying; the consolidated policy is the extant one
            self._launch(adaptation, lambda: self._consolidate_best(adaptation))
            return
        self._adaptation = None
        adaptation.token = -1
        self._set_mode(Mode.NOMINAL)
        flown = adaptation.fixed_policy
        if adaptation.rule is not None:
            self._rule = adaptation.rule
            what = f"the rule {adaptation.rule.name}"
        elif flown is not None and flown.policy_id is not None:
            self._actor = flown
            self._active_policy = IdRef(flown.policy_id)
            plant_id, policy_id = self.plant_id, flown.policy_id
            self.hub.outbox.submit(f"active policy of {plant_id}",
                                   lambda store: store.set_active_policy(plant_id, policy_id))
            what = f"policy {policy_id}, unchanged"
        else:
            what = "the extant policy, unchanged"
        self._update_adaptation(
            adaptation, status=AdaptationStatus.COMPLETED, progress=adaptation.progress()
        )
        metrics.ADAPTATIONS.labels(state="completed").inc()
        logger.info("plant %s: adaptation %d completed under %s (no new policy)", self.plant_id,
                    adaptation.ref.id, what)

    def _consolidate_best(self, adaptation: Adaptation) -> None:
        """Store the best PPO policy found (not fine-tuned live) with its twin evaluation, in one
        transaction; it becomes the plant's active policy (a rule that flies goes on flying)."""
        best = adaptation.best_ppo
        assert best is not None
        final_actor = BehaviourPolicy(best["model"], policy_id=None, exact=self.hub.settings.lockstep)
        self._consolidate(adaptation, best["archive"], final_actor, best["parent_id"])

    def _prepare_tuner(
        self, adaptation: Adaptation, chosen_id: int | None, *, checkpoint_policy_id: int | None = None,
        model: Any = None,
    ) -> None:
        """Load a fresh copy of the chosen policy (or of a checkpoint), wrap it in a tuner, start ADAPTING.

        ``model``: fine-tune this PPO instead (the rehearsed policy; ``chosen_id`` is then its parent)."""
        source_id = checkpoint_policy_id if checkpoint_policy_id is not None else chosen_id
        if model is None:
            if source_id is None:
                raise RuntimeError("no policy to fine-tune")
            model = self.hub.fresh_model(source_id)
        token = adaptation.token
        settings = self.hub.settings
        stage = FineTuneStage(adaptation.budget, self.hub.rollout_steps, settings.lockstep)
        tuner = stage.tuner(
            model,
            steps_done=adaptation.steps_offset,
            resumed=checkpoint_policy_id is not None,
            seed=settings.seed,
            on_update=lambda report: self._on_update(adaptation, token, report),
            plant_id=self.plant_id,
            policy_id=chosen_id,
            learner=None if settings.lockstep else self.hub.learner_process(),
            archive_every=settings.checkpoint_every,
            archive_offset=adaptation.updates_offset,
        )
        with self._lock:
            if not self._current(adaptation) or adaptation.finishing:
                tuner.close(wait=False)
                return
            adaptation.chosen_policy_id = chosen_id
            adaptation.tuner = tuner
            adaptation.rule = adaptation.fixed_policy = None  # an interim controller stops
            self._pending = None
            self._set_mode(Mode.ADAPTING)
            metrics.ADAPTATIONS.labels(state="adapting").inc()
            fields: dict[str, Any] = {"status": AdaptationStatus.ADAPTING, "chosen_policy_id": chosen_id}
            if adaptation.ranking is not None and adaptation.scorer != "exact-match":
                fields["scores"] = adaptation.ranking
            fields["progress"] = adaptation.progress()
            self._update_adaptation(adaptation, **fields)
            if adaptation.steps_offset >= adaptation.budget:
                self._start_finish(adaptation)

    # ------------------------------------------------------------------------------------ fine-tuning
    def _on_update(self, adaptation: Adaptation, token: int, report: UpdateReport) -> None:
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

    def _write_progress(self, adaptation: Adaptation) -> None:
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
        self, adaptation: Adaptation, tuner: OnlineFineTuner, updates: int, timesteps: int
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
                training={"plant_id": plant_id, "adaptation_id": ref.value, **finetune_summary(progress)},
            )
            store.update_adaptation(ref.value, checkpoint_policy_id=record.id, progress=progress)
            # from now on every progress write names this checkpoint (the writer applies them in order)
            adaptation.checkpoint_steps, adaptation.checkpoint_updates = checkpoint_steps, updates
            return record.id

        self.hub.outbox.submit(
            f"checkpoint of adaptation {ref.id}", work, key=f"checkpoint-{id(adaptation)}-{generation}"
        )
        self._retire_checkpoints(adaptation)  # the ones before this one

    def _retire_checkpoints(self, adaptation: Adaptation, *, final: bool = False) -> None:
        """Queue the retirement of the adaptation's checkpoints it no longer needs
        (see :func:`~service.control.adaptation.retire_checkpoints_work`).

        Queued after the write that makes them unneeded (a newer checkpoint, or the final status), so the
        writer, which applies writes in order, finds that write done. ``final``: queued after the final
        status (a write of its own, never merged with the earlier ones).
        """
        key = f"retire-{'final' if final else 'older'}-{id(adaptation)}"
        self.hub.outbox.submit(
            f"retire checkpoints of adaptation {adaptation.ref.id}", retire_checkpoints_work(adaptation.ref),
            key=key,
        )

    def _library_fault(self, adaptation: Adaptation) -> Any:
        """The fault a policy of this adaptation is stored under (:meth:`ConsolidateStage.fault`)."""
        return ConsolidateStage.fault(
            adaptation.fault, adaptation.identified, UnknownFault(self.plant_id, adaptation.event_id)
        )

    def _policy_name(self, adaptation: Adaptation) -> str:
        fault = self._library_fault(adaptation)
        fault_name = UNKNOWN_FAULT_NAME if isinstance(fault, UnknownFault) else fault.name
        return f"{self.plant_id}-{fault_name}"

    def _start_finish(self, adaptation: Adaptation) -> None:
        adaptation.finishing = True
        self._launch(adaptation, lambda: self._finish(adaptation))

    def _finish(self, adaptation: Adaptation) -> None:
        """Budget spent: wait for the last update, consolidate, make the fine-tuned policy active."""
        tuner = adaptation.tuner
        assert tuner is not None
        tuner.close(wait=True)
        if tuner.error is not None:
            raise RuntimeError("the PPO learner failed") from tuner.error
        final_actor = BehaviourPolicy(
            tuner.model.policy, version=tuner.version, exact=self.hub.settings.lockstep
        )
        self._consolidate(adaptation, tuner.model_bytes(), final_actor, adaptation.chosen_policy_id)

    def _consolidate(
        self, adaptation: Adaptation, content: bytes, final_actor: BehaviourPolicy, parent: int | None
    ) -> None:
        """Store ``content`` as the adaptation's policy in one transaction (with its ``parent``; with the
        twin evaluation of the rehearsed policy it descends from, if any) and make it active."""
        policy_ref = IdRef()
        ref, fault = adaptation.ref, self._library_fault(adaptation)
        name, plant_id = self._policy_name(adaptation), self.plant_id
        progress = adaptation.progress()
        training = {"plant_id": plant_id, "adaptation_id": ref.value, **finetune_summary(progress)}
        if adaptation.best_ppo is not None:
            training["twin"] = dict(adaptation.best_ppo["twin"])
        hub = self.hub

        def work(store: LibraryStore) -> int | None:
            if ref.value is None:
                return None
            store.update_adaptation(ref.value, progress=progress)
            record = store.consolidate(
                ref.value, content, name=name, fault=fault, parent_id=parent, plant_id=plant_id,
                training={**training, "adaptation_id": ref.value},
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
                    or (isinstance(adaptation, PlantAdaptation) and adaptation.reidentification is not None
                        and adaptation.reidentification.running)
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
        fault = fault_of(diagnosis)
        adaptation = PlantAdaptation(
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
                adaptation.reward_params = fault_of(record.identification["fault"]).apply()
            adaptation.identified = Identified(
                record=adaptation.identification, diagnosis_rejected=adaptation.diagnosis_rejected
            )
        self._reward_params = adaptation.reward_params
        self._adaptation = adaptation
        if record.status == AdaptationStatus.ADAPTING and record.checkpoint_policy_id is not None:
            # an exact match resumed before its buffer was identified buffers again
            adaptation.identify_pending = record.scorer == "exact-match" and adaptation.identification is None
            adaptation.steps_offset = int(progress.get("checkpoint_steps", 0))
            adaptation.updates_offset = int(progress.get("checkpoint_updates", 0))
            adaptation.checkpoint_steps = adaptation.steps_offset
            adaptation.checkpoint_updates = adaptation.updates_offset
            adaptation.curve = [p for p in adaptation.curve if p.get("steps", 0) <= adaptation.steps_offset]
            # the twin adaptation's records still hold (the checkpoint descends from what the gate chose)
            adaptation.gate = progress.get("gate")
            adaptation.rehearsal = progress.get("rehearsal")
            if progress.get("finetune_check") is not None:  # its record stays; no more checks (no twin gate)
                adaptation.finetune_check = {**progress["finetune_check"], "stopped_by": "restart"}
            if progress.get("twin_learning") is not None:
                adaptation.twin_learning = dict(progress["twin_learning"])
            if progress.get("best_ppo_twin") is not None:
                adaptation.best_ppo = {"twin": dict(progress["best_ppo_twin"])}
            if progress.get("reidentification"):  # (of a controller that flew unchanged before a takeover)
                entries = [dict(entry) for entry in progress["reidentification"]]
                adaptation.reidentification = LiveReidentification(
                    self.hub.settings.reidentify_every, LiveWindow(self.hub.settings.buffer_steps), None,
                    active=False, entries=entries, done=int(entries[-1].get("n", len(entries))),
                )
            self._resume_live_gate(adaptation, progress)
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
        status = AdaptationStatus.RANKING if exact is not None else AdaptationStatus.BUFFERING
        logger.info("plant %s: restarting adaptation %d (%s)", self.plant_id, record.id, status)
        scorer = "exact-match" if exact is not None else self._scorer_name()
        self._update_adaptation(adaptation, status=status, scorer=scorer, progress=adaptation.progress())
        self._retire_checkpoints(adaptation)  # fine-tuning starts afresh: none of its checkpoints is needed
        self._begin(adaptation, exact)

    def _resume_live_gate(self, adaptation: Adaptation, progress: dict[str, Any]) -> None:
        """An untrusted twin's live gate goes on watching a fine-tuning resumed from its checkpoint (its
        record kept; the episode in progress at the restart is not judged): the extant policy, the plant's
        active one still, is what it rolls back to."""
        monitor = progress.get("monitor")
        if not monitor or monitor.get("basis") != "extant" or monitor.get("rollback") is not None:
            return
        if self._actor is None:
            return
        extant = Candidate(self._active_policy.value, self._actor.policy, str(monitor.get("against")))
        adaptation.monitor = {**monitor, "episodes": list(monitor.get("episodes", [])),
                              "_return": 0.0, "_steps": 0, "_whole": False}
        adaptation.fallback = (extant, None, None)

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



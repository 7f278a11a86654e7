"""The in-memory state of one adaptation and the JSON records the controller writes for it."""

from __future__ import annotations

import copy
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from library_store.records import AdaptationRecord
from library_store.store import LibraryStore
from service.control.outbox import IdRef
from service.control.pipeline import BufferStage, Identified
from service.reuse.buffer import TransitionBuffer
from service.rl.online import Decision, OnlineFineTuner
from simulator.plant import NOMINAL_PARAMS, PlantParams
from simulator.protocol import FINAL_ADAPTATION_STATUSES, AdaptationStatus

logger = logging.getLogger(__name__)

FINAL_STATUSES = FINAL_ADAPTATION_STATUSES
UNKNOWN_FAULT_NAME = "unknown"

@dataclass
class PendingCommand:
    """The last command sent, waiting for the measurement that shows its outcome."""

    seq: int
    episode: int
    levels: np.ndarray
    decision: Decision
    from_tuner: bool
    sampled: bool = True  # drawn from the policy's distribution (not its deterministic action)


@dataclass
class TwinLearning:
    """What the twin learning rounds after a gate that chose a rule need (``FTC_TWIN_LEARNING_ROUNDS``).

    ``archive`` is the latest round's policy (at first the rehearsed one), the next round's start;
    ``start`` the library candidate the rehearsal started from (the policies' parent); ``rule`` the rule
    that flies meanwhile; ``twin_gate`` the adaptation's gate (its rules' scores reused); ``ranked`` the
    ranking's scores by candidate identity; ``record`` the adaptation's ``twin_learning`` record.
    """

    archive: bytes
    start: Any  # service.reuse.scorers.Candidate
    rule: Any
    twin_gate: Any  # service.control.pipeline.TwinGate
    identification: Any
    buffer: TransitionBuffer
    extant: Any  # Candidate | None
    ranked: dict[int, float]
    record: dict[str, Any]
    done: int = 0


@dataclass
class Adaptation:
    """In-memory state of one adaptation (the database row mirrors it through the outbox)."""

    ref: IdRef
    event_id: str
    diagnosis: dict[str, Any] | None
    fault: Any  # simulator.faults.Fault | None
    reward_params: PlantParams
    token: int
    budget: int
    extant_policy_id: int | None
    #: where the adaptation is (its row's ``status``; see :data:`service.control.pipeline.STAGES`)
    state: AdaptationStatus = AdaptationStatus.BUFFERING
    #: the transitions buffered after the event (the identify and rank stages' input)
    collected: BufferStage = field(default_factory=BufferStage)
    #: the identify stage's output, once it has run
    identified: Identified | None = None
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
    #: the rule the gate chose to fly instead of a policy (``FTC_ADAPTATION=twin``), if any
    rule: Any = None
    #: the gate's decision and its numbers (``FTC_ADAPTATION=twin``)
    gate: dict[str, Any] | None = None
    #: a PPO policy flying its deterministic action with nothing learning live (``FTC_ADAPTATION=twin``:
    #: the ranking's best policy while a rehearsal runs, or the gated one without live exploration)
    fixed_policy: Any = None  # service.rl.behaviour.BehaviourPolicy | None
    #: the rehearsal's record (status, twin returns before and after, steps, wall seconds), once decided
    rehearsal: dict[str, Any] | None = None
    #: the best PPO policy the twin adaptation found that is not in the library (the rehearsed one):
    #: ``{"archive": SB3 zip bytes, "model": the PPO, "parent_id": the policy it was rehearsed from,
    #: "twin": its twin evaluation}``; consolidated at the budget's end when no tuner runs
    best_ppo: dict[str, Any] | None = None
    #: the twin learning rounds' record while a rule flies (``FTC_TWIN_LEARNING_ROUNDS``), once started
    twin_learning: dict[str, Any] | None = None
    #: their state while they may still run (None once they ended)
    twin_learner: TwinLearning | None = None
    #: the gate's fallback (the best other controller of the gate) and its twin score, for the monitor
    fallback: Any = None  # (Candidate, score, fixed BehaviourPolicy | None) | None
    #: the live monitor's state and record (``FTC_ADAPTATION=twin``, a controller flying unchanged)
    monitor: dict[str, Any] | None = None
    #: the fine-tuning check of a PPO policy fine-tuned live on a trusted twin (FTC_FINETUNE_CHECK_EVERY):
    #: its record (``every``, ``policy``, the latest ``checks``, the ``switch`` to a rule), once set up
    finetune_check: dict[str, Any] | None = None
    #: its state: the gate it asks again (a TwinGate; None once it ended), the twin's identification,
    #: the live step of the next check and whether a check runs now
    check_gate: Any = None
    check_identification: Any = None
    check_next: int = 0
    checking: bool = False
    #: the steps the buffer's episodes that ended early (a wing empty) did not have, up to a whole
    #: episode: an untrusted twin's live gate counts them as steps of no reward (its per-step basis)
    buffer_missing_steps: int = 0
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
        return len(self.collected)

    def buffer(self) -> TransitionBuffer:
        return self.collected.buffer()

    def record(
        self, levels: np.ndarray, valves: np.ndarray, reward: float, next_levels: np.ndarray, done: bool,
        log_prob: float, supplied: float,
    ) -> None:
        """Buffer one transition (``supplied``: the fuel delivered over its step, m^3)."""
        self.collected.add(levels, valves, reward, next_levels, done, log_prob, supplied)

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
        if self.gate is not None:
            progress["gate"] = dict(self.gate)
        if self.rehearsal is not None:
            progress["rehearsal"] = dict(self.rehearsal)
        if self.twin_learning is not None:
            progress["twin_learning"] = copy.deepcopy(self.twin_learning)
        if self.best_ppo is not None:
            progress["best_ppo_twin"] = dict(self.best_ppo["twin"])
        if self.finetune_check is not None:
            progress["finetune_check"] = copy.deepcopy(self.finetune_check)
            if self.finetune_check.get("switch") is not None:  # the event itself (the dashboard's)
                progress["switch"] = progress["finetune_check"]["switch"]
        if self.monitor is not None:
            shown = {k: v for k, v in self.monitor.items() if not k.startswith("_")}
            progress["monitor"] = copy.deepcopy(shown)
            if shown.get("rollback") is not None:  # the event itself, beside the monitor (the dashboard's)
                progress["rollback"] = progress["monitor"]["rollback"]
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


def fault_of(diagnosis: dict[str, Any] | None) -> Any:
    if diagnosis is None:
        return None
    from simulator.faults import parse_fault

    return parse_fault(diagnosis)




def retire_checkpoints_work(ref: IdRef) -> Callable[[LibraryStore], list[int]]:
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


def buffer_summary(buffer: TransitionBuffer) -> dict[str, Any]:
    """The adaptation's ``buffer_summary``: transitions, their mean reward, the episode ends among them."""
    return {
        "steps": len(buffer),
        "mean_reward": float(np.mean(buffer.rewards)) if len(buffer) else None,
        "episode_ends": int(buffer.dones.sum()),
    }


def finetune_summary(progress: dict[str, Any]) -> dict[str, Any]:
    """The fine-tuning figures recorded with a policy (no curve)."""
    return {k: v for k, v in progress.items() if k in ("steps", "updates", "budget", "event_id", "restarts")}



def stub_adaptation(record: AdaptationRecord) -> Adaptation:
    """A minimal in-memory adaptation standing for a row (to update it through the outbox)."""
    return Adaptation(
        ref=IdRef(record.id), event_id="", diagnosis=None, fault=None, reward_params=NOMINAL_PARAMS,
        token=-1, budget=0, extant_policy_id=None,
    )

"""Online PPO fine-tuning fed by streamed transitions.

The controller receives one measurement at a time from a live plant; it cannot hand the plant to
Stable-Baselines3's ``learn()`` loop. This module splits PPO the way SB3's maintainers suggest for that
situation: *collection* (answer each step, store the transition) is done here, and the *update* is SB3's
own ``RolloutBuffer`` + ``compute_returns_and_advantage`` + ``PPO.train()``.

Two roles:

* **behaviour copy** -- a frozen copy of the policy network that answers every control step
  (:class:`BehaviourPolicy`: the actor samples the valves, or takes their mode when asked for the
  deterministic action; the critic's value and the action's log-probability are kept with the transition,
  as PPO needs them). In lockstep it runs SB3's torch operations; otherwise a numpy copy of the small MLP
  answers in a few tens of microseconds. A copy is replaced, never mutated: each update gives a new one,
  published with a single reference assignment with its *weights version*, so a step always sees one
  consistent set of weights. Every transition carries the version that chose it.
* **learner** (:class:`_Learner`) -- when ``n_steps`` transitions have been observed, the rollout is
  trained on: the learner re-evaluates each rollout's values and log-probabilities with the torch copy of
  the version that chose them (one batch per version; the fast path's agree only to float32 rounding),
  fills SB3's rollout buffer, bootstraps from the value of the last observation, runs ``model.train()``
  and makes the next version. Outside lockstep it runs in a separate process
  (:mod:`service.rl.learner_process`, nice +5, one torch thread), so an update shares no interpreter
  lock with the steps: the rollout is sent to it, and it sends back the new weights, the optimizer state
  and the update's report; a receiver thread in the serving process builds and publishes the new
  behaviour copy and keeps the state, which :attr:`OnlineFineTuner.model` loads when read (checkpoints,
  consolidation). The control thread never waits: if the learner has fallen behind by more than
  ``max_pending_rollouts`` rollouts, the newest rollout is dropped and counted (``dropped_transitions``,
  and ``ftc_dropped_transitions_total``). A failed update, or a learner process that died, sets
  :attr:`OnlineFineTuner.error`; the next ``observe`` raises it.

``lockstep=True`` runs the update in the calling thread at the moment the rollout completes. With the same
seed and the same data this reproduces SB3's ``learn()`` bit for bit (see tests/controller/test_online.py):
actions are sampled with the same torch operations as ``policy.forward`` on the global torch generator, the
rollout buffer's minibatch permutation draws from the global numpy generator at the same moments, a
time-limit truncation adds ``gamma * V(terminal observation)`` to the reward exactly as SB3 does (its issue
#633), the first transition and every transition after an episode end are marked as episode starts, and the
learning-rate / clip-range progress is advanced from the step count and the budget (``total_timesteps``) the
same way.

Transitions must be contiguous: ``observe`` is called once per step, in order, with the ``next_levels`` of
one call being the ``levels`` of the next unless that transition ended the episode.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3 import PPO

from library_store import serialization
from service import metrics
from service.rl.behaviour import N_VALVES, BehaviourPolicy, Decision  # noqa: F401 - re-exported
from service.rl.learner_process import LearnerProcess
from service.rl.ppo_update import (  # noqa: F401 - re-exported for their users
    LEARNER_NICE,
    UpdateReport,
    _Learner,
    _prepare_model,
    _Rollout,
    load_model_state,
    model_state,
)

logger = logging.getLogger(__name__)


class OnlineFineTuner:
    """PPO fine-tuning of ``model`` on transitions streamed from a live plant.

    :param model: the PPO model to fine-tune (its ``n_steps``, ``batch_size``, ``n_epochs`` etc. are used;
        trained in place by the caller in lockstep mode; otherwise a copy is trained in the learner process
        and :attr:`model` is brought up to date from it when read)
    :param lockstep: run each update in the thread that completes the rollout (reproducible)
    :param total_timesteps: the fine-tuning budget, for SB3's progress-dependent schedules (None: progress
        stays at 1, i.e. the initial learning rate and clip range)
    :param max_pending_rollouts: rollouts that may wait for the learner (besides the one it is training
        on) before new ones are dropped
    :param on_update: called after every update is published (in the learner process's receiver thread,
        or the caller's in lockstep); :attr:`model` then holds that update's weights and optimizer state,
        so it is a safe point to checkpoint it
    :param plant_id: label for logs
    :param policy_id: library id of the policy being fine-tuned (carried by the behaviour copies)
    :param n_steps: transitions per rollout (default ``model.n_steps``; a library policy trained on N
        parallel envs has ``n_steps = rollout_steps / N``, so the controller passes the rollout size)
    :param learner: the learner process to train in (shared by the plants of a controller); None starts
        one for this tuner alone, stopped by :meth:`close`. Unused in lockstep.
    :param archive_every: outside lockstep, the learner process also writes the SB3 archive (weights and
        optimizer state) after every update whose number plus ``archive_offset`` is a multiple of this,
        so :meth:`model_bytes` costs the serving process nothing then (the controller's checkpoints)
    :param archive_offset: updates done before this tuner (an adaptation resumed from a checkpoint)
    """

    def __init__(
        self,
        model: PPO,
        lockstep: bool = False,
        *,
        total_timesteps: int | None = None,
        max_pending_rollouts: int = 2,
        on_update: Callable[[UpdateReport], None] | None = None,
        plant_id: str = "",
        policy_id: int | None = None,
        n_steps: int | None = None,
        learner: LearnerProcess | None = None,
        archive_every: int | None = None,
        archive_offset: int = 0,
    ) -> None:
        if not isinstance(model.action_space, spaces.MultiBinary):
            raise ValueError(f"OnlineFineTuner needs a MultiBinary action space, got {model.action_space}")
        if max_pending_rollouts < 1:
            raise ValueError("max_pending_rollouts must be >= 1")
        self._model = model
        self.lockstep = lockstep
        self.total_timesteps = total_timesteps
        self.on_update = on_update
        self.plant_id = plant_id
        self.max_pending_rollouts = max_pending_rollouts
        self.n_steps = int(n_steps if n_steps is not None else model.n_steps)
        if self.n_steps < 1:
            raise ValueError("n_steps must be >= 1")

        self._seed = model.seed if isinstance(model.seed, int) else None
        keep_versions = max_pending_rollouts + 2
        self._lock = threading.Lock()  # guards the collection state below
        self._rollout = self._new_rollout()
        self._fill = 0
        self._episode_start = True
        self.timesteps = 0
        self.updates = 0
        self.dropped_transitions = 0
        self.last_report: UpdateReport | None = None
        self.error: BaseException | None = None
        self._closed = False
        self._abandoned = False  # closed without waiting: later updates are ignored
        self._idle = threading.Condition()
        self._in_flight = 0
        self._acknowledged = False  # the learner process has closed this tuner's channel (or died)

        self._learner: _Learner | None = None
        self._process: LearnerProcess | None = None
        self._model_lock = threading.Lock()
        self._pending_state: dict[str, Any] | None = None
        self._archive: tuple[int, bytes] | None = None  # (weights version, SB3 archive) from the learner
        if lockstep:
            self._learner = _Learner(
                model, self.n_steps, total_timesteps=total_timesteps, exact=True, seed=self._seed,
                keep_versions=keep_versions, policy_id=policy_id,
            )
            self._behaviour = self._learner.behaviour
            return
        from service.rl.learner_process import LearnerProcess

        _prepare_model(model, self.n_steps)
        self._behaviour = BehaviourPolicy(model.policy, 0, policy_id, exact=False, seed=self._seed)
        self._owns_process = learner is None
        self._process = learner if learner is not None else LearnerProcess(name=f"ftc-learner-{plant_id}")
        config = {
            "n_steps": self.n_steps,
            "total_timesteps": total_timesteps,
            "keep_versions": keep_versions,
            "seed": self._seed,
            "policy_id": policy_id,
            "plant_id": plant_id,
            "archive_every": archive_every,
            "archive_offset": archive_offset,
        }
        archive = serialization.model_to_bytes(model)  # weights and optimizer state
        self._channel = self._process.open(self._on_learner_message, archive, config)

    def _new_rollout(self) -> _Rollout:
        n = self.n_steps
        return _Rollout(
            levels=np.zeros((n, N_VALVES), dtype=np.float64),
            actions=np.zeros((n, N_VALVES), dtype=np.float32),
            rewards=np.zeros(n, dtype=np.float64),
            episode_starts=np.zeros(n, dtype=bool),
            values=np.zeros(n, dtype=np.float32),
            log_probs=np.zeros(n, dtype=np.float32),
            versions=np.zeros(n, dtype=np.int64),
        )

    # ------------------------------------------------------------------ control path
    @property
    def model(self) -> PPO:
        """The model being fine-tuned, as of the last update published (weights, optimizer, counters).

        Outside lockstep the training happens in the learner process; the state of each update is kept as
        it arrives and loaded into this model only when it is read (checkpoints, consolidation), so
        steps do not pay for it.
        """
        if self._learner is None:
            with self._model_lock:
                state, self._pending_state = self._pending_state, None
                if state is not None:
                    load_model_state(self._model, state)
        return self._model

    def model_bytes(self) -> bytes:
        """The SB3 archive of :attr:`model` (weights and optimizer state), for a checkpoint or consolidation.

        The learner process's own archive of the last update when it wrote one (``archive_every``),
        otherwise serialized here.
        """
        archive = self._archive
        if archive is not None and archive[0] == self.version:
            return archive[1]
        return serialization.model_to_bytes(self.model)

    @property
    def version(self) -> int:
        """The weights version answering steps now."""
        return self._behaviour.version

    @property
    def behaviour(self) -> BehaviourPolicy:
        """The published (frozen) copy answering steps now; replaced, never mutated, by each update."""
        return self._behaviour

    @property
    def learner_pid(self) -> int | None:
        """Process id of the learner process (None in lockstep)."""
        return self._process.pid if self._process is not None else None

    def act(
        self,
        levels: np.ndarray | list[float] | tuple[float, ...],
        deterministic: bool = False,
        *,
        score: bool = True,
    ) -> Decision:
        """Choose valves for one measurement with the behaviour copy (never waits for the learner).

        Sampled unless ``deterministic``: a transition that PPO learns from must carry a sampled action.
        ``score=False``: a command nothing learns from (see :meth:`BehaviourPolicy.act`).
        """
        return self._behaviour.act(levels, deterministic, score=score)

    def observe(
        self,
        levels: np.ndarray | list[float] | tuple[float, ...],
        decision: Decision,
        reward: float | np.floating[Any],
        next_levels: np.ndarray | list[float] | tuple[float, ...],
        terminated: bool,
        truncated: bool,
    ) -> UpdateReport | None:
        """Store one transition; when it completes a rollout, start (or, in lockstep, run) the update.

        :param levels: the measurement ``decision`` answered
        :param decision: what :meth:`act` returned for it
        :param reward: reward of the transition (simulator.reward, as the controller computes it)
        :param next_levels: the measurement after the action (the terminal one if the episode ended)
        :param terminated: the episode ended in a terminal state (no bootstrap)
        :param truncated: the episode was cut by its time limit (bootstrap from ``next_levels``)
        :return: the update's report in lockstep mode when this transition completed a rollout, else None
        :raises RuntimeError: when the learner failed (its error is the cause) or the tuner is closed
        """
        if self.error is not None:
            raise RuntimeError("the PPO learner failed") from self.error
        if self._closed:
            raise RuntimeError("OnlineFineTuner is closed")
        rewards = np.asarray([reward])
        if truncated and not terminated:
            # Time limit: bootstrap with the value of the terminal observation, as SB3 does (issue #633).
            terminal_value = self._behaviour.value(next_levels)
            rewards[0] += self._model.gamma * terminal_value
        done = bool(terminated or truncated)

        complete: _Rollout | None = None
        with self._lock:
            rollout, i = self._rollout, self._fill
            rollout.levels[i] = levels
            rollout.actions[i] = decision.action
            rollout.rewards[i] = rewards[0]
            rollout.episode_starts[i] = self._episode_start
            rollout.values[i] = decision.value
            rollout.log_probs[i] = decision.log_prob
            rollout.versions[i] = decision.version
            self._episode_start = done
            self._fill += 1
            self.timesteps += 1
            if self._fill == self.n_steps:
                rollout.last_levels = np.asarray(next_levels, dtype=np.float64).copy()
                rollout.last_done = done
                rollout.timesteps = self.timesteps
                complete = rollout
                self._rollout = self._new_rollout()
                self._fill = 0
        if complete is None:
            return None
        if self._learner is not None:
            report = self._learner.update(complete, reevaluate=False)
            self._publish(self._learner.behaviour, report)
            return report
        self._submit(complete)
        return None

    def _submit(self, rollout: _Rollout) -> None:
        """Hand a full rollout to the learner process, or drop it when the learner is too far behind."""
        assert self._process is not None
        with self._idle:
            if self._in_flight > self.max_pending_rollouts:
                self.dropped_transitions += self.n_steps
                metrics.DROPPED_TRANSITIONS.inc(self.n_steps)
                logger.warning(
                    "learner behind: dropped a rollout of %d transitions", self.n_steps,
                    extra={"plant_id": self.plant_id},
                )
                return
            self._in_flight += 1
        if not self._process.submit(self._channel, rollout):  # the process is gone: "died" says why
            with self._idle:
                self._in_flight = max(0, self._in_flight - 1)
                self._idle.notify_all()

    def _publish(self, behaviour: BehaviourPolicy, report: UpdateReport) -> None:
        """Make ``behaviour`` answer steps (one reference assignment: atomic), count and report the update."""
        self._behaviour = behaviour
        self.updates = report.updates
        metrics.PPO_UPDATES.inc()
        self.last_report = report
        logger.debug("PPO update %d -> weights version %d", report.updates, report.version)
        if self.on_update is not None:
            self.on_update(report)

    # ------------------------------------------------------------------ learner process
    def _on_learner_message(self, kind: str, payload: Any) -> None:
        """What the learner process sent for this tuner (called in its receiver thread)."""
        if kind == "update":
            try:
                if self._abandoned or self.error is not None:
                    return
                report, state = payload
                behaviour = self._behaviour.with_weights(state["policy"], report.version)
                archive = state.pop("archive", None)
                with self._model_lock:
                    self._pending_state = state
                    self._archive = (report.version, archive) if archive is not None else None
                self._publish(behaviour, report)
            except BaseException as exc:  # noqa: BLE001 - kept and re-raised in the control thread
                logger.exception("PPO update could not be published", extra={"plant_id": self.plant_id})
                self.error = exc
            finally:
                with self._idle:
                    self._in_flight = max(0, self._in_flight - 1)
                    self._idle.notify_all()
            return
        with self._idle:
            if kind == "error" and self.error is None and not self._abandoned:
                logger.error("PPO update failed in the learner process", extra={"plant_id": self.plant_id})
                self.error = payload
            elif kind == "closed":
                self._acknowledged = True
            elif kind == "died":
                if self.error is None and not self._closed:
                    logger.error("%s", payload, extra={"plant_id": self.plant_id})
                    self.error = payload
                self._acknowledged = True
            self._in_flight = 0 if kind != "closed" else self._in_flight
            self._idle.notify_all()

    # ------------------------------------------------------------------ lifecycle
    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until every submitted rollout has been trained on; True if idle (always, in lockstep).

        A learner that failed leaves nothing in flight: this returns, and :attr:`error` says why.
        """
        with self._idle:
            return self._idle.wait_for(lambda: self._in_flight == 0, timeout=timeout)

    def join(self, timeout: float | None = None) -> bool:
        """Wait until the learner process has let go of a closed tuner; True if it has (always, in lockstep).

        After ``close(wait=False)`` an update already running in the learner process still finishes there
        (and is ignored); the acknowledgement comes after it.
        """
        if self._process is None:
            return True
        with self._idle:
            return self._idle.wait_for(lambda: self._acknowledged, timeout=timeout)

    @property
    def pending_rollouts(self) -> int:
        """Rollouts submitted to the learner and not yet trained on."""
        return self._in_flight

    @property
    def rollout_fill(self) -> int:
        """Transitions in the rollout being collected."""
        return self._fill

    def close(self, wait: bool = True, timeout: float | None = None) -> None:
        """Stop learning; a partial rollout is discarded.

        :param wait: let the learner finish the rollouts already submitted (their updates are published
            and reported) and wait for it to let go of this tuner; ``False`` discards what is queued and
            returns at once: an update already running finishes in the learner process, but nothing more
            is published or reported
        :param timeout: longest wait, when ``wait``
        """
        if self._closed:
            return
        self._closed = True
        if self._process is None:
            return
        if not wait:
            self._abandoned = True
            with self._idle:
                self._in_flight = 0
                self._idle.notify_all()
        self._process.close_channel(self._channel, discard=not wait)
        if wait:
            self.join(timeout)
        if self._owns_process:
            self._process.stop(timeout=timeout if wait else 0.0)

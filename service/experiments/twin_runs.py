"""``adapt`` runs: issue 13's adaptation pipelines after the buffer, computed many runs at a time.

An ``adapt`` run (target f, seed s, library L, identification kinds K) is, like every learning run of the
F-matrix, one plant with f seeded s: the plant's first step and the buffer's N steps under the extant
policy (sampled; the same bits as the ``buffer`` run of (f, s): :func:`cohort_runs._buffer_phase`), then
what the run's method flies for the budget. Every method first identifies the fault from the buffer
alone (:func:`~service.reuse.identification.identify`, no diagnosis, the sensor noise of the runs
(``ExperimentConfig.sensor_noise``: 0, noise-free sensors, by default) as its noise level, the family
restricted to K in the mismatch split, seed 0: the identification the ``twin`` scorer makes of the same
buffer). With sensor noise every controller flies on the plant's readings (the buffer holds them) and
the rewards are the true levels'. Then:

- ``mpc-twin``: model-predictive control planning with the identified fault, for the budget.
- ``twin-norehearsal``: the controller's rank stage with the ``twin`` scorer over the extant policy, L and
  the rules (all valves closed, MPC on the twin), then its gate (:class:`GateStage`, PPO preferred within
  ``gate_margin``); a policy is fine-tuned online as in a ``finetune`` run, a rule flies to the end.
  The gate scores each PPO candidate as the method will fly it (``config.gate_policy_actions``,
  ``as-flown`` by default, :func:`gate_policy_actions`): sampled actions where the gated policy is
  fine-tuned live (``twin-norehearsal``, ``twin``), its deterministic action where it is not
  (``twin-noexplore``).
- ``twin``: the same ranking; the best-ranked PPO policy is rehearsed on the twin
  (:func:`~service.control.rehearsal.rehearse`, imitation of MPC then at most ``rehearsal_steps`` PPO
  steps; no wall bound here, so the result does not depend on the machine); meanwhile the live plant
  flies the ranking's best controller (deterministic policy or rule) for the interim: the twin steps the
  rehearsal spent divided by ``twin_rate`` (twin steps per live second, a live step being 1 s). Then the
  gate over {the rehearsed policy, its unrehearsed start, the extant policy, closed valves, MPC on the twin},
  scored by the same
  twin scorer; a policy learns online for the rest of the budget, a rule flies it.
- ``twin-noexplore``: the same ranking and rehearsal as ``twin``, the gate scoring the policies by their
  deterministic action (as-flown); a policy flies deterministically, nothing learns on the live plant.

When the family does not explain the buffer, the twin is not trusted (issue 13, point 5): the twin
methods fall back to the controller's model-free scorer (``FTC_UNTRUSTED_SCORER``'s default, ``extant``: the
extant policy, so these methods are Vanilla there; ``importance`` in a reduced run of 2026-12-22) over the
extant policy and L, and the pick
is fine-tuned (or, ``twin-noexplore``, flown) as above; ``mpc-twin`` still plans with the identified fault.
A pick other than the extant policy is watched by the controller's live gate (:class:`_LiveGate`), fine-tuned
live or not: whole episodes judged on their reward per step against the extant policy's over the buffer;
after M clearly worse ones in a row the extant policy's deterministic action flies the rest of the budget
and a fine-tuning stops (``live_gate`` in the result records the episodes and the rollback).

With a trusted twin, what flies unchanged after the gate (a rule; Twin (no exploration)'s policy) is
watched by the controller's live monitor (``ExperimentConfig.live_monitor``, on by default): each whole
episode's return against the twin's pessimistic prediction of it
(:func:`~service.control.pipeline.predicted_episode_returns`), and after M clearly worse ones in a row the
gate's fallback (:func:`~service.control.pipeline.gate_fallback`) flies the rest of the budget (the
``live_gate`` record, ``basis`` ``twin``). A policy fine-tuned live on a trusted twin is not watched by
the monitor but put to its gate again every ``config.finetune_check_every`` live steps, as the
controller's fine-tuning check does (:class:`_FinetuneChecks`): a rule that now beats it beyond the
margin flies the rest of the budget (the ``finetune_check`` record).

What a real controller would also do and these runs do not: learning on the twin while a rule flies
(the rule flies to the end here) and re-identification from live data (which moves the monitor's
prediction and MPC's twin).

Each result has the curves of every other learning run (over the span, buffer included) plus the
decision: ``decision`` (a JSON string: identification, ranking, rehearsal, gate, interim), and the wall
seconds of identification, ranking and rehearsal.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from service.control.pipeline import clearly_worse
from service.experiments.cohort_runs import _actor_logits, _buffer_phase, _Recorder, _state_dict
from service.experiments.protocol import EXTANT
from service.experiments.runs import LIVE_LEARNING, ExperimentConfig, Run, untrusted_fingerprint
from service.reuse.twin import POLICY_ACTIONS
from service.rl.cohort import N_VALVES, CohortRun, PPOCohort
from simulator.episode import MAX_EPISODE_STEPS

#: The report's name of each method.
METHOD_NAMES = {
    "mpc-twin": "MPC (twin)",
    "twin-norehearsal": "Twin (no rehearsal)",
    "twin": "Twin",
    "twin-noexplore": "Twin (no exploration)",
}
#: The rules the twin ranks beside the policies.
TWIN_RULES = ("closed", "mpc")
#: Seed of the identification (the ``twin`` scorer's default, so Twin-rank and these runs share it).
IDENTIFY_SEED = 0


@dataclass
class Controller:
    """What flies a live plant in a phase: a rule (``closed`` or ``mpc`` with its fault) or a policy's
    deterministic action (``weights``)."""

    kind: str  # "closed", "mpc", "policy"
    name: str
    fault: Any = None
    weights: dict[str, torch.Tensor] | None = field(default=None, repr=False)


@dataclass
class Flight:
    """A run's live plan after the buffer: ``interim`` flies ``interim_steps`` steps, then ``final`` flies
    (and, when ``learns``, is fine-tuned online from its weights) for the rest of the budget."""

    final: Controller
    learns: bool
    interim: Controller | None = None
    interim_steps: int = 0
    record: dict[str, Any] = field(default_factory=dict)
    #: judged live against the extant policy (an untrusted twin's live gate, :class:`_LiveGate`)
    live_gate: bool = False
    #: judged live against the twin's prediction (the live monitor of a controller flying unchanged on a
    #: trusted twin, :func:`_monitor`): ``predicted_return``, ``fallback`` (a :class:`Controller` or None)
    #: and what the record shows
    monitor: dict[str, Any] | None = None
    #: the fine-tuning check of a policy fine-tuned live on a trusted twin (:func:`_check`): the gate
    #: (``gate``), whether MPC may fly (``allow_mpc``), a policy to load the run's weights into
    #: (``template``) and the identified fault the rules fly with
    check: dict[str, Any] | None = field(default=None, repr=False)


def buffer_of(arrays: Mapping[str, np.ndarray]) -> Any:
    """A :class:`TransitionBuffer` from a run's ``buffer_*`` arrays."""
    from service.reuse.buffer import TransitionBuffer

    return TransitionBuffer(
        levels=arrays["buffer_levels"], valves=arrays["buffer_valves"], rewards=arrays["buffer_rewards"],
        next_levels=arrays["buffer_next_levels"], dones=arrays["buffer_dones"],
        log_probs=arrays["buffer_log_probs"],
        supplied=arrays["buffer_supplied"] if "buffer_supplied" in arrays else None,
    )


def identification_settings(kinds: Sequence[str] = (), sensor_noise: float = 0.0) -> Any:
    """The identification settings of the experiments: the runs' sensor noise (m; 0, noise-free sensors,
    by default) as the noise level, and the family restricted to ``kinds`` when given."""
    from service.reuse.identification import IdentificationSettings

    if kinds:
        return IdentificationSettings(sensor_noise=float(sensor_noise), kinds=tuple(kinds))
    return IdentificationSettings(sensor_noise=float(sensor_noise))


def identify_buffer(buffer: Any, kinds: Sequence[str] = (), sensor_noise: float = 0.0) -> Any:
    """The identification every twin method and the Twin-rank row use for a buffer read with
    ``sensor_noise`` (m)."""
    from service.reuse.identification import identify

    return identify(buffer, None, identification_settings(kinds, sensor_noise), seed=IDENTIFY_SEED)


def _controller(candidate: Any, identification: Any) -> Controller:
    """The live controller of a ranked candidate."""
    from service.control.rehearsal import policy_state

    if candidate.kind == "rule":
        return Controller(candidate.name, candidate.name, fault=identification.fault)
    return Controller("policy", candidate.name, weights=policy_state(candidate.policy))


def _policy_of(name: str, zips: Mapping[str, bytes]) -> Any:
    """The SB3 policy of a library zip (SB3's loader here: importing the F-matrix would be a cycle)."""
    from stable_baselines3 import PPO

    return PPO.load(io.BytesIO(zips[name]), device="cpu").policy


def gate_policy_actions(method: str, config: ExperimentConfig) -> str:
    """How ``method``'s gate scores a PPO candidate on the twin (:data:`POLICY_ACTIONS`): with
    ``config.gate_policy_actions`` ``as-flown``, ``sampled`` where the gated policy is fine-tuned live
    (it flies PPO's sampled actions) and ``deterministic`` where it flies unlearned; else that mode."""
    mode = config.gate_policy_actions
    if mode == "as-flown":
        return "sampled" if method in LIVE_LEARNING else "deterministic"
    if mode not in POLICY_ACTIONS:
        raise ValueError(f"unknown gate_policy_actions {mode!r}")
    return mode


class _Gate:
    """The controller's gate (:class:`~service.control.pipeline.TwinGate`: every candidate and the rules
    re-scored by the twin scorer over ``config.gate_horizon`` steps, the rules once per buffer), as the
    experiments call it, PPO candidates scored with each method's :func:`gate_policy_actions`."""

    def __init__(self, buffer: Any, identification: Any, config: ExperimentConfig,
                 ranking: Any = None) -> None:
        from service.control.pipeline import TwinGate

        rules = None if ranking is None else [c for c in ranking.candidates if c.kind == "rule"]
        self.gate = TwinGate(buffer, identification, horizon=config.gate_horizon, margin=config.gate_margin,
                             mpc_horizon=config.mpc_horizon, objective=config.gate_objective, rules=rules,
                             evidence=config.gate_evidence)
        if ranking is not None:  # its scores, where it scored as the gate does (the controller does the same)
            self.gate.adopt(ranking)

    def __call__(self, candidates: Sequence[Any], policy_actions: str) -> tuple[Any, dict[str, Any], Any]:
        """The chosen candidate (a policy of ``candidates`` or a rule), the gate's record and the scored
        pool it chose from."""
        gate, scored = self.gate.with_policy_actions(policy_actions).run(candidates)
        return gate.choice, dict(gate.record), scored


def _monitor(choice: Any, scored: Any, record: Mapping[str, Any], identification: Any,
             config: ExperimentConfig) -> dict[str, Any] | None:
    """The controller's live monitor of ``choice`` flying unchanged on the trusted twin (None when
    ``config.live_monitor`` is off or ``FTC_MONITOR_EPISODES`` is 0): the twin's pessimistic prediction of
    its episode return and of the gate's fallback's (:func:`~service.control.pipeline.gate_fallback`,
    :func:`~service.control.pipeline.predicted_episode_returns`, as the controller computes them)."""
    from service.control.pipeline import gate_fallback, monitor_prediction

    episodes, _ = live_gate_settings()
    if not config.live_monitor or episodes <= 0:
        return None
    other = gate_fallback(scored, choice, config.gate_margin, allow_mpc=record.get("mpc_allowed", True))
    return {
        **monitor_prediction(choice, other[0] if other is not None else None, identification),
        "fallback": None if other is None else _controller(other[0], identification),
        "fallback_score": None if other is None else other[1],
    }


def _check(gates: _Gate, mode: str, gate: Mapping[str, Any], choice: Any, identification: Any,
           config: ExperimentConfig) -> dict[str, Any] | None:
    """The controller's fine-tuning check of ``choice``, a PPO policy fine-tuned live on the trusted twin
    (None when ``config.finetune_check_every`` is 0): the gate that chose it, scoring policies as
    ``mode``, asked again every K live steps (:func:`~service.control.pipeline.finetune_check`)."""
    if config.finetune_check_every <= 0:
        return None
    import copy

    return {"gate": gates.gate.with_policy_actions(mode), "allow_mpc": gate.get("mpc_allowed", True),
            "template": copy.deepcopy(choice.policy), "name": choice.name, "fault": identification.fault}


def _decide(methods: Sequence[str], buffer: Any, identification: Any, run: Run, config: ExperimentConfig,
            policies: Mapping[str, bytes]) -> dict[str, Flight]:
    """Ranking, rehearsal and gate for one buffer and library: the flight of each method."""
    from service.control.pipeline import RankStage, StageInput
    from service.control.rehearsal import RehearsalSettings, rehearse
    from service.reuse.scorers import Candidate

    ident = {"fault": identification.fault.key, "explained": bool(identification.explained),
             "unidentified": list(identification.unidentified), "kinds": list(run.kinds) or None}
    if identification.sensor_noise:  # recorded when non-zero (the noise-free records stay as they were)
        ident["sensor_noise"] = float(identification.sensor_noise)
    flights: dict[str, Flight] = {}
    mpc = Controller("mpc", "mpc", fault=identification.fault)
    if "mpc-twin" in methods:
        flights["mpc-twin"] = Flight(mpc, learns=False, record={"identification": ident})
    wanted = [m for m in methods if m != "mpc-twin"]
    if not wanted:
        return flights
    names = [EXTANT, *run.library]
    candidates = [Candidate(None, _policy_of(name, policies), name) for name in names]
    inputs = StageInput(buffer, identification=identification)
    if not identification.explained:  # the twin is not trusted: a model-free pick, fine-tuned live
        scorer = untrusted_fingerprint()["scorer"]
        ranking = RankStage(scorer).run(inputs, candidates)
        pick = _controller(ranking.chosen, identification)
        record = {"identification": ident, "fallback": scorer, "ranking": ranking.records,
                  "choice": ranking.chosen.name}
        watched = ranking.chosen.name != EXTANT  # the extant policy is its own reference: no live gate
        for method in wanted:
            flights[method] = Flight(pick, learns=method != "twin-noexplore", record=record,
                                     live_gate=watched)
        return flights
    ranked_at = time.perf_counter()
    ranking = RankStage("twin", rules=TWIN_RULES, mpc_horizon=config.mpc_horizon).run(inputs, candidates)
    rank_s = time.perf_counter() - ranked_at
    base = {"identification": ident, "ranking": ranking.records, "rank_s": rank_s}
    gates = _Gate(buffer, identification, config, ranking)
    if "twin-norehearsal" in wanted:
        mode = gate_policy_actions("twin-norehearsal", config)
        choice, gate, scored = gates(candidates, mode)
        final = _controller(choice, identification)
        watch = None if final.kind == "policy" else _monitor(choice, scored, gate, identification, config)
        check = _check(gates, mode, gate, choice, identification, config) if final.kind == "policy" else None
        flights["twin-norehearsal"] = Flight(final, learns=final.kind == "policy",
                                             record={**base, "gate": gate}, monitor=watch, check=check)
    rehearsed_methods = [m for m in wanted if m in ("twin", "twin-noexplore")]
    if not rehearsed_methods:
        return flights
    scores = ranking.result.scores if ranking.result is not None else []
    interim = _controller(ranking.candidates[int(np.argmax(scores))], identification)
    start = ranking.chosen  # the best-ranked PPO policy
    settings = RehearsalSettings(steps=config.rehearsal_steps, wall_s=1e9, seed=run.seed,
                                 mpc_horizon=config.mpc_horizon)
    rehearsal = rehearse(start.policy, identification, settings, buffer=buffer)
    twin_steps = rehearsal.steps + rehearsal.imitation_steps
    interim_steps = min(config.budget, math.ceil(twin_steps / config.twin_rate))
    # the start policy stays a candidate: a rehearsal only adds one (its copy may do worse on the twin)
    pool = [Candidate(None, rehearsal.model.policy, f"rehearsed {start.name}"), start]
    if start.name != EXTANT:
        pool.append(next(c for c in candidates if c.name == EXTANT))
    rehearsed = {"rehearsal": _rehearsal_record(rehearsal), "rehearsed_from": start.name,
                 "interim": interim.name, "interim_steps": interim_steps, "twin_steps": twin_steps}
    decided: dict[str, tuple[Controller, dict[str, Any], Any, Any]] = {}  # by gate mode: one gate each
    monitors: dict[str, dict[str, Any] | None] = {}
    for method in rehearsed_methods:
        mode = gate_policy_actions(method, config)
        if mode not in decided:
            choice, gate, scored = gates(pool, mode)
            decided[mode] = (_controller(choice, identification), {**base, **rehearsed, "gate": gate},
                             choice, scored)
        final, record, choice, scored = decided[mode]
        learns = method == "twin" and final.kind == "policy"
        # what flies unchanged (a rule; a policy without live exploration) is watched, as in the controller
        if not learns and mode not in monitors:
            monitors[mode] = _monitor(choice, scored, record["gate"], identification, config)
        watch = None if learns else monitors[mode]
        check = _check(gates, mode, record["gate"], choice, identification, config) if learns else None
        flights[method] = Flight(final, learns=learns, interim=interim, interim_steps=interim_steps,
                                 record=record, monitor=watch, check=check)
    return flights


def _rehearsal_record(rehearsal: Any) -> dict[str, Any]:
    out = rehearsal.to_dict()
    out.pop("history", None)
    out.pop("settings", None)
    return out


class _Actors:
    """The deterministic valves of many runs' controllers in one call per step (MPC planned for all its
    rows at once)."""

    def __init__(self, controllers: Sequence[Controller | None], horizon: int) -> None:
        from service.reuse.rules import ModelPredictive

        self.controllers = list(controllers)
        self.mpc_rows = [i for i, c in enumerate(self.controllers) if c is not None and c.kind == "mpc"]
        self.policy_rows = [i for i, c in enumerate(self.controllers) if c is not None and c.kind == "policy"]
        self.planner = None
        if self.mpc_rows:
            self.planner = ModelPredictive(horizon=horizon,
                                           plants=[self.controllers[i].fault for i in self.mpc_rows])

    @torch.no_grad()
    def act(self, levels: np.ndarray) -> np.ndarray:
        """Valves (R, 6) for levels (R, 6); rows without a controller (or a closed-valves rule) get 0."""
        valves = np.zeros((len(self.controllers), N_VALVES), dtype=np.float32)
        if self.planner is not None:
            valves[self.mpc_rows] = self.planner.act(levels[self.mpc_rows])
        for i in self.policy_rows:
            weights = self.controllers[i].weights
            assert weights is not None
            logits = _actor_logits(weights, torch.as_tensor(levels[i:i + 1], dtype=torch.float32))
            valves[i] = (logits > 0).numpy().astype(np.float32)
        return valves


def live_gate_settings() -> tuple[int, float]:
    """M and the tolerance of the untrusted twin's live gate: the controller's defaults
    (``FTC_MONITOR_EPISODES``, ``FTC_MONITOR_TOLERANCE``)."""
    episodes, tolerance = untrusted_fingerprint()["live_gate"]
    return int(episodes), float(tolerance)


class _LiveGate:
    """The controller's live judgement of what flies after the gate, both kinds at their defaults
    (``FTC_MONITOR_EPISODES``, ``FTC_MONITOR_TOLERANCE``), one per run of the group:

    - an untrusted twin's live gate (``watched``): each episode the final controller flies whole is
      judged on its reward per step against the extant policy's over the buffer, an episode that ends
      early counting the steps it missed (up to ``MAX_EPISODE_STEPS``) as steps of no reward on both
      sides; M clearly worse episodes in a row (below by more than the tolerance of the reference's
      magnitude) and the extant policy's deterministic action flies that run from then on;
    - a trusted twin's live monitor (``monitors``, :func:`_monitor`): each whole episode's return against
      the twin's pessimistic prediction of it; M clearly worse in a row and the gate's fallback flies from
      then on (nothing changes when the gate had none).

    Either rolls back once. It wraps the run group's recorder: every step of every phase passes through
    :meth:`__call__`, which keeps each plant's step within its episode; :attr:`phase` says what the step
    belongs to.
    """

    def __init__(self, recorder: _Recorder, watched: Sequence[bool],
                 monitors: Sequence[dict[str, Any] | None] | None = None) -> None:
        self.recorder = recorder
        self.watched = np.asarray(watched, dtype=bool)
        n = len(self.watched)
        self.monitors = list(monitors) if monitors is not None else [None] * n
        if len(self.monitors) != n:
            raise ValueError(f"{len(self.monitors)} monitors for {n} runs")
        if any(w and m is not None for w, m in zip(self.watched, self.monitors, strict=True)):
            raise ValueError("one judgement per run: the live gate or the monitor")
        self.monitored = np.array([m is not None for m in self.monitors], dtype=bool)
        self.judged = self.watched | self.monitored
        self.episodes_needed, self.tolerance = live_gate_settings()
        self.phase = "buffer"
        self.t = np.ones(n, dtype=np.int64)  # the plant's first step (before the event) is behind it
        self.buffer_reward = np.zeros(n)
        self.buffer_steps = np.zeros(n, dtype=np.int64)
        self.buffer_missing = np.zeros(n, dtype=np.int64)
        self.episode_return = np.zeros(n)
        self.episode_steps = np.zeros(n, dtype=np.int64)
        self.whole = np.zeros(n, dtype=bool)
        self.worse_in_a_row = np.zeros(n, dtype=np.int64)
        self.episodes: list[list[dict[str, Any]]] = [[] for _ in range(n)]
        self.rollback: list[dict[str, Any] | None] = [None] * n
        self.steps_done = 0  # steps since the buffer ended

    def reference(self, row: int) -> float:
        """The extant policy's reward per step over the buffer (its missed steps counted)."""
        return float(self.buffer_reward[row] / max(self.buffer_steps[row] + self.buffer_missing[row], 1))

    def start_final(self) -> None:
        """The final controllers fly from the next step; an episode under way is not theirs whole."""
        self.phase = "final"
        self.episode_return[:] = 0.0
        self.episode_steps[:] = 0
        # (the untrusted twin's live gate judges an episode that starts at the switch; the controller's
        # monitor never judges the first episode that ends after the gate)
        self.whole[:] = (self.t == 0) & ~self.monitored

    def __call__(self, out: dict[str, Any]) -> list[int]:
        """Record one step of every plant; the rows that roll back now."""
        self.recorder(out)
        reward = np.asarray(out["reward"], dtype=np.float64)
        terminated, truncated = np.asarray(out["terminated"]), np.asarray(out["truncated"])
        done = terminated | truncated
        self.t += 1
        missing = np.where(terminated & ~truncated, np.maximum(MAX_EPISODE_STEPS - self.t, 0), 0)
        rolled: list[int] = []
        if self.phase == "buffer":
            self.buffer_reward += reward
            self.buffer_steps += 1
            self.buffer_missing += missing
        else:
            self.steps_done += 1
        if self.phase == "final":
            self.episode_return += reward
            self.episode_steps += 1
            for row in np.flatnonzero(done & self.judged).tolist():
                if self.whole[row] and self.rollback[row] is None:
                    rolled += self._judge(row, int(missing[row]))
        self.t[done] = 0
        self.episode_return[done] = 0.0
        self.episode_steps[done] = 0
        self.whole[done] = True
        return rolled

    def _judge(self, row: int, missing: int) -> list[int]:
        steps, total = int(self.episode_steps[row]), float(self.episode_return[row])
        monitor = self.monitors[row]
        if monitor is None:  # the untrusted twin's live gate
            reference = self.reference(row)
            per_step = total / (steps + missing)
            worse = clearly_worse(per_step, reference, self.tolerance)
            self.episodes[row].append({"steps": steps, "missing_steps": missing, "live_return": total,
                                       "reward_per_step": per_step, "clearly_worse": bool(worse)})
        else:  # the trusted twin's live monitor
            predicted = float(monitor["predicted_return"])
            worse = clearly_worse(total, predicted, self.tolerance)
            self.episodes[row].append({"steps": steps, "live_return": total, "predicted_return": predicted,
                                       "clearly_worse": bool(worse)})
        self.worse_in_a_row[row] = self.worse_in_a_row[row] + 1 if worse else 0
        if self.worse_in_a_row[row] < self.episodes_needed:
            return []
        judged = self.episodes[row][-self.episodes_needed:]
        event: dict[str, Any] = {"after_steps": self.steps_done, "episodes": int(self.worse_in_a_row[row])}
        if monitor is None:
            event.update(extant_reward_per_step=self.reference(row),
                         reward_per_step=[e["reward_per_step"] for e in judged])
        else:
            fallback = monitor["fallback"]
            event.update(predicted_return=float(monitor["predicted_return"]),
                         live_returns=[e["live_return"] for e in judged], **{"from": monitor["flying"]},
                         to=None if fallback is None else fallback.name)
        self.rollback[row] = event
        return [row] if monitor is None or monitor["fallback"] is not None else []

    def replacement(self, row: int, extant: Mapping[str, torch.Tensor]) -> Controller:
        """What flies ``row`` after its rollback: the gate's fallback (a trusted twin's monitor) or the
        extant policy's deterministic action (an untrusted twin's live gate)."""
        monitor = self.monitors[row]
        if monitor is not None:
            return monitor["fallback"]
        return Controller("policy", EXTANT, weights=dict(extant))

    def record(self, row: int) -> dict[str, Any] | None:
        """The run's live gate (or monitor) record (None when it was not judged)."""
        monitor = self.monitors[row]
        if monitor is not None:
            shown = {k: v for k, v in monitor.items() if k != "fallback"}
            fallback = monitor["fallback"]
            return {"basis": "twin", **shown, "fallback": None if fallback is None else fallback.name,
                    "tolerance": self.tolerance, "episodes_needed": self.episodes_needed,
                    "episodes": self.episodes[row], "rollback": self.rollback[row]}
        if not self.watched[row]:
            return None
        return {"basis": "extant", "extant_reward_per_step": self.reference(row),
                "extant_missing_steps": int(self.buffer_missing[row]), "tolerance": self.tolerance,
                "episodes_needed": self.episodes_needed, "episodes": self.episodes[row],
                "rollback": self.rollback[row]}


def _fly(runs: Sequence[Run], flights: Sequence[Flight], config: ExperimentConfig,
         extant: Mapping[str, torch.Tensor], learn: bool) -> list[dict[str, np.ndarray]]:
    """Fly a group of runs with one interim length, all learning online or none: the buffer, the
    interim, then the final controllers for the rest of the budget."""
    interims = {flight.interim_steps for flight in flights}
    if len(interims) != 1:
        raise ValueError(f"a flight group shares one interim length, got {sorted(interims)}")
    interim = interims.pop()
    if learn and any(f.monitor is not None for f in flights):
        raise ValueError("the live monitor watches a controller flying unchanged, not one learning live")
    members = [CohortRun(run.target, run.seed, flight.final.weights if learn else None)
               for run, flight in zip(runs, flights, strict=True)]
    cohort = PPOCohort(members, n_envs=1, sensor_noise=config.sensor_noise)
    recorder = _Recorder()
    gate = _LiveGate(recorder, [f.live_gate for f in flights], [f.monitor for f in flights])
    _buffer_phase(cohort, extant, config.buffer_steps, gate)
    gate.phase = "interim"

    def fly(controllers: list[Controller | None], steps: int) -> None:
        actors = _Actors(controllers, config.mpc_horizon)
        for _ in range(steps):
            levels, _ = cohort.state()
            rolled = gate(cohort.step_plants(actors.act(levels).reshape(-1, 1, N_VALVES)))
            if rolled:  # the fallback (untrusted: the extant policy, deterministic) flies from now on
                for row in rolled:
                    controllers[row] = gate.replacement(row, extant)
                actors = _Actors(controllers, config.mpc_horizon)

    if interim:
        fly([f.interim for f in flights], interim)
    remaining = config.budget - interim
    checks: _FinetuneChecks | None = None
    if remaining > 0 and learn:
        cohort.reset(cohort.state())
        gate.start_final()

        def on_step(out: dict[str, Any]) -> None:
            for row in gate(out):  # its fine-tuning stops: the extant policy's deterministic action flies
                cohort.fixed[row] = extant_actor

        def extant_actor(levels: np.ndarray) -> np.ndarray:
            logits = _actor_logits(extant, torch.as_tensor(levels, dtype=torch.float32))
            return (logits > 0).numpy().astype(np.float32)

        checks = _FinetuneChecks([f.check for f in flights], config, cohort, remaining)
        cohort.learn(remaining, on_step=on_step, on_update=checks)
    elif remaining > 0:
        gate.start_final()
        fly([f.final for f in flights], remaining)
    results = [recorder.arrays(r, 1, config.span) for r in range(len(runs))]
    for row, result in enumerate(results):
        record = gate.record(row)
        if record is not None:
            result["live_gate"] = np.array(json.dumps(record, default=json_default))
        if checks is not None and (check := checks.record(row)) is not None:
            result["finetune_check"] = np.array(json.dumps(check, default=json_default))
    return results


class _FinetuneChecks:
    """The controller's fine-tuning check of each run of a learning group that has one
    (:attr:`Flight.check`), as ``cohort.learn``'s ``on_update``: every ``config.finetune_check_every``
    live steps of the final phase, the run's policy as PPO has moved it is put to its gate again
    (:func:`~service.control.pipeline.finetune_check`); when a rule now beats it beyond the margin, that
    rule flies the run from the next step on (``cohort.fixed``) and nothing more is checked."""

    def __init__(self, checks: Sequence[dict[str, Any] | None], config: ExperimentConfig,
                 cohort: PPOCohort, steps: int) -> None:
        self.checks = list(checks)
        self.steps = int(steps)  # the final phase's budget: no check once it is spent
        self.every = int(config.finetune_check_every)
        self.mpc_horizon = config.mpc_horizon
        self.start = cohort.num_timesteps
        self.next_at = self.every
        self.done: list[list[dict[str, Any]]] = [[] for _ in self.checks]
        self.switched: list[dict[str, Any] | None] = [None] * len(self.checks)

    def __call__(self, cohort: PPOCohort) -> None:
        from service.control.pipeline import finetune_check
        from service.reuse.scorers import Candidate

        steps = cohort.num_timesteps - self.start
        if self.every <= 0 or steps < self.next_at or steps >= self.steps:
            return
        while self.next_at <= steps:
            self.next_at += self.every
        for row, check in enumerate(self.checks):
            if check is None or row in cohort.fixed:
                continue
            policy = check["template"]
            policy.load_state_dict(cohort.state_dict(row))
            rule, record = finetune_check(check["gate"], Candidate(None, policy, check["name"]),
                                          allow_mpc=check["allow_mpc"])
            self.done[row].append({"after_steps": steps, **record})
            if rule is not None:
                self.switched[row] = {"after_steps": steps, "to": rule.name, "score": record["score"],
                                      "rule_score": record["rule_score"], "paired_se": record["paired_se"]}
                actors = _Actors([Controller(rule.name, rule.name, fault=check["fault"])], self.mpc_horizon)
                cohort.fixed[row] = actors.act

    def record(self, row: int) -> dict[str, Any] | None:
        """The run's check record (None when it had none): every check and the switch to a rule."""
        check = self.checks[row]
        if check is None:
            return None
        return {"every": self.every, "policy": check["name"], "checks": self.done[row],
                "switch": self.switched[row]}


def _signature(run: Run, flight: Flight) -> tuple[Any, ...]:
    """What determines a flight's curves: equal signatures fly the same plant the same way."""

    def of(controller: Controller | None) -> tuple[Any, ...]:
        if controller is None:
            return ()
        if controller.kind == "policy":
            assert controller.weights is not None
            digest = hashlib.sha256()
            for name in sorted(controller.weights):
                digest.update(controller.weights[name].numpy().tobytes())
            return ("policy", digest.hexdigest())
        return (controller.kind, getattr(controller.fault, "key", None))

    interim = of(flight.interim) if flight.interim_steps else ()
    if interim == of(flight.final) and not flight.learns:  # one controller throughout
        interim = ()
    monitor = flight.monitor
    checked = flight.check is not None  # (its gate's rules are the buffer's: the same for one plant)
    # a watched flight's judging starts after its interim, whatever flew it: the interim length stays in
    watched = () if monitor is None else (monitor["predicted_return"], of(monitor["fallback"]),
                                          flight.interim_steps)
    return (run.target, run.seed, flight.learns, of(flight.final), interim, flight.interim_steps if interim
            else 0, flight.live_gate, watched, checked)


def execute_adapt(runs: Sequence[Run], config: ExperimentConfig, policies: Mapping[str, bytes]
                  ) -> list[dict[str, np.ndarray]]:
    """Results of ``adapt`` runs, in the order given (see the module docstring).

    Each buffer (target, seed) is flown once for the decisions and identified once per family; each
    distinct flight (the same plant flown the same way, e.g. MPC on the twin chosen by several methods
    or libraries) is flown once and its curves shared.
    """
    torch.set_num_threads(1)
    if any(run.kind != "adapt" for run in runs):
        raise ValueError("execute_adapt computes adapt runs only")
    started = time.perf_counter()
    extant = _state_dict(policies[EXTANT])
    plants = list(dict.fromkeys((run.target, run.seed) for run in runs))
    cohort = PPOCohort([CohortRun(target, seed, None) for target, seed in plants], n_envs=1,
                       sensor_noise=config.sensor_noise)
    buffers = {plant: buffer_of(arrays) for plant, arrays in
               zip(plants, _buffer_phase(cohort, extant, config.buffer_steps, _Recorder()), strict=True)}
    keys: dict[tuple[str, int, tuple[str, ...], tuple[str, ...]], list[str]] = {}
    for run in runs:
        keys.setdefault((run.target, run.seed, run.library, run.kinds), []).append(run.start)
    identifications: dict[tuple[str, int, tuple[str, ...]], tuple[Any, float]] = {}
    decisions: dict[tuple[str, int, tuple[str, ...], tuple[str, ...]], dict[str, Flight]] = {}
    decide_s: dict[tuple[str, int, tuple[str, ...], tuple[str, ...]], float] = {}
    for key, methods in keys.items():
        target, seed, library, kinds = key
        began = time.perf_counter()
        if (target, seed, kinds) not in identifications:
            identification = identify_buffer(buffers[(target, seed)], kinds, config.sensor_noise)
            identifications[(target, seed, kinds)] = (identification, time.perf_counter() - began)
        identification, identify_s = identifications[(target, seed, kinds)]
        probe = Run("adapt", methods[0], target, seed, library, kinds)
        decisions[key] = _decide(methods, buffers[(target, seed)], identification, probe, config, policies)
        for flight in decisions[key].values():
            flight.record.setdefault("identification", {})["wall_s"] = identify_s
        decide_s[key] = time.perf_counter() - began
    flights = [decisions[(r.target, r.seed, r.library, r.kinds)][r.start] for r in runs]
    distinct: dict[tuple[Any, ...], int] = {}
    for i, (run, flight) in enumerate(zip(runs, flights, strict=True)):
        distinct.setdefault(_signature(run, flight), i)
    curves: dict[int, dict[str, np.ndarray]] = {}
    groups: dict[tuple[bool, int], list[int]] = {}
    for i in distinct.values():
        groups.setdefault((flights[i].learns, flights[i].interim_steps), []).append(i)
    for (learn, _), group in groups.items():
        flown = _fly([runs[i] for i in group], [flights[i] for i in group], config, extant, learn)
        curves.update(zip(group, flown, strict=True))
    seconds = (time.perf_counter() - started) / len(runs)
    results = []
    for run, flight in zip(runs, flights, strict=True):
        result = dict(curves[distinct[_signature(run, flight)]])
        result["decision"] = np.array(json.dumps(flight.record, default=json_default))
        result["flies"] = np.array(flight.final.name)
        result["learns"] = np.array(flight.learns)
        result["interim_steps"] = np.array(flight.interim_steps)
        result["decide_seconds"] = np.array(decide_s[(run.target, run.seed, run.library, run.kinds)])
        result["seconds"] = np.array(seconds)
        result["cohort_size"] = np.array(len(runs))
        results.append(result)
    return results


def json_default(value: Any) -> Any:
    """``json.dumps``'s ``default`` for numpy values (and anything else as its string)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)

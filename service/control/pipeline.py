"""The adaptation pipeline: the stages between a fault event and a consolidated policy.

One adaptation goes through these stages; its state is an :class:`~simulator.protocol.AdaptationStatus`
(:data:`STAGES` lists them in order)::

    BUFFERING    BufferStage       the extant policy flies, sampled; N transitions -> TransitionBuffer
    IDENTIFYING  IdentifyStage     StageInput -> Identified (the fault's parameters, the verdicts)
    RANKING      RankStage         StageInput + candidates -> Ranking (every score, the pick)
    REHEARSING   (issue 13)        fine-tune on the twin, off the live plant
    GATING       (issue 13)        choose what flies: the rehearsed policy, its start, the extant, the rules
    ADAPTING     FineTuneStage     the pick's PPO model -> an OnlineFineTuner, for the budget
                 ReidentifyStage   (a controller flying unchanged on a trusted twin) the latest live
                                   window (LiveWindow) + the current twin -> Reidentified, every K steps
    COMPLETED    ConsolidateStage  the fine-tuned policy, stored under the fault the data support

Each stage is a small object with explicit inputs and outputs and no transport: the controller
(:class:`service.control.plant.PlantController`) drives them from a live stream of measurements, in
worker threads or, with ``settings.lockstep``, inside the step that completes a stage; the experiments
drive a lockstep controller on a simulated plant (:mod:`service.experiments.live`, the ``sb3`` engine),
or execute the same stages many runs at a time as PPO cohorts (:mod:`service.experiments.cohort_runs`,
the ``cohort`` engine: a faster executor, checked against SB3 update by update, with its own random
streams). What the report measures is what the service does.

Where the controller and the experiments used to differ, one behaviour holds for both (the service is
the reference):

- **Plants per run:** one live stream. An experiment's learning run has one plant, like the service; a
  PPO update trains on ``rollout_steps`` consecutive transitions of it.
- **Budget:** the buffer's N steps fly the extant policy, then the pick is fine-tuned for
  ``finetune_steps``: an adaptation spans N + budget steps from the fault event, and the experiments'
  curves cover the same span (every method, rules and Vanilla included, is measured over it).
- **Optimiser state:** a new adaptation starts Adam fresh (:func:`fresh_optimizer`): the moments a library
  policy carries belong to the task it was trained for. A restart that resumes from a checkpoint restores
  the checkpoint's, since it continues the same fine-tuning.
- **Random streams:** in lockstep, actions are drawn from the global torch generator by SB3's own
  operations (the behaviour copy's exact path), seeded :func:`seed_everything` (``seed``) at the event and
  ``seed + 1`` when fine-tuning starts, so a run is a function of its seed and of nothing that ran before.
  Outside lockstep each behaviour copy draws from its own numpy generator (same distribution, another
  stream); the cohort engine draws from per-run numpy streams.
- **Episode ends:** only the plant's own. The buffer is N consecutive transitions of one stream, its last
  row not forced to an end; fine-tuning continues from the plant state the buffer left, its first
  transition marked as an episode start (as SB3 marks the first step of ``learn``).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import time
from collections import deque
from collections.abc import MutableSequence, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from service.reuse import identification as fault_identification
from service.reuse.buffer import TransitionBuffer
from service.reuse.scorers import Candidate, ScoreResult, get_scorer
from service.settings import GATE_EVIDENCE, GATE_HORIZON, GATE_MARGIN
from simulator.plant import PlantParams
from simulator.protocol import AdaptationStatus

logger = logging.getLogger(__name__)

#: where the gate's twin roll-outs start (:class:`TwinGate`): seeded reset levels
GATE_STARTS_FROM = "reset"
#: what the gate's roll-outs measure by default: the reward rate (per step, times the horizon), which a
#: live plant that restarts after an early episode end earns over its budget (see :class:`TwinGate`)
GATE_OBJECTIVE = "rate"

#: The stages of an adaptation, in the order it goes through them (the bracketed ones of the module
#: docstring are issue 13's and are skipped until they exist).
STAGES: tuple[AdaptationStatus, ...] = (
    AdaptationStatus.BUFFERING,
    AdaptationStatus.IDENTIFYING,
    AdaptationStatus.RANKING,
    AdaptationStatus.REHEARSING,
    AdaptationStatus.GATING,
    AdaptationStatus.ADAPTING,
    AdaptationStatus.COMPLETED,
)


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators (SB3's ``set_random_seed``)."""
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(int(seed))


@dataclass(frozen=True)
class StageInput:
    """What a stage after buffering works on: the buffer, and what is known of the fault.

    ``diagnosis`` is the event's (a :class:`~simulator.faults.Fault`, or None for an unknown fault);
    ``identification`` is the identify stage's result once it has run (None before, or when it failed).
    """

    buffer: TransitionBuffer
    diagnosis: Any = None
    identification: Any = None


class BufferStage:
    """N consecutive transitions of the extant policy, sampled (the scorers and PPO need their
    log-probabilities), each with the fuel supplied over its step (identification's second sensor)."""

    def __init__(self, size: int | None = None) -> None:
        if size is not None and size < 1:
            raise ValueError(f"the buffer needs at least one transition, got {size}")
        self.size = size
        self._rows: dict[str, MutableSequence[Any]] = {k: [] for k in
                                            ("levels", "valves", "rewards", "next_levels", "dones",
                                             "log_probs", "supplied")}

    def __len__(self) -> int:
        return len(self._rows["rewards"])

    @property
    def full(self) -> bool:
        """Whether ``size`` transitions are kept (never, without a size: the caller decides)."""
        return self.size is not None and len(self) >= self.size

    def add(
        self, levels: np.ndarray, valves: np.ndarray, reward: float, next_levels: np.ndarray, done: bool,
        log_prob: float, supplied: float,
    ) -> bool:
        """Keep one transition (levels as measured); True once the buffer is full."""
        rows = self._rows
        rows["levels"].append(np.asarray(levels, dtype=np.float64))
        rows["valves"].append(np.asarray(valves, dtype=np.float64))
        rows["rewards"].append(float(reward))
        rows["next_levels"].append(np.asarray(next_levels, dtype=np.float64))
        rows["dones"].append(float(done))
        rows["log_probs"].append(float(log_prob))
        rows["supplied"].append(float(supplied))
        return self.full

    def buffer(self) -> TransitionBuffer:
        """The transitions kept so far, as the scorers and identification take them."""
        rows = self._rows
        return TransitionBuffer.from_arrays(
            rows["levels"], rows["valves"], rows["rewards"], rows["next_levels"], rows["dones"],
            rows["log_probs"], supplied=rows["supplied"],
        )


class LiveWindow(BufferStage):
    """The latest ``size`` live transitions (older ones dropped), filled as the buffer is: what the twin is
    re-identified from while a controller flies unchanged (``FTC_REIDENTIFY_EVERY``)."""

    def __init__(self, size: int) -> None:
        super().__init__(size)
        self._rows = {k: deque(maxlen=size) for k in self._rows}


def plain_json(value: Any) -> Any:
    """``value`` as JSON both databases take: numpy scalars and arrays as numbers and lists, tuples as
    lists, non-finite floats as None (PostgreSQL's JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): plain_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain_json(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    return value


def identification_record(result: Any) -> dict[str, Any]:
    """The adaptation's ``identification`` from a ``service.reuse.identification.Identification``: its own
    JSON record, with the identified fault in the form the fault routes take and the verdicts as booleans
    (``diagnosis_agrees`` None when there was no diagnosis)."""
    record = plain_json(dict(result.to_dict()))
    record["fault"] = plain_json(result.fault.to_dict())
    record["explained"] = bool(result.explained)
    agrees = result.diagnosis_agrees
    record["diagnosis_agrees"] = None if agrees is None else bool(agrees)
    record["unidentified"] = plain_json(list(result.unidentified))
    record["residuals"] = plain_json(dict(result.residuals))
    record.pop("error", None)
    if "wall_s" in record:  # the fit's own time; ``wall_s`` becomes what the adaptation waited
        record["fit_wall_s"] = record.pop("wall_s")
    return record


@dataclass
class Identified:
    """The identify stage's output.

    ``record`` is the adaptation's ``identification`` JSON (or ``{"error": ...}`` when the fit failed);
    ``reward_params`` are the parameters the reward uses from now on (the identified fault's when the
    family explains the data, else None: keep the diagnosis's); ``diagnosis_rejected`` says the data
    contradict the diagnosis (the adaptation goes on as for an unknown fault).
    """

    record: dict[str, Any]
    result: Any = None
    reward_params: PlantParams | None = None
    diagnosis_rejected: bool = False

    @property
    def fault(self) -> Any:
        """The identified fault (a :class:`~simulator.faults.Fault`) when the family explains the data, else
        None; from the record when the result itself is gone (an adaptation resumed after a restart)."""
        if not self.record.get("explained"):
            return None
        if self.result is not None:
            return self.result.fault
        from simulator.faults import parse_fault

        described = self.record.get("fault")
        return parse_fault(described) if described else None


class IdentifyStage:
    """Fit the fault family's parameters to the buffer (:func:`service.reuse.identification.identify`).

    Never raises: a failed fit is recorded as ``{"error": ...}`` and the adaptation goes on without it.
    """

    def __init__(self, sensor_noise: float = 0.0, seed: int = 0) -> None:
        self.settings = fault_identification.IdentificationSettings(sensor_noise=sensor_noise)
        self.sensor_noise = float(sensor_noise)
        self.seed = int(seed)

    def run(self, inputs: StageInput) -> Identified:
        started = time.perf_counter()
        out = Identified(record={})
        try:
            result = fault_identification.identify(inputs.buffer, inputs.diagnosis, self.settings,
                                                   seed=self.seed)
            out.result = result
            out.record = identification_record(result)
            if out.record["explained"]:
                out.reward_params = result.fault.apply()
            out.diagnosis_rejected = inputs.diagnosis is not None and out.record["diagnosis_agrees"] is False
        except Exception as exc:  # noqa: BLE001 - the adaptation goes on without it
            logger.exception("identification failed")
            out.record = {"error": f"{type(exc).__name__}: {exc}"}
        if out.reward_params is not None:
            source = "identified"
        else:
            source = "diagnosis" if inputs.diagnosis is not None else "nominal"
        out.record.update(
            reward_params=source, sensor_noise=self.sensor_noise, buffer_steps=len(inputs.buffer),
            wall_s=round(time.perf_counter() - started, 6),
        )
        return out


#: the re-identifications a record keeps (the latest)
REIDENTIFICATIONS_KEPT = 10
#: a magnitude differs from the current twin's beyond their uncertainty when the two estimates are more
#: than this many combined standard deviations apart (and more than ``CHANGE_FLOOR`` of the parameter's
#: scale: at zero sensor noise the posterior is nearly a point, and refits of one fault differ in the
#: last digits)
CHANGE_SIGMAS = 3.0
CHANGE_FLOOR = 1e-3


def twin_changes(current: Any, new: Any) -> list[str]:
    """The parameters (by name) where ``new`` differs from ``current`` (two
    :class:`~service.reuse.identification.Identification`): among those the new window excited, a
    different structure (faulty in one, nominal in the other) or magnitudes apart by more than
    ``CHANGE_SIGMAS`` combined standard deviations (and ``CHANGE_FLOOR`` of the parameter's scale)."""
    from service.reuse.identification import NOMINAL_THETA, PARAMETER_NAMES, SCALE
    from service.reuse.identification_family import magnitude

    changed = []
    for p, name in enumerate(PARAMETER_NAMES):
        if name in new.unidentified:
            continue  # the window says nothing of it: it is carried from the current twin
        old_value, new_value = float(current.estimate[name]), float(new.estimate[name])
        faulty_old = magnitude(p, old_value) != NOMINAL_THETA[p]
        faulty_new = magnitude(p, new_value) != NOMINAL_THETA[p]
        spread = float(np.hypot(current.uncertainty[name], new.uncertainty[name]))
        tolerance = max(CHANGE_SIGMAS * spread, CHANGE_FLOOR * float(SCALE[p]))
        if faulty_old != faulty_new or abs(new_value - old_value) > tolerance:
            changed.append(name)
    return changed


def carry_unexcited(new: Any, current: Any, seed: int = 0) -> tuple[Any, list[str]]:
    """``new`` with the parameters its window did not excite but ``current`` identified taken from
    ``current`` (estimate, uncertainty and posterior samples: the same rows of ``current``'s samples for
    all of them, so their correlations stay), and the names carried.

    A controller flying unchanged excites less than the buffer's sampled policy did (all valves closed
    never shows a stuck valve): what the live window cannot see, the twin keeps knowing."""
    from service.reuse.identification import PARAMETER_NAMES, theta_to_fault

    carried = [name for name in new.unidentified if name not in current.unidentified]
    if not carried:
        return new, []
    estimate, uncertainty = dict(new.estimate), dict(new.uncertainty)
    samples = np.array(new.samples, dtype=np.float64, copy=True)
    rows = np.random.default_rng(seed).choice(len(current.samples), size=len(samples),
                                              replace=len(samples) > len(current.samples))
    for name in carried:
        p = PARAMETER_NAMES.index(name)
        estimate[name], uncertainty[name] = current.estimate[name], current.uncertainty[name]
        samples[:, p] = np.asarray(current.samples)[rows, p]
    theta = np.array([estimate[name] for name in PARAMETER_NAMES])
    merged = dataclasses.replace(
        new, fault=theta_to_fault(theta), estimate=estimate, uncertainty=uncertainty, samples=samples,
        unidentified=tuple(name for name in new.unidentified if name not in carried),
    )
    return merged, carried


@dataclass
class Reidentified:
    """The re-identify stage's output: its ``record`` (an entry of the adaptation's
    ``progress.reidentification``) and, when the fault family explains the window, the new twin
    (``identification``, the current twin's unexcited parameters carried), else None (the twin is kept)."""

    record: dict[str, Any]
    identification: Any = None


class ReidentifyStage:
    """Identify the fault again from the latest live window (:class:`IdentifyStage`, the current twin as a
    start of the search beside the nominal plant) and compare the fit with the current twin.

    Never raises (a failed fit is recorded as ``error``). Heavy: call it off the control thread."""

    def __init__(self, sensor_noise: float = 0.0, seed: int = 0) -> None:
        self.identify = IdentifyStage(sensor_noise, seed)
        self.seed = int(seed)

    def run(self, window: TransitionBuffer, twin: Any) -> Reidentified:
        started = time.perf_counter()
        identified = self.identify.run(StageInput(window, diagnosis=twin.fault))
        record: dict[str, Any] = {"window_steps": len(window)}
        result = identified.result
        if result is None:
            record.update(error=identified.record.get("error"), explained=False, changed=None)
        else:
            merged, carried = carry_unexcited(result, twin, self.seed)
            changes = twin_changes(twin, merged)
            record.update(
                fault=plain_json(merged.fault.to_dict()), explained=bool(result.explained),
                changed=bool(changes), changed_parameters=changes, carried=carried,
                residual=plain_json(result.residuals.get("identified")),
                noise_floor=plain_json(result.residuals.get("noise_floor")),
            )
            if result.explained:
                record["wall_s"] = round(time.perf_counter() - started, 6)
                return Reidentified(record, merged)
        record["wall_s"] = round(time.perf_counter() - started, 6)
        return Reidentified(record)


@dataclass
class Ranking:
    """The rank stage's output: every candidate's score (the adaptation's ``scores``) and the pick."""

    candidates: list[Candidate]
    result: ScoreResult | None
    chosen: Candidate
    scorer: str
    records: list[dict[str, Any]] = field(default_factory=list)


class RankStage:
    """Score the candidates on the buffer with a registered scorer and pick the best.

    ``pick`` names a candidate to take whatever the scores (the experiments fine-tune every candidate of
    a trial, one run each; the scores are still computed and recorded); None takes the best score.
    ``rules`` adds rule candidates (``closed``, ``mpc`` on the identified twin) to the PPO policies; only a
    scorer that rolls controllers out on the twin (``twin``) can score them. A scorer that takes an
    identification gets the identify stage's (or makes one from the buffer alone).
    """

    def __init__(self, scorer: str, pick: str | None = None, rules: Sequence[str] = (),
                 mpc_horizon: int = 10) -> None:
        self.scorer = scorer
        self.pick = pick
        self.rules = tuple(rules)
        self.mpc_horizon = int(mpc_horizon)

    def run(self, inputs: StageInput, candidates: Sequence[Candidate]) -> Ranking:
        if not candidates:
            raise RuntimeError("no policy to adapt: the library is empty and the plant has no active policy")
        candidates = list(candidates)
        scorer = get_scorer(self.scorer)
        options: dict[str, Any] = {}
        if hasattr(scorer, "identification_for"):
            identification = inputs.identification
            if identification is None:
                identification = scorer.identification_for(inputs.buffer, diagnosis=inputs.diagnosis)
            options["identification"] = identification
            if self.rules:
                from service.reuse.twin_scorer import rule_candidates

                candidates += rule_candidates(identification, self.rules, mpc_horizon=self.mpc_horizon)
        elif self.rules:
            raise ValueError(f"the {scorer.name} scorer cannot score rules; rank rules with the twin scorer")
        result = scorer.score(candidates, inputs.buffer, **options)
        intervals = result.intervals or [None] * len(candidates)
        records = []
        for c, score, interval in zip(candidates, result.scores, intervals, strict=True):
            record: dict[str, Any] = {"policy_id": c.policy_id, "name": c.name, "score": float(score)}
            if c.kind != "policy":
                record["kind"] = c.kind
            if interval is not None:
                record["interval"] = [float(interval[0]), float(interval[1])]
            records.append(record)
        policies = [(i, c) for i, c in enumerate(candidates) if c.kind == "policy"]
        chosen = max(policies, key=lambda item: result.scores[item[0]])[1] if policies else candidates[0]
        if self.pick is not None:
            named = [c for c in candidates if c.name == self.pick and c.kind == "policy"]
            if not named:
                raise ValueError(f"the pick {self.pick!r} is not a candidate: {[c.name for c in candidates]}")
            chosen = named[0]
        return Ranking(candidates, result, chosen, scorer.name, records)


@dataclass
class Gate:
    """The gate stage's decision: what flies after ranking (a PPO policy or a rule) and its numbers."""

    choice: Candidate
    record: dict[str, Any]


class GateStage:
    """Choose what flies among the ranked PPO policies and rules by their pessimistic twin scores.

    The best policy flies unless the best rule's score beats it by more than ``margin`` (relative to the
    rule's score): a PPO policy is preferred within the margin, because it can go on learning. ``mpc``
    is left out when ``allow_mpc`` is False (the controller caps the plants that fly MPC at once).

    When the scores come with each candidate's return from each start state (``ScoreResult.per_start``:
    the twin scorer's, the same starts for all), the policy's lead over the rule must hold on that
    evidence: the lead less ``evidence`` standard errors of the start-by-start difference must stay
    within the margin. The twin's posterior bounds each score against what identification could not pin
    down, but not against which starts the roll-outs drew: on leak[3]@0.00514+pump[1,2]@0.3866 the
    library's valves25-2 (sampled) was 0.40 % below MPC from the gate's 4 resets, inside the 0.5 % margin,
    with a paired standard error of 0.68 %, and 1.2 % below it from 32 or 64 resets; chosen, it ended
    1.7-2.3 % below MPC live in every seed (docs/results: the composite split's 3 seeds, composite20's 2;
    with ``evidence=1`` MPC flies there). ``evidence=0`` is the gate before.
    """

    def __init__(self, margin: float = GATE_MARGIN, allow_mpc: bool = True,
                 evidence: float = GATE_EVIDENCE) -> None:
        if margin < 0:
            raise ValueError(f"the gate's margin must be >= 0, got {margin}")
        if evidence < 0:
            raise ValueError(f"the gate's evidence width must be >= 0, got {evidence}")
        self.margin = float(margin)
        self.allow_mpc = allow_mpc
        self.evidence = float(evidence)

    def run(self, ranking: Ranking) -> Gate:
        if ranking.result is None:
            raise ValueError("the gate needs a ranking with scores")
        scores = ranking.result.scores
        policies = [i for i, c in enumerate(ranking.candidates) if c.kind == "policy"]
        rules = [i for i, c in enumerate(ranking.candidates)
                 if c.kind == "rule" and (self.allow_mpc or c.name != "mpc")]
        best_policy = max(policies, key=lambda i: scores[i]) if policies else None
        best_rule = max(rules, key=lambda i: scores[i]) if rules else None
        if best_policy is None and best_rule is None:
            raise RuntimeError("nothing to fly: the ranking has no candidate the gate may choose")
        paired_se = None
        if best_rule is None:
            chosen = best_policy
        elif best_policy is None:
            chosen = best_rule
        else:
            paired_se = self._paired_se(ranking.result.per_start, best_policy, best_rule)
            lead = scores[best_policy] - scores[best_rule] - self.evidence * (paired_se or 0.0)
            chosen = best_policy if self.within_margin(lead, scores[best_rule], self.margin) else best_rule
        choice = ranking.candidates[chosen]  # type: ignore[index]
        record = {
            "choice": choice.name,
            "kind": choice.kind,
            "policy_id": choice.policy_id,
            "best_policy": None if best_policy is None else {
                "name": ranking.candidates[best_policy].name,
                "policy_id": ranking.candidates[best_policy].policy_id,
                "score": float(scores[best_policy])},
            "best_rule": None if best_rule is None else {"name": ranking.candidates[best_rule].name,
                                                        "score": float(scores[best_rule])},
            "margin": self.margin,
            "evidence": self.evidence,
            "paired_se": paired_se,
            "mpc_allowed": self.allow_mpc,
        }
        return Gate(choice, record)

    @staticmethod
    def within_margin(lead: float, rule_score: float, margin: float) -> bool:
        """Whether a policy's lead over the best rule (negative: behind it) keeps the policy: it may be
        behind by at most ``margin`` of the rule's score."""
        return bool(lead >= -margin * abs(rule_score))

    @staticmethod
    def _paired_se(per_start: list[list[float]] | None, policy: int, rule: int) -> float | None:
        """The standard error of the mean start-by-start difference between two candidates' returns
        (None without per-start returns or with fewer than two starts)."""
        if per_start is None:
            return None
        difference = np.asarray(per_start[policy], dtype=float) - np.asarray(per_start[rule], dtype=float)
        if difference.size < 2:
            return None
        return float(difference.std(ddof=1) / np.sqrt(difference.size))


def gate_fallback(ranking: Ranking, choice: Candidate, margin: float, allow_mpc: bool = True
                  ) -> tuple[Candidate, float] | None:
    """The live monitor's rollback target: the gate's best other controller, the gate's rule
    (:class:`GateStage`, ``margin``, MPC only when ``allow_mpc``) applied to the scored pool ``ranking``
    less ``choice``, on the scores alone (no start-by-start evidence). None when nothing else may fly.
    The controller and the experiments (:mod:`service.experiments.twin_runs`) both take it from here."""
    if ranking.result is None:
        raise ValueError("the fallback needs the gate's scored pool")
    others = [(c, float(s)) for c, s in zip(ranking.candidates, ranking.result.scores, strict=True)
              if c is not choice]
    if not others:
        return None
    rest = Ranking([c for c, _ in others], ScoreResult([s for _, s in others]), others[0][0], ranking.scorer)
    try:
        picked = GateStage(margin, allow_mpc=allow_mpc).run(rest).choice
    except RuntimeError:  # nothing the gate may choose among the others
        return None
    return next((c, s) for c, s in others if c is picked)


#: the live monitor's prediction: whole episodes on this many posterior plants of the twin, from this
#: many reset start states (FuelTanks-v0 resets seeded 0, 1, ...), pessimistic by one standard deviation
MONITOR_SAMPLES = 4
MONITOR_STARTS = 2


def predicted_episode_returns(controllers: list[Any], identification: Any) -> list[dict[str, float]]:
    """The live monitor's prediction of each controller's live episode return: whole episodes (up to
    the time limit, or the plant's own end) on ``MONITOR_SAMPLES`` posterior plants of the twin from
    ``MONITOR_STARTS`` reset states, deterministic actions; per plant the mean over the starts, then the
    posterior ``mean`` and ``low`` = mean - one standard deviation (pessimism, as the ranking's)."""
    from service.reuse.twin import Twin, start_levels
    from simulator.episode import MAX_EPISODE_STEPS

    twin = Twin.from_identification(identification, samples=MONITOR_SAMPLES, seed=0)
    returns = twin.returns(controllers, start_levels(range(MONITOR_STARTS)), MAX_EPISODE_STEPS).mean(axis=2)
    out = []
    for per_plant in returns:
        spread = float(per_plant.std(ddof=1)) if len(per_plant) > 1 else 0.0
        out.append({"mean": float(per_plant.mean()), "low": float(per_plant.mean()) - spread})
    return out


def clearly_worse(live: float, reference: float, tolerance: float) -> bool:
    """The live monitor's (and the untrusted twin's live gate's) verdict on one whole episode: ``live``
    below ``reference`` by more than ``tolerance`` of the reference's magnitude."""
    return bool(live < reference - tolerance * abs(reference))


def monitor_prediction(choice: Candidate, fallback: Candidate | None, identification: Any) -> dict[str, Any]:
    """What the live monitor of ``choice`` flying unchanged judges against (the controller's and the
    experiments'): the twin's pessimistic (``low``) and mean prediction of its episode return, the
    pessimistic one of ``fallback``'s (None without one) and the seconds the prediction took."""
    controllers = [choice.policy] + ([fallback.policy] if fallback is not None else [])
    started = time.perf_counter()
    predictions = predicted_episode_returns(controllers, identification)
    return {
        "flying": choice.name, "predicted_return": predictions[0]["low"],
        "predicted_mean": predictions[0]["mean"],
        "fallback_predicted_return": predictions[1]["low"] if fallback is not None else None,
        "prediction_s": time.perf_counter() - started,
    }


#: The rules the twin ranks and gates beside the policies
TWIN_RULES = ("closed", "mpc")


class TwinGate:
    """The gate as the experiments measured it: every candidate re-scored by the ``twin`` scorer over
    ``horizon`` steps (the ranking's short horizon only orders the library), then :class:`GateStage`.

    The gate's roll-outs start from reset levels (``starts_from="reset"``: episodes seeded 0 .. K-1),
    not from the buffer's recent states as the ranking's do: what flies after the gate flies whole
    episodes from the plant's next reset on. From late-episode buffer states, 300 steps mostly measured
    how the fuel left runs out, and on a composite fault (pump[1,4]@0.3777+valve_stuck[5]@0.4063) the
    gate chose closed valves or a library policy within 0.5 % of MPC there, which then lost 3-5 % to
    Vanilla live while MPC gained 4-6 % (docs/results/composite); from reset levels MPC leads by 2 %.

    A PPO candidate is scored as it will fly (``policy_actions``): ``"deterministic"`` (its deterministic
    action: what flies without live exploration) or ``"sampled"`` (valves drawn from its Bernoulli
    distribution, seeded: what flies while it is fine-tuned live, since PPO explores with its sampled
    actions). A policy scored by its deterministic action within the margin of MPC, then flown sampled,
    lost 1.5-4.9 % to MPC live on the composite split (docs/results). The rules are unaffected.

    What a roll-out scores is its reward rate by default (``objective="rate"``: the return per step it
    lasted, times the horizon), not its return: a live plant whose episode ends early (a wing dry) starts
    a new one, so over the budget a controller earns its rate. On
    leak[1]@0.00588+leak[3]@0.00228+pump[5]@0.3166, a rehearsed library policy's episode returns were
    within 0.4 % of MPC's from every reset, but its episodes lasted 246-268 steps against MPC's 221-235:
    flown live it earned 12 % less per step, and the return gate had chosen it (Twin (no exploration)).
    ``objective="return"`` gives the gate before 2026-12-20.

    One instance serves every gate of one buffer and identification (the gate right after ranking and the
    one after rehearsal): the rules' scores depend on those only, so they are computed once, at the first
    gate, and reused (they are most of the cost: MPC plans every step); :meth:`with_policy_actions` makes
    a sibling that scores policies the other way and shares them. Heavy: call it off the control thread
    (the controller's adaptation worker; inline in lockstep).

    :param rules: the rule candidates (None: ``closed`` and ``mpc`` planning with the identified fault,
        look-ahead ``mpc_horizon``)
    :param policy_actions: how the PPO candidates fly on the twin (see above)
    :param objective: ``"rate"`` or ``"return"`` (see above)
    """

    def __init__(
        self, buffer: TransitionBuffer, identification: Any, *, horizon: int = GATE_HORIZON,
        margin: float = GATE_MARGIN, rules: Sequence[Candidate] | None = None, mpc_horizon: int = 10,
        policy_actions: str = "deterministic", objective: str = GATE_OBJECTIVE,
        evidence: float = GATE_EVIDENCE,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"the gate's horizon must be >= 1, got {horizon}")
        if rules is None:
            from service.reuse.twin_scorer import rule_candidates

            rules = rule_candidates(identification, TWIN_RULES, mpc_horizon=mpc_horizon)
        self.buffer, self.identification = buffer, identification
        self.horizon, self.margin, self.evidence = int(horizon), float(margin), float(evidence)
        self.policy_actions, self.objective = str(policy_actions), str(objective)
        self.scorer = get_scorer("twin", horizon=self.horizon, starts_from=GATE_STARTS_FROM,
                                 policy_actions=self.policy_actions, objective=self.objective)
        self.rules = list(rules)
        self._rules_scored: dict[str, ScoreResult] = {}  # shared with the siblings
        #: (policy_actions, id(candidate)) -> (candidate, score, interval, per-start returns) adopted from a
        #: ranking (shared too; the candidate is held, so its id is not reused while the gate lives)
        self._policies_scored: dict[tuple[str, int], tuple[Candidate, float, Any, Any]] = {}

    def adopt(self, ranking: Ranking) -> bool:
        """Take the scores of a ranking that scored as this gate does (the same twin settings, the same
        rules): the rules' scores, and each policy's under the ranking's ``policy_actions``, so the gate
        (and its siblings) roll out only what the ranking did not (a rehearsed policy, a policy scored
        the other way). The scores are the ones the gate would compute: a candidate's roll-outs do not
        depend on the others beside it. Returns whether the ranking was adopted."""
        result = ranking.result
        if result is None or "settings" not in result.diagnostics:
            return False
        theirs, mine = dict(result.diagnostics["settings"]), asdict(self.scorer.settings)
        actions = theirs.pop("policy_actions")
        mine.pop("policy_actions")
        rules = [c for c in ranking.candidates if c.kind == "rule"]
        if theirs != mine or [id(c) for c in rules] != [id(c) for c in self.rules]:
            return False
        intervals = result.intervals or [None] * len(ranking.candidates)
        starts = result.per_start or [None] * len(ranking.candidates)
        rule_scores, rule_intervals, rule_starts = [], [], []
        for c, score, interval, start in zip(ranking.candidates, result.scores, intervals, starts,
                                             strict=True):
            if c.kind == "rule":
                rule_scores.append(float(score))
                rule_intervals.append(interval)
                rule_starts.append(start)
            else:
                self._policies_scored[(actions, id(c))] = (c, float(score), interval, start)
        if self.rules and "rules" not in self._rules_scored:
            self._rules_scored["rules"] = ScoreResult(
                scores=rule_scores, intervals=rule_intervals,
                per_start=rule_starts if result.per_start is not None else None)
        return True

    def with_policy_actions(self, policy_actions: str) -> TwinGate:
        """This gate (same buffer, identification, horizon, margin and rules, the rules' scores shared)
        scoring the PPO candidates with ``policy_actions``."""
        if policy_actions == self.policy_actions:
            return self
        sibling = copy.copy(self)
        sibling.policy_actions = str(policy_actions)
        sibling.scorer = get_scorer("twin", horizon=self.horizon, starts_from=GATE_STARTS_FROM,
                                    policy_actions=sibling.policy_actions, objective=self.objective)
        return sibling

    def _score(self, candidates: Sequence[Candidate]) -> ScoreResult:
        return self.scorer.score(list(candidates), self.buffer, identification=self.identification)

    def score(self, candidates: Sequence[Candidate]) -> Ranking:
        """``candidates`` (PPO policies) and the rules, with their gate scores, as a ranking whose pick is
        the best-scored policy (the rules scored once per instance)."""
        policies = [c for c in candidates if c.kind == "policy"]
        if len(policies) != len(candidates):
            raise ValueError("the gate's candidates are PPO policies; it adds the rules itself")
        if "rules" not in self._rules_scored:
            self._rules_scored["rules"] = (self._score(self.rules) if self.rules
                                           else ScoreResult(scores=[], per_start=[]))
        rule_scores = self._rules_scored["rules"]
        adopted = {id(c): self._policies_scored.get((self.policy_actions, id(c))) for c in policies}
        known = {key: entry[1:] for key, entry in adopted.items() if entry is not None}
        fresh = [c for c in policies if id(c) not in known]
        scored = self._score(fresh) if fresh else ScoreResult(scores=[], per_start=[])
        fresh_intervals = scored.intervals or [None] * len(fresh)
        fresh_starts = scored.per_start or [None] * len(fresh)
        for c, score, interval, start in zip(fresh, scored.scores, fresh_intervals, fresh_starts,
                                             strict=True):
            known[id(c)] = (float(score), interval, start)
        pool = [*policies, *self.rules]
        rule_intervals = rule_scores.intervals or [None] * len(self.rules)
        intervals = [*(known[id(c)][1] for c in policies), *rule_intervals]
        starts = [*(known[id(c)][2] for c in policies), *(rule_scores.per_start or [None] * len(self.rules))]
        result = ScoreResult(scores=[*(known[id(c)][0] for c in policies), *rule_scores.scores],
                             intervals=intervals,
                             per_start=starts if all(start is not None for start in starts) else None)
        best = max(range(len(policies)), key=lambda i: result.scores[i]) if policies else 0
        return Ranking(pool, result, pool[best], "twin")

    def run(self, candidates: Sequence[Candidate], allow_mpc: bool = True) -> tuple[Gate, Ranking]:
        """The gate's decision among ``candidates`` and the rules, and the scored pool it chose from.

        The decision's record adds ``scores`` (each candidate's gate score by name), ``horizon``,
        ``starts_from`` and ``policy_actions`` (how the PPO candidates were scored)."""
        ranking = self.score(candidates)
        gate = GateStage(self.margin, allow_mpc=allow_mpc, evidence=self.evidence).run(ranking)
        assert ranking.result is not None
        gate.record["scores"] = {c.name: float(score)
                                 for c, score in zip(ranking.candidates, ranking.result.scores, strict=True)}
        gate.record["horizon"] = self.horizon
        gate.record["starts_from"] = GATE_STARTS_FROM
        gate.record["objective"] = self.objective
        gate.record["policy_actions"] = self.policy_actions
        return gate, ranking


def finetune_check(twin_gate: TwinGate, policy: Candidate, allow_mpc: bool = True,
                   margin: float | None = None) -> tuple[Candidate | None, dict[str, Any]]:
    """The fine-tuning check of a PPO policy fine-tuned live on a trusted twin (``FTC_FINETUNE_CHECK_EVERY``):
    the gate's decision taken again between the policy as it is now and the rules, their scores the
    gate's (``twin_gate``, the one that chose the policy, so the same roll-outs, margin and evidence; the
    policy scored as the gate scored it, sampled when it explores live).

    The gate prefers a PPO policy within its margin of the best rule because it can go on learning; the
    check asks whether it did: once the best rule beats the policy, as fine-tuning has moved it, by more
    than the margin on the evidence (:func:`check_keeps`), the rule should fly. On the composite split
    a rehearsed library policy chosen 0.3 % below MPC on the twin ended 1.4-2.2 % below MPC with the true
    fault after 40,000 live steps (docs/results/composite20); nothing else watches a policy fine-tuned
    live, whose sampled episodes move as it learns.

    ``margin`` (None: the gate's) is how far behind the best rule the policy may be and keep learning.
    Returns the rule that should fly instead (None: the policy keeps learning) and the check's record.
    """
    started = time.perf_counter()
    margin = twin_gate.margin if margin is None else float(margin)
    # the gate without evidence names the best rule and the paired error; the check weighs them itself.
    # A rule the check lets take over is ahead beyond the margin on the scores alone, so it is this
    # gate's choice too (the evidence only ever adds to the policy's side)
    gate = GateStage(margin, allow_mpc=allow_mpc, evidence=0.0).run(twin_gate.score([policy]))
    record = gate.record
    best_policy, best_rule = record["best_policy"] or {}, record["best_rule"] or {}
    keeps = not best_rule or check_keeps(float(best_policy["score"]), float(best_rule["score"]),
                                         record.get("paired_se"), margin, twin_gate.evidence)
    out = {
        "score": best_policy.get("score"),
        "rule": best_rule.get("name"),
        "rule_score": best_rule.get("score"),
        "paired_se": record.get("paired_se"),
        "keeps": keeps,
        "margin": margin,
        "evidence": twin_gate.evidence,
        "wall_s": round(time.perf_counter() - started, 6),
    }
    if keeps:
        return None, out
    assert gate.choice.kind == "rule", "the check switched to a rule the gate did not choose"
    return gate.choice, out


def check_keeps(score: float, rule_score: float, paired_se: float | None, margin: float,
                evidence: float) -> bool:
    """The fine-tuning check's decision: the policy keeps learning unless the rule's lead over it, less
    ``evidence`` paired standard errors, is more than ``margin`` of the rule's score.

    The gate puts the burden of proof on the policy (its lead less the evidence must stay within the
    margin) because nothing has flown yet; the check puts it on the rule, because switching ends the
    fine-tuning for good. With the gate's direction 18 of 33 checked flights on four composite targets
    switched, 16 of them from a policy 0.2-0.9 % behind the rule on one check's 4 start states, inside
    one paired standard error of the margin; on the three targets that combine leaks with stuck valves
    the 15 switched flights changed by -2.0 to +1.2 % (mean -0.27 %) against no check
    (docs/results: the fine-tuning check).
    """
    return GateStage.within_margin(score - rule_score + evidence * (paired_se or 0.0), rule_score, margin)


def fresh_optimizer(model: Any) -> None:
    """Replace ``model``'s optimiser by a new one of the same class and settings (zero moments)."""
    policy = model.policy
    policy.optimizer = policy.optimizer_class(
        policy.parameters(), lr=model.lr_schedule(1.0), **policy.optimizer_kwargs
    )


class FineTuneStage:
    """The pick's PPO model, prepared for online fine-tuning for the rest of the budget.

    :param budget: fine-tuning steps of an adaptation (after the buffer)
    :param rollout_steps: transitions per PPO update (one stream: the configuration's rollout size)
    :param lockstep: updates run in the calling thread (reproducible; see the module docstring)
    """

    def __init__(self, budget: int, rollout_steps: int, lockstep: bool) -> None:
        self.budget = int(budget)
        self.rollout_steps = int(rollout_steps)
        self.lockstep = bool(lockstep)

    def tuner(
        self, model: Any, *, steps_done: int = 0, resumed: bool = False, seed: int | None = None,
        **options: Any,
    ) -> Any:
        """An :class:`~service.rl.online.OnlineFineTuner` of ``model`` for ``budget - steps_done`` steps.

        A new adaptation (``resumed`` False) starts Adam fresh; a resumed one keeps the checkpoint's. In
        lockstep with a ``seed``, the global generators are seeded ``seed + 1`` first. ``options`` go to
        the tuner (``on_update``, ``plant_id``, ``policy_id``, ``learner``, ``archive_every``, ...).
        """
        from service.rl.online import OnlineFineTuner

        if not resumed:
            fresh_optimizer(model)
        if self.lockstep and seed is not None:
            seed_everything(seed + 1)
        return OnlineFineTuner(
            model, lockstep=self.lockstep, total_timesteps=max(self.budget - steps_done, 1),
            n_steps=self.rollout_steps, **options,
        )


class ConsolidateStage:
    """Where the fine-tuned policy of an adaptation is stored: under the fault the data support (the
    controller writes it, with its parent and figures, in one transaction through its outbox).

    The fault is the diagnosis when the data do not contradict it (its key is what the next exact match
    looks up); else the identified fault when the family explains the data; else the event's own unknown
    fault, so an unexplained fault's policy is never taken for another fault's exact match.
    """

    @staticmethod
    def fault(diagnosis: Any, identified: Identified | None, unknown: Any) -> Any:
        rejected = identified is not None and identified.diagnosis_rejected
        if diagnosis is not None and not rejected:
            return diagnosis
        fault = identified.fault if identified is not None else None
        if fault is not None and fault.components:
            return fault
        return unknown

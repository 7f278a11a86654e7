"""What identifies an F-matrix run: the experiment's configuration and the run itself.

A leaf shared by the F-matrix (:mod:`service.experiments.fmatrix`), the cohort executor
(:mod:`service.experiments.cohort_runs`) and the evaluation, so that none of them imports another to
reach these definitions.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from service.rl.ppo import PPO_CONFIG
from service.settings import BUFFER_STEPS, FINETUNE_BUDGET, FINETUNE_CHECK_EVERY
from service.vocabulary import DEFAULT_COHORT_SIZE, Engine  # noqa: F401 - re-exported
from simulator.episode import MAX_EPISODE_STEPS
from simulator.reward import COMPONENTS  # noqa: F401 - the reward components the runs record

CACHE_SCHEMA = 2  # 2: one plant per run, the buffer before the budget (the service's pipeline)
ENGINES = tuple(Engine)
RULES = ("closed", "random", "mpc")
RUN_KINDS = ("buffer", "finetune", "vanilla", "scratch", "rule", "zero-shot", "adapt")
#: The adaptation pipelines of issue 13 that an ``adapt`` run flies after the buffer
#: (:mod:`service.experiments.twin_runs`): MPC on the identified twin; rank on the twin (policies and
#: rules) and gate, without rehearsal; the whole pipeline (rank, rehearse, gate, then live PPO); the same
#: without exploration on the live plant (the gated policy flies deterministically).
ADAPT_METHODS = ("mpc-twin", "twin-norehearsal", "twin", "twin-noexplore")
#: The adapt methods that rehearse on the twin: their cache keys also carry the rehearsal's own defaults
#: (:func:`rehearsal_fingerprint`), so a run rehearsed the old way is not reused.
REHEARSED_METHODS = ("twin", "twin-noexplore")
#: ExperimentConfig fields only ``adapt`` runs depend on (left out of every other run's cache key).
ADAPT_FIELDS = frozenset({"rehearsal_steps", "twin_rate", "gate_margin", "gate_horizon",
                          "gate_policy_actions", "gate_objective", "gate_evidence", "rank"})
#: How the twin pipelines' gate scores a PPO candidate (``ExperimentConfig.gate_policy_actions``):
#: ``as-flown`` (sampled actions where the gated policy is fine-tuned live, Twin and Twin (no rehearsal);
#: deterministic where it flies unlearned, Twin (no exploration)), or one way for every method.
GATE_POLICY_ACTIONS = ("as-flown", "deterministic", "sampled")
#: ExperimentConfig fields left out of every run's cache key at their zero default, so that the keys of
#: the runs computed before those fields existed (noise-free sensors) stay what they were.
ZERO_DEFAULT_FIELDS = frozenset({"sensor_noise"})
#: ExperimentConfig fields that enter an adapt run's cache key in a payload of their own (where they
#: apply), not through :meth:`ExperimentConfig.fingerprint`.
KEYED_APART = frozenset({"live_monitor", "finetune_check_every"})
#: The adapt methods whose gated PPO policy is fine-tuned live (it flies PPO's sampled actions), and so
#: is watched by the fine-tuning check (``ExperimentConfig.finetune_check_every``)
LIVE_LEARNING = ("twin-norehearsal", "twin")
#: The largest sensor noise (m) a run takes: the controller's own bound (``FTC_SENSOR_NOISE``).
MAX_SENSOR_NOISE = 0.1
#: PPO_CONFIG keys that do not affect any run of the F-matrix (library training only; it never calls
#: train_policy).
NOT_IN_FINGERPRINT = frozenset({"total_steps", "select_every", "select_episodes"})
#: Seed of the zero-shot evaluation episodes (independent of the fine-tuning seeds).
ZERO_SHOT_SEED = 10_000


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that determines a run's result besides the run itself and the policies.

    A learning run is what the service does after a fault event (:mod:`service.control.pipeline`): one
    plant, ``buffer_steps`` steps of the extant policy, then ``budget`` steps of fine-tuning, so its
    curves span :attr:`span` steps from the event; every other method (rules, Scratch) is measured over
    the same span. ``plants`` is kept for the command line's old form: 0 or 1, both one plant (runs of
    ten plants learning together, the old layout, are gone: the service flies one stream).
    ``engine`` says how learning runs are computed: ``cohort`` (many runs at once,
    :mod:`service.experiments.cohort_runs`) or ``sb3`` (the lockstep controller itself,
    :mod:`service.experiments.live`); the two draw their random numbers differently, so each has its
    own cache. ``rehearsal_steps`` bounds the PPO twin steps of an ``adapt`` run's rehearsal (its
    imitation's MPC steps come on top); ``twin_rate`` is the fixed rate (twin steps per live second, a
    live step being 1 s) that converts the twin steps a rehearsal spends into the interim live steps
    flown meanwhile, so results do not depend on the machine's load. The gate compares its candidates'
    pessimistic twin returns over ``gate_horizon`` steps and prefers a PPO policy within ``gate_margin``
    (relative): over the ranking's 50 steps a rule's lead is compressed (on valves25-1, MPC 76.9 against
    75.7 for the extant policy, which fine-tuned ends 3.0-3.7 % below MPC on the twin over 40,000
    steps, docs/results), so the gate looks a whole episode ahead. ``gate_policy_actions`` says how the
    gate flies a PPO candidate on the twin (:data:`GATE_POLICY_ACTIONS`; ``as-flown`` by default: as the
    method will fly it live; ``deterministic`` is the gate before the option existed).
    ``gate_objective`` says what a gate roll-out measures (``rate``, the default: its reward per step
    times the horizon, what a live plant earns when it restarts after an early end; ``return``: the
    episode return, the gate before 2026-12-20; :class:`~service.control.pipeline.TwinGate`).
    ``gate_evidence`` is how many standard errors of the start-by-start difference a PPO policy's lead
    over a rule must survive (:class:`~service.control.pipeline.GateStage`; 0: the gate before
    2026-12-25). All are in every ``adapt`` run's cache key, so runs of an old gate are not reused.
    ``live_monitor`` models the controller's live monitor of a controller flying unchanged on a trusted
    twin (:func:`monitor_fingerprint`; False: the runs before 2026-12-25, whose keys it leaves as they
    were). ``finetune_check_every`` models the controller's fine-tuning check of a PPO policy fine-tuned
    live on a trusted twin (``FTC_FINETUNE_CHECK_EVERY``, its default; 0: off, the runs before
    2026-12-25, whose keys it leaves as they were; it enters only the keys of :data:`LIVE_LEARNING`).

    ``sensor_noise`` (m) is the standard deviation of every plant's level sensors in every run (0: noise-
    free). The policies, rules and buffers see the readings (true level + N(0, sigma^2), clipped to the
    tank, from each plant's generator derived from its seed, as :class:`~simulator.vector.PlantBatch`
    draws it), the plant integrates and rewards the true levels, and the twin pipelines' identification
    assumes that noise level. It enters the cache key only when non-zero.
    """

    budget: int = FINETUNE_BUDGET
    buffer_steps: int = BUFFER_STEPS
    zero_shot_episodes: int = 3
    mpc_horizon: int = 10
    plants: int = 1
    engine: str = "cohort"
    rehearsal_steps: int = 5_000
    twin_rate: float = 500.0
    gate_margin: float = 0.005
    gate_horizon: int = MAX_EPISODE_STEPS
    sensor_noise: float = 0.0
    gate_policy_actions: str = "as-flown"
    gate_objective: str = "rate"
    gate_evidence: float = 1.0
    live_monitor: bool = True
    finetune_check_every: int = FINETUNE_CHECK_EVERY

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.plants not in (0, 1):
            raise ValueError(f"a learning run flies one plant, as the service does: plants must be 1, got "
                             f"{self.plants}")
        object.__setattr__(self, "plants", 1)
        if self.buffer_steps < 1:
            raise ValueError("buffer_steps must be >= 1")
        if self.budget < 1:
            raise ValueError(f"the fine-tuning budget must be >= 1 step, got {self.budget}")
        if self.rehearsal_steps < 0:
            raise ValueError(f"rehearsal_steps must be >= 0, got {self.rehearsal_steps}")
        if not self.twin_rate > 0 or not self.twin_rate < float("inf"):
            raise ValueError(f"twin_rate must be a finite number > 0, got {self.twin_rate}")
        if not 0 <= self.gate_margin < 1 or self.gate_horizon < 1:
            raise ValueError(f"gate_margin must be in [0, 1) and gate_horizon >= 1, got {self.gate_margin}, "
                             f"{self.gate_horizon}")
        if not 0 <= self.gate_evidence <= 10:
            raise ValueError(f"gate_evidence must be in [0, 10] standard errors, got {self.gate_evidence}")
        if isinstance(self.finetune_check_every, bool) or self.finetune_check_every < 0:
            raise ValueError(f"finetune_check_every must be a number of live steps >= 0 (0: off), got "
                             f"{self.finetune_check_every!r}")
        if self.gate_objective not in ("rate", "return"):
            raise ValueError(f"gate_objective must be one of rate, return, got {self.gate_objective!r}")
        if self.gate_policy_actions not in GATE_POLICY_ACTIONS:
            raise ValueError(f"gate_policy_actions must be one of {', '.join(GATE_POLICY_ACTIONS)}, got "
                             f"{self.gate_policy_actions!r}")
        if (isinstance(self.sensor_noise, bool) or not isinstance(self.sensor_noise, int | float)
                or not 0.0 <= self.sensor_noise <= MAX_SENSOR_NOISE):
            raise ValueError(f"sensor_noise must be a number of metres in [0, {MAX_SENSOR_NOISE}], got "
                             f"{self.sensor_noise!r}")
        object.__setattr__(self, "sensor_noise", float(self.sensor_noise))

    @property
    def span(self) -> int:
        """Steps from the fault event that every method's curve covers: the buffer, then the budget."""
        return self.buffer_steps + self.budget

    def fingerprint(self) -> dict[str, Any]:
        """What goes into every run's cache hash: this configuration and the PPO configuration.

        ``total_steps`` is left out of the PPO part: it is the library's training budget, which no
        run here uses (a run's budget is :attr:`budget`), so changing it must not void the cache. The
        fields of :data:`ZERO_DEFAULT_FIELDS` are left out at 0, so the noise-free runs keep the keys
        they had before sensor noise was an option. ``rank`` is the ``twin`` scorer's settings
        (:class:`~service.reuse.twin_scorer.TwinScoreSettings`), which only ``adapt`` runs use: a run
        ranked the old way is not reused.
        """
        from service.reuse.twin_scorer import TwinScoreSettings

        ppo = {k: v for k, v in PPO_CONFIG.items() if k not in NOT_IN_FINGERPRINT}
        fields = {k: v for k, v in asdict(self).items()
                  if not (k in ZERO_DEFAULT_FIELDS and v == 0) and k not in KEYED_APART}
        # the twin scorer's settings, which the adapt runs' rank stage uses (and so the rehearsal's start)
        rank = asdict(TwinScoreSettings())
        return {"schema": CACHE_SCHEMA, **fields, "rank": rank, "ppo": _jsonable(ppo)}


def rehearsal_fingerprint() -> dict[str, Any]:
    """The rehearsal defaults a rehearsed adapt run uses
    (:class:`~service.control.rehearsal.RehearsalSettings`), less the fields the experiment sets from
    its own configuration or the run (steps, wall bound, seed, MPC look-ahead)."""
    from service.control.rehearsal import RehearsalSettings

    own = {"steps", "wall_s", "seed", "mpc_horizon"}
    return {k: v for k, v in asdict(RehearsalSettings()).items() if k not in own}


def untrusted_fingerprint() -> dict[str, Any]:
    """What an adapt run of a twin pipeline does when the twin is not trusted: the model-free scorer
    (``FTC_UNTRUSTED_SCORER``'s default) and the live gate's M and tolerance (``FTC_MONITOR_EPISODES``,
    ``FTC_MONITOR_TOLERANCE``), the controller's defaults; in the key, so a run that fell back the old way
    is not reused."""
    from service.settings import Settings

    fields = Settings.model_fields
    live_gate = [int(fields["monitor_episodes"].default), float(fields["monitor_tolerance"].default)]
    return {"scorer": fields["untrusted_scorer"].default, "live_gate": live_gate}


def monitor_fingerprint() -> dict[str, Any]:
    """The live monitor of a trusted twin that a twin pipeline's adapt run models
    (``ExperimentConfig.live_monitor``): M and the tolerance (``FTC_MONITOR_EPISODES``,
    ``FTC_MONITOR_TOLERANCE``, the controller's defaults) and the prediction's posterior plants and
    starts; in the key of the runs that model it."""
    from service.control.pipeline import MONITOR_SAMPLES, MONITOR_STARTS

    episodes, tolerance = untrusted_fingerprint()["live_gate"]
    return {"episodes": episodes, "tolerance": tolerance, "samples": MONITOR_SAMPLES,
            "starts": MONITOR_STARTS}


@dataclass(frozen=True)
class Run:
    """One entry of the F-matrix (or of its reference rows)."""

    kind: str
    start: str
    target: str
    seed: int
    #: ``adapt`` runs: the library the pipeline ranks (the extant policy comes on top)
    library: tuple[str, ...] = ()
    #: ``adapt`` runs: the kinds identification may use (empty: the whole family)
    kinds: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in RUN_KINDS:
            raise ValueError(f"unknown run kind {self.kind!r}")
        if self.kind == "adapt" and self.start not in ADAPT_METHODS:
            raise ValueError(f"unknown adaptation {self.start!r}; known: {', '.join(ADAPT_METHODS)}")
        if (self.library or self.kinds) and self.kind != "adapt":
            raise ValueError("only adapt runs take a library and identification kinds")

    def identity(self) -> dict[str, Any]:
        """What identifies the run in its cache key (the adapt-only fields only when set, so that the
        keys of the other runs are what they were before those fields existed)."""
        out = {"kind": self.kind, "start": self.start, "target": self.target, "seed": self.seed}
        if self.library:
            out["library"] = list(self.library)
        if self.kinds:
            out["kinds"] = list(self.kinds)
        return out

    def steps(self, config: ExperimentConfig) -> int:
        """Environment steps the run takes (for progress and time estimates)."""
        if self.kind == "buffer":
            return config.buffer_steps
        if self.kind == "zero-shot":
            return MAX_EPISODE_STEPS * config.zero_shot_episodes
        return config.span

    def label(self) -> str:
        """File-name-safe description (an adapt run's library and kinds by a short hash)."""
        label = f"{self.kind}__{self.start}__{self.target}__s{self.seed}"
        if self.library or self.kinds:
            blob = json.dumps([list(self.library), list(self.kinds)]).encode()
            label += "__" + hashlib.sha256(blob).hexdigest()[:8]
        return label


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, int | float | str | bool) or value is None:
        return value
    return repr(value)

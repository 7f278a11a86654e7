"""The ``twin`` scorer: rank candidates by a pessimistic return predicted on the identified twin.

Stage 1 of issue 13 ("Rank on the twin"). Where the paper's scorers weigh the buffer by each candidate's
action probabilities (and so reward imitating the behaviour), this scorer *flies* every candidate on a
model of the faulty plant:

1. **The twin.** An :class:`~service.reuse.identification.Identification` of the buffer (given, or made
   here from the buffer and an optional diagnosis by :func:`~service.reuse.identification.identify`)
   gives ``samples`` posterior plants (:meth:`Twin.from_identification`; ``samples=0`` is the point
   estimate alone). A ready :class:`~service.reuse.twin.Twin` may be passed instead.
2. **Start states.** The reset levels of ``starts`` seeded episodes
   (:func:`~service.reuse.twin.start_levels`; ``starts_from="reset"``, the default): what the live plant
   flies from its next reset on, which is what a pick is judged on (a 300-step roll-out from a
   late-episode buffer state mostly measures how the fuel left runs out, and ranked closed valves or a
   policy above MPC where live they lost 3-5 %). With ``starts_from="buffer"`` they are instead
   ``starts`` level rows of the buffer, evenly spread over its last ``recent`` rows (the most recent row
   included): the states the plant is in now.
3. **Roll-outs.** Every candidate, PPO policy or rule, flies ``horizon`` steps from every start on every
   posterior plant, all in one :meth:`Twin.returns` call (C x S x K episodes per batched plant step). A
   PPO policy flies valves drawn from its Bernoulli distribution (``policy_actions="sampled"``, the
   default; seeded ``seed``, common to all candidates and plants): how it flies while it is fine-tuned
   live; or, with ``policy_actions="deterministic"``, its deterministic action (how it flies unlearned).
4. **Score.** For each candidate, the per-plant return ``R_s`` (mean over the starts) gives the posterior
   mean ``m`` and spread ``sd`` (standard deviation over the S plants). The score is the lower
   confidence bound ``m - k * sd`` and the interval ``(m - k * sd, m + k * sd)``: pessimism about what
   identification could not pin down, so a candidate is not chosen because the model is uncertain about
   it. The starts are shared by all candidates (a paired comparison), so their spread is not counted
   as uncertainty; with one plant (a perfect twin, or ``samples=0``) the interval is a point.

Scores are returns (or, ``objective="rate"``, the default, reward rates times the horizon) over
``horizon`` steps (sums of simulator/reward.py rewards): only their order matters. ``diagnostics``
records the identification used (``explained`` among it: when False the twin is not to be trusted, and
the pipeline should fall back to a model-free scorer; this scorer still ranks and says so), the settings
and each candidate's mean, spread and interval.

The controller's flow (identification first, so the MPC rule can be built on the identified fault)::

    scorer = get_scorer("twin")
    identification = scorer.identification_for(buffer, diagnosis=diagnosis)  # or the adaptation's own
    candidates = [*policy_candidates, *rule_candidates(identification)]      # closed valves, MPC on it
    result = scorer.score(candidates, buffer, identification=identification)
    pick = candidates[result.best_index()]  # pick.is_rule: fly pick.policy.act(levels); policy_id None
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from service.reuse.buffer import TransitionBuffer
from service.reuse.identification import Identification, IdentificationSettings, identify
from service.reuse.rules import ModelPredictive, make_rule
from service.reuse.scorers import Candidate, Scorer, ScoreResult, register_scorer
from service.reuse.twin import OBJECTIVES, POLICY_ACTIONS, Twin, start_levels

logger = logging.getLogger(__name__)

#: The rules offered beside the library by default: all valves closed, and MPC on the identified twin.
DEFAULT_RULES = ("closed", "mpc")
#: where the roll-outs start: the buffer's recent states, or seeded reset levels
START_SOURCES = ("buffer", "reset")


@dataclass(frozen=True)
class TwinScoreSettings:
    """Knobs of the ``twin`` scorer.

    The defaults score what a pick is judged on: whole episodes (300 steps) from 4 seeded reset levels,
    on 8 posterior plants, a PPO policy flying its sampled valves (as it flies while fine-tuned live),
    each roll-out scored by its reward rate; the gate's own settings
    (:class:`~service.control.pipeline.TwinGate`), so the gate reuses the ranking's scores. On the
    catalogue protocol's F-matrix (80 buffers, 160 units, docs/performance.md, "Twin-rank's selection")
    they cut the pick's normalised regret on the fine-tuned AuC from 0.36 (the defaults before
    2026-12-20: 50 steps from the buffer's recent states, deterministic, return) to 0.083: over 50 steps
    doing little wins, the activity cost of a transfer being paid before its pay-off, and a policy that is
    fine-tuned live flies sampled. Fewer plants rank as well but gate worse: on the composite split's
    F-matrices 2, 4 and 8 plants gave the same normalised regret at noise 0 (0.095) and 4 gave 0.211
    against 0.231 at 2 mm, but with 4 the gate (which scores with these settings) chose a PPO policy
    within its margin of MPC in 2 of 8 units at 2 mm, and Twin lost 0.54 % of AuC there
    (docs/results). 2 start states instead of 4 rank worse (0.144). A ranking of 31 candidates takes more
    than a second on one core, most of it MPC's roll-outs (MPC's look-ahead costs 20-40 % more with leaks
    or two stuck valves; docs/performance.md, "Ranking on the twin").

    :param horizon: steps each candidate flies on the twin from each start
    :param samples: posterior plants of the twin (0: the point estimate only)
    :param starts: start states (K)
    :param recent: the last ``recent`` buffer rows the starts are spread over (0: the whole buffer)
    :param starts_from: ``"buffer"`` (the buffer's recent states) or ``"reset"`` (the reset levels of
        episodes seeded 0 .. K-1; ``recent`` is then unused)
    :param k: width of the confidence bound, in posterior standard deviations (the score is
        ``mean - k * sd``; 0 ranks by the posterior mean)
    :param seed: seeds the posterior draw (and the identification made here)
    :param mpc_horizon: look-ahead of the MPC rule that :func:`rule_candidates` builds
    :param policy_actions: ``"deterministic"`` (a PPO policy's deterministic action) or ``"sampled"``
        (valves drawn from its Bernoulli distribution, the draws seeded ``seed``); rules are unaffected
    :param objective: ``"return"`` (each roll-out's return) or ``"rate"`` (its reward per step times the
        horizon: what a live plant that restarts after an early end earns; :meth:`Twin.returns`)
    """

    horizon: int = 300
    samples: int = 8
    starts: int = 4
    recent: int = 100
    k: float = 1.0
    seed: int = 0
    mpc_horizon: int = 10
    starts_from: str = "reset"
    policy_actions: str = "sampled"
    objective: str = "rate"

    def __post_init__(self) -> None:
        if self.policy_actions not in POLICY_ACTIONS:
            known = ", ".join(POLICY_ACTIONS)
            raise ValueError(f"policy_actions must be one of {known}, got {self.policy_actions!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}")
        if self.starts_from not in START_SOURCES:
            known = ", ".join(START_SOURCES)
            raise ValueError(f"starts_from must be one of {known}, got {self.starts_from!r}")
        if self.horizon < 1 or self.starts < 1:
            raise ValueError(f"horizon and starts must be >= 1, got {self.horizon}, {self.starts}")
        if self.samples < 0 or self.recent < 0 or self.mpc_horizon < 1:
            raise ValueError("samples and recent must be >= 0 and mpc_horizon >= 1")
        if not np.isfinite(self.k) or self.k < 0:
            raise ValueError(f"k must be a finite number >= 0, got {self.k}")


def recent_states(buffer: TransitionBuffer, count: int, recent: int = 0) -> np.ndarray:
    """``count`` level rows (K, 6) evenly spread over the buffer's last ``recent`` rows (0: all rows),
    the last row included; fewer when the buffer has fewer rows. ValueError on an empty buffer."""
    if len(buffer) == 0:
        raise ValueError("the buffer is empty: no start states")
    levels = buffer.levels[-recent:] if recent > 0 else buffer.levels
    rows = np.unique(np.round(np.linspace(0, len(levels) - 1, count)).astype(int))
    return np.array(levels[rows], dtype=np.float64)


def rule_candidates(
    fault: Any = None, names: Sequence[str] = DEFAULT_RULES, mpc_horizon: int = 10
) -> list[Candidate]:
    """Rule candidates (``kind`` "rule", ``policy_id`` None) for the twin scorer.

    :param fault: what ``mpc`` plans with: an :class:`Identification` (its identified fault: MPC on the
        twin's point estimate), or anything :func:`~simulator.faults.parse_fault` takes (None: nominal)
    :param names: rules of :mod:`service.reuse.rules` (``closed``, ``random``, ``mpc``)
    :param mpc_horizon: the MPC's look-ahead (steps)
    """
    if isinstance(fault, Identification):
        fault = fault.fault
    out = []
    for name in names:
        rule = ModelPredictive(fault, horizon=mpc_horizon) if name == "mpc" else make_rule(name, fault)
        out.append(Candidate(None, rule, name, kind="rule"))
    return out


def _confidence(per_plant: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean and standard deviation over plants of (C, S) returns (sd 0 with one plant)."""
    mean = per_plant.mean(axis=1)
    if per_plant.shape[1] < 2:
        return mean, np.zeros_like(mean)
    return mean, per_plant.std(axis=1, ddof=1)


@register_scorer
class TwinScorer(Scorer):
    """Pessimistic predicted return on the identified twin (see the module docstring).

    :param settings: a :class:`TwinScoreSettings` (None: the defaults); keyword ``overrides`` replace
        single fields of it (``get_scorer("twin", horizon=100)``)
    :param identification: the identification to build the twin from (None: identified from the buffer)
    :param diagnosis: the diagnosis passed to the identification made here (anything ``parse_fault``
        takes)
    :param identification_settings: for the identification made here (sensor noise among them)
    """

    name = "twin"
    description = "lower confidence bound of the reward rate predicted on the identified twin from resets"

    def __init__(
        self,
        settings: TwinScoreSettings | None = None,
        *,
        identification: Identification | None = None,
        diagnosis: Any = None,
        identification_settings: IdentificationSettings | None = None,
        **overrides: Any,
    ) -> None:
        settings = settings or TwinScoreSettings()
        self.settings = replace(settings, **overrides) if overrides else settings
        self.identification = identification
        self.diagnosis = diagnosis
        self.identification_settings = identification_settings

    def identification_for(
        self, buffer: TransitionBuffer, identification: Identification | None = None, diagnosis: Any = None
    ) -> Identification:
        """The identification a ranking of ``buffer`` uses: the one given here, else the scorer's own,
        else :func:`identify` on the buffer (with the given diagnosis, else the scorer's)."""
        chosen = identification if identification is not None else self.identification
        if chosen is not None:
            return chosen
        return identify(
            buffer,
            diagnosis if diagnosis is not None else self.diagnosis,
            self.identification_settings,
            seed=self.settings.seed,
        )

    def twin_for(self, identification: Identification) -> Twin:
        """The twin of ``identification`` with the settings' posterior draw."""
        settings = self.settings
        return Twin.from_identification(identification, samples=settings.samples, seed=settings.seed)

    def score(
        self,
        candidates: Sequence[Candidate],
        buffer: TransitionBuffer,
        *,
        identification: Identification | None = None,
        diagnosis: Any = None,
        twin: Twin | None = None,
    ) -> ScoreResult:
        """Lower confidence bound of each candidate's return on the twin; ``intervals`` its interval.

        :param identification: overrides the scorer's (None: the scorer's, else identified from ``buffer``)
        :param diagnosis: for the identification made here, when there is none
        :param twin: a ready twin (its plants are the posterior); skips identification altogether
        """
        self._check(candidates, buffer)
        settings = self.settings
        started = time.perf_counter()
        ident: Identification | None = None
        if twin is None:
            ident = self.identification_for(buffer, identification, diagnosis)
            twin = self.twin_for(ident)
        identified = time.perf_counter()
        if settings.starts_from == "reset":
            starts = start_levels(range(settings.starts))
        else:
            starts = recent_states(buffer, settings.starts, settings.recent)
        returns = twin.returns([c.policy for c in candidates], starts, settings.horizon,
                               policy_actions=settings.policy_actions, seed=settings.seed,
                               objective=settings.objective)  # (C, S, K)
        mean, spread = _confidence(returns.mean(axis=2))
        low, high = mean - settings.k * spread, mean + settings.k * spread
        finished = time.perf_counter()
        diagnostics: dict[str, Any] = {
            "candidates": [
                {
                    "policy_id": c.policy_id,
                    "name": c.name,
                    "kind": c.kind,
                    "mean": float(mean[i]),
                    "spread": float(spread[i]),
                    "low": float(low[i]),
                    "high": float(high[i]),
                }
                for i, c in enumerate(candidates)
            ],
            "settings": asdict(settings),
            "plants": twin.samples,
            "start_levels": starts.tolist(),
            "identification": None if ident is None else _identification_summary(ident),
            "seconds": finished - started,
            "identify_seconds": identified - started,
            "rollout_seconds": finished - identified,
        }
        if ident is not None and not ident.explained:
            logger.warning(
                "twin scorer: the fault family does not explain the buffer (identified %s): the twin's "
                "ranking is not to be trusted", ident.fault.key,
            )
        return ScoreResult(
            scores=[float(v) for v in low],
            diagnostics=diagnostics,
            intervals=[(float(a), float(b)) for a, b in zip(low, high, strict=True)],
            per_start=returns.mean(axis=1).tolist(),
        )


def _identification_summary(ident: Identification) -> dict[str, Any]:
    """What a ranking record keeps of the identification it ranked on (the full record is the
    adaptation's own)."""
    return {
        "fault": ident.to_dict()["fault"],
        "fault_key": ident.fault.key,
        "explained": ident.explained,
        "unidentified": list(ident.unidentified),
        "diagnosis_agrees": ident.diagnosis_agrees,
    }

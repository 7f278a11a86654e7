"""Model-free rankings for an untrusted twin: ``importance``, which keeps the behaviour policy unless the
buffer shows another candidate is better, and ``extant``, which always keeps it.

The paper's equation 3 (``seed-return``) weighs the buffer's returns by each candidate's probability of
the buffered valves; it never divides by the behaviour policy's probability, so it measures how alike a
candidate acts, not what its actions would earn. This scorer is the corrected, importance-weighted form:
for candidate ``l`` and behaviour (extant) policy ``b``, whose log-probabilities the buffer records,

    D_l = sum_t w_t A_t / sum_t w_t - mean_t A_t,   w_t = min(pi_l(u_t | x_t) / pi_b(u_t | x_t), c),

with ``A_t = G_t - V_b(x_t)`` the behaviour's advantage (``G`` the discounted return, bootstrapped with
``V_b`` where the buffer ends mid-episode): the self-normalised importance-weighted mean of the advantage
under the candidate's action choices, less the behaviour's. ``D_l`` is the first-order (conservative policy
iteration) estimate of what switching from ``b`` to ``l`` gains per step of the behaviour's state
distribution; the behaviour's own ``D`` is 0. Self-normalising keeps the estimate unbiased by a critic that
is off by a constant (a library critic under a fault it never saw), which the clipped, unnormalised form
is not. ``V_b`` is the critic of the candidate that reproduces the buffered
log-probabilities (the extant policy, when it is offered); without one the baseline is the mean return.

The score is a lower confidence bound of ``D_l`` from a moving-block bootstrap over the buffer (blocks of
consecutive steps, since returns are correlated in time): a candidate displaces the behaviour policy only
when the bound is above 0. It is a first-order estimate (the candidate's valves in the extant policy's
states, not the states its own valves would lead to), and on the mismatch split it is biased: it gains on
pump and leak faults and loses on stuck valves (docs/results). So the untrusted twin's default
(``FTC_UNTRUSTED_SCORER``) is ``extant``; ``importance`` is the setting that looks for a gain.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from service.reuse.buffer import TransitionBuffer
from service.reuse.scorers import (
    Candidate,
    PolicyStack,
    Scorer,
    ScoreResult,
    _diagnostics,
    refuse_rules,
    register_scorer,
)
from service.rl.ppo import GAMMA

#: a candidate whose log-probabilities of the buffered valves are all within this of the buffer's is the
#: behaviour policy (its ratios are exactly 1, its score exactly 0)
BEHAVIOUR_TOLERANCE = 1e-4


def log_ratios_to_behaviour(log_probs: np.ndarray, buffer: TransitionBuffer) -> np.ndarray:
    """Each candidate's log importance ratio per buffered step, ``(candidates, steps)``: its
    log-probability of the buffered valves (rows of ``log_probs``) less the one the buffer recorded."""
    return log_probs - buffer.log_probs[None, :]


def behaviour_rows(log_ratios: np.ndarray) -> np.ndarray:
    """Which candidates are the buffer's behaviour policy: every log ratio (``log_ratios_to_behaviour``)
    within ``BEHAVIOUR_TOLERANCE`` of 0."""
    return np.max(np.abs(log_ratios), axis=1) < BEHAVIOUR_TOLERANCE


def block_bootstrap_sums(per_step: np.ndarray, block: int, resamples: int, seed: int) -> np.ndarray:
    """Moving-block bootstrap of each row's sum over ``T`` steps, ``(rows, resamples)``: ``ceil(T / block)``
    blocks of ``block`` consecutive steps drawn with replacement per resample, scaled to ``T`` steps. The
    same ``seed`` draws the same blocks for every row and every call, so sums of several arrays (and the
    candidates' bounds) stay paired."""
    rows, steps = per_step.shape
    block = max(1, min(block, steps))
    n_blocks = -(-steps // block)
    rng = np.random.default_rng(seed)
    starts = rng.integers(0, steps - block + 1, size=(resamples, n_blocks))
    cumulative = np.concatenate([np.zeros((rows, 1)), np.cumsum(per_step, axis=1)], axis=1)
    sums = cumulative[:, starts + block] - cumulative[:, starts]  # (rows, resamples, blocks)
    return sums.sum(axis=2) * (steps / (n_blocks * block))


@register_scorer
class ImportanceScorer(Scorer):
    """Importance-weighted advantage over the buffer's behaviour policy, scored at its bootstrap lower
    bound (module docstring). ``intervals`` holds each candidate's two-sided interval of ``D``."""

    name = "importance"
    description = ("importance-weighted advantage of each candidate over the buffer's behaviour policy, at a "
                   "block-bootstrap lower bound (0 for the behaviour policy itself)")

    def __init__(self, gamma: float = GAMMA, clip: float = 5.0, block: int = 50, resamples: int = 2_000,
                 confidence: float = 0.95, seed: int = 0) -> None:
        if clip <= 1.0:
            raise ValueError(f"the ratio clip must exceed 1, got {clip}")
        if not 0.5 < confidence < 1.0:
            raise ValueError(f"confidence must lie in (0.5, 1), got {confidence}")
        if block < 1 or resamples < 1:
            raise ValueError(f"block and resamples must be >= 1, got {block} and {resamples}")
        self.gamma, self.clip, self.block = gamma, clip, block
        self.resamples, self.confidence, self.seed = resamples, confidence, seed

    def score(self, candidates: Sequence[Candidate], buffer: TransitionBuffer) -> ScoreResult:
        self._check(candidates, buffer)
        refuse_rules(candidates, f"the {self.name} scorer")
        if not np.all(np.isfinite(buffer.log_probs)):
            raise ValueError("the importance scorer needs the behaviour policy's finite log-probabilities "
                             "of the buffered valves")
        started = time.perf_counter()
        stack = PolicyStack([c.policy for c in candidates])
        log_ratios = log_ratios_to_behaviour(stack.action_log_probs(buffer.levels, buffer.valves), buffer)
        behaviour = behaviour_rows(log_ratios)
        ratios = np.exp(np.minimum(log_ratios, np.log(self.clip)))
        ratios[behaviour] = 1.0
        if behaviour.any():
            row = int(np.flatnonzero(behaviour)[0])
            values = stack.values(np.vstack([buffer.levels, buffer.next_levels[-1:]]))[row]
            returns = buffer.discounted_returns(self.gamma, tail_value=float(values[-1]))
            baseline: np.ndarray | float = values[:-1]
        else:
            returns = buffer.discounted_returns(self.gamma)
            baseline = float(returns.mean())
        advantages = (returns - baseline)[None, :]
        estimate = (ratios * advantages).sum(axis=1) / ratios.sum(axis=1) - advantages.mean()
        draw = {"block": self.block, "resamples": self.resamples, "seed": self.seed}
        weighted = block_bootstrap_sums(ratios * advantages, **draw)
        weights = block_bootstrap_sums(ratios, **draw)
        plain = block_bootstrap_sums(advantages, **draw) / len(buffer)
        resampled = weighted / np.maximum(weights, 1e-300) - plain
        low = np.quantile(resampled, 1.0 - self.confidence, axis=1)
        high = np.quantile(resampled, self.confidence, axis=1)
        low[behaviour], high[behaviour] = 0.0, 0.0
        raw = np.exp(log_ratios)
        ess = raw.sum(axis=1) ** 2 / np.maximum((raw ** 2).sum(axis=1), 1e-300)
        diagnostics = _diagnostics(
            candidates, started, estimate=estimate, effective_steps=ess,
            clipped_share=(raw > self.clip).mean(axis=1), behaviour=behaviour.astype(float),
        )
        diagnostics["baseline"] = "behaviour critic" if behaviour.any() else "mean return"
        return ScoreResult(scores=[float(s) for s in low], diagnostics=diagnostics,
                           intervals=[(float(a), float(b)) for a, b in zip(low, high, strict=True)])


@register_scorer
class ExtantScorer(Scorer):
    """Keep the behaviour policy: the candidate that reproduces the buffer's log-probabilities (the extant
    policy) scores 0, every other -1; without one, the first candidate scores 0 (the controller and the
    experiments offer the extant policy first).

    The untrusted twin's default (``FTC_UNTRUSTED_SCORER``): with no model to trust, the adaptation that is
    never worse than doing nothing is fine-tuning the extant policy. ``importance`` is the alternative that
    looks for a better policy in the buffer, and on the mismatch split gains on some faults and loses on
    others (docs/results).
    """

    name = "extant"
    description = "the extant (behaviour) policy keeps the plant: 0 for it, -1 for every other candidate"

    def score(self, candidates: Sequence[Candidate], buffer: TransitionBuffer) -> ScoreResult:
        self._check(candidates, buffer)
        refuse_rules(candidates, f"the {self.name} scorer")
        started = time.perf_counter()
        behaviour = np.zeros(len(candidates), dtype=bool)
        if np.all(np.isfinite(buffer.log_probs)):
            stack = PolicyStack([c.policy for c in candidates])
            log_probs = stack.action_log_probs(buffer.levels, buffer.valves)
            behaviour = behaviour_rows(log_ratios_to_behaviour(log_probs, buffer))
        kept = int(np.flatnonzero(behaviour)[0]) if behaviour.any() else 0
        scores = [0.0 if i == kept else -1.0 for i in range(len(candidates))]
        diagnostics = _diagnostics(candidates, started, behaviour=behaviour.astype(float))
        diagnostics["kept"] = "behaviour policy" if behaviour.any() else "first candidate"
        return ScoreResult(scores=scores, diagnostics=diagnostics)

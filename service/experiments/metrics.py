"""Metrics of the paper's evaluation, as pure functions on per-step curves.

A *curve* is the per-step value of one quantity (the total reward, or one reward component) over the
whole step budget from fault onset, one entry per environment step, buffer steps included. Every metric
here is a plain function of such arrays so it can be checked on hand-made curves.

Windows: the paper's budget is 40,000 steps with a 2,000-step jump-start window and a 4,000-step
asymptote window. Reduced budgets keep the same *fractions* (5 % and 10 % of the budget), see
:func:`windows_for_budget`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeAlias

import numpy as np
from scipy import stats

from service.settings import FINETUNE_BUDGET

#: A sequence of numbers or a numpy array of them.
Values: TypeAlias = Sequence[float] | np.ndarray

PAPER_BUDGET = FINETUNE_BUDGET
JUMP_START_STEPS = 2_000
ASYMPTOTE_STEPS = 4_000
LEARNING_SPEED_FRACTION = 0.98


def windows_for_budget(budget: int) -> tuple[int, int]:
    """(jump-start window, asymptote window) for a budget: 2,000 and 4,000 at the paper's 40,000 steps.

    Smaller budgets scale both windows by budget / 40,000 (never below one step) so a reduced run
    measures the same parts of the learning curve.
    """
    if budget <= 0:
        raise ValueError(f"budget must be positive, got {budget}")
    scale = budget / PAPER_BUDGET
    return max(1, round(JUMP_START_STEPS * scale)), max(1, round(ASYMPTOTE_STEPS * scale))


def auc_sum(curve: np.ndarray) -> float:
    """Area under a per-step curve: the plain sum of the per-step values over the budget."""
    return float(np.sum(np.asarray(curve, dtype=np.float64)))


def episode_returns(curve: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """Per-episode sums of a per-step curve.

    :param curve: per-step values, shape (T,).
    :param episode_ends: boolean (T,), True on the last step of an episode (terminated or truncated).
        A trailing unfinished episode counts as one more (partial) episode.
    """
    curve = np.asarray(curve, dtype=np.float64)
    ends = np.asarray(episode_ends, dtype=bool)
    if curve.shape != ends.shape:
        raise ValueError(f"curve {curve.shape} and episode_ends {ends.shape} differ in shape")
    cut = np.flatnonzero(ends) + 1
    pieces = np.split(curve, cut)
    return np.array([piece.sum() for piece in pieces if piece.size > 0], dtype=np.float64)


def auc_episode_trapezoid(curve: np.ndarray, episode_ends: np.ndarray) -> float:
    """The paper's AuC: per-episode sums integrated over the episode index with the trapezoid rule."""
    returns = episode_returns(curve, episode_ends)
    if returns.size == 0:
        return 0.0
    if returns.size == 1:
        return float(returns[0])
    return float(np.trapezoid(returns, dx=1.0))


def auc_episode_trapezoid_streams(curve: np.ndarray, episode_ends: np.ndarray, streams: int) -> float:
    """The paper's AuC for ``streams`` plants learning in parallel: the per-plant forms, summed.

    The curves interleave the plants (entry k belongs to plant ``k % streams``); each plant's own
    sequence of episodes is integrated as in :func:`auc_episode_trapezoid`.
    """
    curve = np.asarray(curve, dtype=np.float64)
    ends = np.asarray(episode_ends, dtype=bool)
    if streams < 1 or curve.size % streams:
        raise ValueError(f"a curve of {curve.size} steps does not split into {streams} plants")
    columns = curve.reshape(-1, streams).T
    end_columns = ends.reshape(-1, streams).T
    return float(sum(auc_episode_trapezoid(c, e) for c, e in zip(columns, end_columns, strict=True)))


def jump_start(curve: np.ndarray, window: int = JUMP_START_STEPS) -> float:
    """Mean per-step value over the first ``window`` steps (the whole curve if it is shorter)."""
    curve = np.asarray(curve, dtype=np.float64)
    return float(curve[: max(1, window)].mean())


def asymptote(curve: np.ndarray, window: int = ASYMPTOTE_STEPS) -> float:
    """Mean per-step value over the last ``window`` steps (the whole curve if it is shorter)."""
    curve = np.asarray(curve, dtype=np.float64)
    return float(curve[-max(1, window) :].mean())


def moving_average(curve: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average; entry i is the mean of steps i-window+1 .. i (fewer at the start)."""
    curve = np.asarray(curve, dtype=np.float64)
    window = max(1, int(window))
    csum = np.concatenate([[0.0], np.cumsum(curve)])
    idx = np.arange(1, curve.size + 1)
    lo = np.maximum(0, idx - window)
    return (csum[idx] - csum[lo]) / (idx - lo)


def learning_speed(
    curve: np.ndarray,
    reference_level: float,
    window: int = JUMP_START_STEPS,
    fraction: float = LEARNING_SPEED_FRACTION,
) -> float:
    """Steps until the trailing moving average first reaches ``fraction`` of a reference level.

    The reference is Vanilla's final level (its asymptote) on the same target and seed. Only full
    windows count, so a lucky first step cannot end the search. "98 % of the level" is taken as
    ``level - (1 - fraction) * |level|`` so that it stays below the level when the level is negative.
    Returns ``nan`` when the curve never gets there within the budget.
    """
    curve = np.asarray(curve, dtype=np.float64)
    window = max(1, min(int(window), curve.size))
    threshold = reference_level - (1.0 - fraction) * abs(reference_level)
    average = moving_average(curve, window)
    reached = np.flatnonzero(average[window - 1 :] >= threshold)
    if reached.size == 0:
        return float("nan")
    return float(reached[0] + window)


def normalised_score(value: float, closed_value: float, mpc_value: float) -> float:
    """(J - J_closed) / (J_mpc - J_closed): 0 = all valves closed, 1 = the model-predictive reference."""
    margin = mpc_value - closed_value
    if margin == 0:
        return float("nan")
    return float((value - closed_value) / margin)


def relative_difference(value: float, reference: float) -> float:
    """Difference to a reference in percent of the reference's magnitude (the paper's "+0.67 %")."""
    if reference == 0:
        return float("nan")
    return float((value - reference) / abs(reference) * 100.0)


def selection_regret(outcomes: Values, pick: int) -> float:
    """Oracle's outcome minus the outcome of the picked candidate (>= 0; 0 when the pick is best)."""
    values = np.asarray(outcomes, dtype=np.float64)
    return float(values.max() - values[pick])


def top1_hit(outcomes: Values, pick: int) -> bool:
    """Whether the pick has the best outcome (ties count as a hit)."""
    values = np.asarray(outcomes, dtype=np.float64)
    return bool(values[pick] >= values.max())


def rank_correlation(scores: Values, outcomes: Values) -> float:
    """Spearman's rank correlation between a scorer's scores and the candidates' outcomes.

    ``nan`` when either side is constant or there are fewer than two candidates.
    """
    a = np.asarray(scores, dtype=np.float64)
    b = np.asarray(outcomes, dtype=np.float64)
    if a.size < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(stats.spearmanr(a, b).statistic)


def bootstrap_ci(
    values: Values,
    level: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Mean and percentile bootstrap confidence interval of the mean: (mean, low, high).

    Used on paired differences (method minus Vanilla), one value per (target, seed) unit: resampling
    whole units keeps each pair together. NaNs are dropped; a single value (or values all equal) gives a
    zero-width interval. The interval is :func:`scipy.stats.bootstrap` with the percentile method, seeded.
    """
    data = np.asarray(values, dtype=np.float64)
    data = data[~np.isnan(data)]
    if data.size == 0:
        return float("nan"), float("nan"), float("nan")
    mean = float(data.mean())
    if data.size == 1 or np.ptp(data) == 0:
        return mean, mean, mean
    result = stats.bootstrap(
        (data,), np.mean, n_resamples=n_resamples, confidence_level=level, method="percentile",
        rng=np.random.default_rng(seed),
    )
    return mean, float(result.confidence_interval.low), float(result.confidence_interval.high)


def normalised_of_means_ci(
    values: Values, closed_values: Values, mpc_values: Values, level: float = 0.95,
    n_resamples: int = 10_000, seed: int = 0,
) -> tuple[float, float, float]:
    """The normalised score of a row's means, (mean J - mean J_closed) / (mean J_mpc - mean J_closed),
    with a percentile bootstrap interval over units (resampled whole, so each unit's three values stay
    together): (value, low, high).

    The mean of per-unit ratios (:func:`normalised_score` per unit) swings far from 1 on a unit where MPC
    is barely above closed valves (a small denominator), so one such unit can decide a row; the ratio
    of the means weighs each unit by its margin and says how much of MPC's lead over closed valves the
    method took in the row as a whole. Units with a NaN are dropped; fewer than two units, or no margin in
    the resamples, give a zero-width interval.
    """
    data = np.array([values, closed_values, mpc_values], dtype=np.float64).reshape(3, -1)
    data = data[:, ~np.isnan(data).any(axis=0)]
    if data.shape[1] == 0:
        return float("nan"), float("nan"), float("nan")

    def ratio(j: np.ndarray, closed: np.ndarray, mpc: np.ndarray, axis: int = -1) -> np.ndarray:
        closed_mean = closed.mean(axis=axis)
        with np.errstate(divide="ignore", invalid="ignore"):
            return (j.mean(axis=axis) - closed_mean) / (mpc.mean(axis=axis) - closed_mean)

    value = float(ratio(*data))
    if data.shape[1] == 1 or not np.isfinite(value):
        return value, value, value
    result = stats.bootstrap(
        tuple(data), ratio, paired=True, vectorized=True, n_resamples=n_resamples,
        confidence_level=level, method="percentile", rng=np.random.default_rng(seed),
    )
    low, high = float(result.confidence_interval.low), float(result.confidence_interval.high)
    return (value, low, high) if np.isfinite(low) and np.isfinite(high) else (value, value, value)


def bootstrap_band(
    curves: np.ndarray, level: float = 0.95, n_resamples: int = 1_000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pointwise mean and bootstrap band of a stack of curves (units x points), for the figures."""
    data = np.asarray(curves, dtype=np.float64)
    mean = data.mean(axis=0)
    if data.shape[0] < 2:
        return mean, mean.copy(), mean.copy()
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, data.shape[0], size=(n_resamples, data.shape[0]))
    means = data[idx].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha], axis=0)
    return mean, low, high


def binned(curve: np.ndarray, bins: int) -> np.ndarray:
    """Mean of a per-step curve in ``bins`` equal consecutive chunks (for plotting long curves)."""
    curve = np.asarray(curve, dtype=np.float64)
    bins = max(1, min(bins, curve.size))
    return np.array([chunk.mean() for chunk in np.array_split(curve, bins)])

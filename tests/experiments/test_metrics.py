"""The evaluation metrics on hand-made curves whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.experiments import metrics


def test_auc_is_the_sum_over_the_budget():
    curve = np.full(40_000, 1.5)
    assert metrics.auc_sum(curve) == pytest.approx(60_000.0)
    assert metrics.auc_sum(np.arange(5.0)) == pytest.approx(10.0)


def test_episode_trapezoid_integrates_episode_returns_over_the_episode_index():
    # three episodes of lengths 2, 3, 1 with returns 2, 6, 5; trapezoid = (2+6)/2 + (6+5)/2 = 9.5
    curve = np.array([1.0, 1.0, 2.0, 2.0, 2.0, 5.0])
    ends = np.array([False, True, False, False, True, True])
    assert metrics.episode_returns(curve, ends).tolist() == [2.0, 6.0, 5.0]
    assert metrics.auc_episode_trapezoid(curve, ends) == pytest.approx(9.5)


def test_trailing_unfinished_episode_counts():
    curve = np.array([1.0, 1.0, 3.0])
    ends = np.array([True, False, False])
    assert metrics.episode_returns(curve, ends).tolist() == [1.0, 4.0]
    assert metrics.auc_episode_trapezoid(curve, ends) == pytest.approx(2.5)


def test_jump_start_and_asymptote_read_the_first_and_last_windows():
    curve = np.concatenate([np.zeros(2_000), np.full(34_000, 0.5), np.ones(4_000)])
    assert metrics.jump_start(curve) == pytest.approx(0.0)
    assert metrics.asymptote(curve) == pytest.approx(1.0)
    assert metrics.jump_start(curve, window=4_000) == pytest.approx(0.25)


def test_windows_scale_with_the_budget():
    assert metrics.windows_for_budget(40_000) == (2_000, 4_000)
    assert metrics.windows_for_budget(4_000) == (200, 400)
    with pytest.raises(ValueError):
        metrics.windows_for_budget(0)


def test_learning_speed_on_a_ramp():
    # reward ramps linearly 0 -> 1 over 1,000 steps, then stays at 1; window 100.
    curve = np.concatenate([np.linspace(0.0, 1.0, 1_000), np.ones(3_000)])
    speed = metrics.learning_speed(curve, reference_level=1.0, window=100)
    # the trailing 100-step mean of the ramp reaches 0.98 when its centre is at 0.98 * 999 + ~50
    average = metrics.moving_average(curve, 100)
    expected = int(np.flatnonzero(average[99:] >= 0.98)[0]) + 100
    assert speed == expected
    assert 1_000 < speed < 1_100


def test_learning_speed_never_reached_is_nan_and_a_flat_curve_is_immediate():
    assert math.isnan(metrics.learning_speed(np.zeros(1_000), reference_level=1.0, window=10))
    assert metrics.learning_speed(np.ones(1_000), reference_level=1.0, window=10) == 10


def test_learning_speed_threshold_stays_below_a_negative_level():
    curve = np.full(100, -1.0)
    assert metrics.learning_speed(curve, reference_level=-1.0, window=10) == 10


def test_normalised_score_maps_closed_to_zero_and_mpc_to_one():
    assert metrics.normalised_score(100.0, 100.0, 200.0) == 0.0
    assert metrics.normalised_score(200.0, 100.0, 200.0) == 1.0
    assert metrics.normalised_score(150.0, 100.0, 200.0) == pytest.approx(0.5)
    assert math.isnan(metrics.normalised_score(1.0, 2.0, 2.0))


def test_normalised_of_means_is_not_swung_by_a_unit_without_mpc_margin():
    """Three units take 90 % of a 10-unit MPC margin; a fourth, where MPC is 0.1 above closed valves,
    is 1 below closed: its per-unit ratio is -10 and drags the mean of ratios below 0, while the ratio
    of the row's means stays near 0.9 (what the row took of MPC's lead as a whole)."""
    closed = np.array([100.0, 100.0, 100.0, 100.0])
    mpc = np.array([110.0, 110.0, 110.0, 100.1])
    j = np.array([109.0, 109.0, 109.0, 99.0])
    per_unit = np.mean([metrics.normalised_score(a, b, c) for a, b, c in zip(j, closed, mpc, strict=True)])
    assert per_unit < 0
    value, low, high = metrics.normalised_of_means_ci(j, closed, mpc)
    assert value == pytest.approx((j.mean() - 100.0) / (mpc.mean() - 100.0))
    assert 0.8 < value < 0.9 and low <= value <= high
    # paired resampling: a row that equals MPC on every unit is exactly 1 in every resample
    assert metrics.normalised_of_means_ci(mpc, closed, mpc) == (1.0, 1.0, 1.0)
    # NaN units are dropped; one unit has a zero-width interval
    assert metrics.normalised_of_means_ci([109.0, np.nan], [100.0, 1.0], [110.0, 2.0]) == (
        pytest.approx(0.9), pytest.approx(0.9), pytest.approx(0.9))


def test_relative_difference_in_percent():
    assert metrics.relative_difference(100.67, 100.0) == pytest.approx(0.67)
    assert metrics.relative_difference(-90.0, -100.0) == pytest.approx(10.0)


def test_regret_top1_and_rank_correlation():
    outcomes = [10.0, 30.0, 20.0]
    assert metrics.selection_regret(outcomes, 1) == 0.0
    assert metrics.selection_regret(outcomes, 0) == 20.0
    assert metrics.top1_hit(outcomes, 1)
    assert not metrics.top1_hit(outcomes, 2)
    assert metrics.rank_correlation([1, 3, 2], outcomes) == pytest.approx(1.0)
    assert metrics.rank_correlation([3, 1, 2], outcomes) == pytest.approx(-1.0)
    assert math.isnan(metrics.rank_correlation([1, 1, 1], outcomes))


def test_bootstrap_ci_of_a_constant_is_that_constant():
    mean, low, high = metrics.bootstrap_ci([0.5] * 20)
    assert (mean, low, high) == (0.5, 0.5, 0.5)


def test_bootstrap_ci_covers_the_mean_with_the_normal_width():
    rng = np.random.default_rng(1)
    values = rng.normal(2.0, 1.0, size=400)
    mean, low, high = metrics.bootstrap_ci(values, n_resamples=4_000)
    assert low < mean < high
    # the standard error is 1 / sqrt(400) = 0.05, so the 95 % interval is about +-0.098
    assert high - low == pytest.approx(2 * 1.96 * values.std(ddof=1) / 20, rel=0.15)
    assert low < 2.0 < high


def test_bootstrap_ci_of_two_points_spans_them_and_drops_nans():
    mean, low, high = metrics.bootstrap_ci([0.0, 1.0, float("nan")])
    assert mean == 0.5
    assert low == 0.0 and high == 1.0


def test_bootstrap_band_has_the_pointwise_mean():
    curves = np.array([[0.0, 1.0], [2.0, 3.0]])
    mean, low, high = metrics.bootstrap_band(curves)
    assert mean.tolist() == [1.0, 2.0]
    assert np.all(low <= mean) and np.all(mean <= high)


def test_binned_means():
    assert metrics.binned(np.arange(6.0), 3).tolist() == [0.5, 2.5, 4.5]


def test_trapezoid_over_parallel_plants_sums_each_plants_form():
    # plant 0: episodes with returns 2 and 4 -> 3; plant 1: one unfinished episode of return 3 -> 3
    curve = np.array([1.0, 1.0, 1.0, 1.0, 4.0, 1.0])
    ends = np.array([False, False, True, False, True, False])
    assert metrics.auc_episode_trapezoid_streams(curve, ends, 2) == pytest.approx(6.0)
    assert metrics.auc_episode_trapezoid_streams(curve, ends, 1) == metrics.auc_episode_trapezoid(curve, ends)
    with pytest.raises(ValueError):
        metrics.auc_episode_trapezoid_streams(curve, ends, 4)

"""The reward of the fuel-transfer task (equation 4 of the paper) and its five components.

This module is the only implementation of the reward: the environments, the controller service and the
experiments all import it. All components come from the commanded valves u and the post-step levels x'
(negative levels are clipped to 0 when weighing); with m_i = x'_i A_i, M = sum m_i, eps = 1e-5 and lever
arms a = (3, 2, 1, 1, 2, 3):

============  ========================================================================  ===========
component     definition                                                                range
============  ========================================================================  ===========
centre        (sum_right m_i a_i - sum_left m_i a_i) / (M + eps) / 3 (0 when M = 0)     [-1, 1]
activity      mean_i clip(u_i, vmin_i, vmax_i)                                          [0, 1]
spread        sqrt(sum_i (a_i - centre)^2 m_i / (M + eps)) / s_max                      [0, ~1]
level         sum_i x'_i / sum_i H_i                                                    [0, 1]
deficit       clip((E_total dt - supplied) / (E_total dt), 0, 1)                        [0, 1]
============  ========================================================================  ===========

with s_max = sqrt((9 H_0 A_0 + 9 H_5 A_5) / (H_0 A_0 + H_5 A_5 + eps)) (all fuel in the two outer
tanks), and the reward

    r = (level + (1 - |centre|) + spread / 2 - activity / 4) * (1 - deficit).

The signed centre is what is logged and summed (positive = right-heavy); the reward uses |centre|.

:func:`reward_components` / :func:`compute_reward` work on numpy arrays, one plant (6,) or a batch
(N, 6). :func:`compute_reward_scalar` is the same arithmetic on plain floats for the single-plant
environment, whose step budget is a few microseconds; the tests check the two agree.
:class:`FedReward` is the same arithmetic again, operation for operation, on levels in the batched
step's internal layout (tanks first, feed order) with the parameter-only terms computed once: the MPC's
look-ahead (simulator/lookahead.py) evaluates the reward 640 times per planned state, and
:func:`compute_reward` on a transposed view cost it three times as much; its tests check the bits.
"""

from __future__ import annotations

import math

import numpy as np

from simulator.plant import FEED_ORDER, LEVER_ARMS, N_TANKS, BatchParams, PlantParams

EPS = 1e-5
COMPONENTS = ("centre", "activity", "spread", "level", "deficit")

_ARMS = np.array(LEVER_ARMS)
_SIGNED_ARMS = np.array([-a if i < N_TANKS // 2 else a for i, a in enumerate(LEVER_ARMS)])


def _tank_sum(a: np.ndarray) -> np.ndarray:
    """``a.sum(axis=-1)`` over a last axis of six tanks, as six column additions in the same order (the
    same bits: numpy adds a short axis sequentially), without numpy's slow reduction over a short axis."""
    total = a[..., 0] + a[..., 1]
    for i in range(2, a.shape[-1]):
        total = total + a[..., i]
    return total


def _spread_max(height: np.ndarray, area: np.ndarray) -> np.ndarray:
    outer = height[..., 0] * area[..., 0] + height[..., 5] * area[..., 5]
    outer_weighted = 9.0 * height[..., 0] * area[..., 0] + 9.0 * height[..., 5] * area[..., 5]
    return np.sqrt(outer_weighted / (outer + EPS))


def reward_components(
    levels_after: np.ndarray,
    valves: np.ndarray,
    supplied: np.ndarray | float,
    params: PlantParams | BatchParams,
) -> dict[str, np.ndarray]:
    """The five reward components for one plant or a batch.

    :param levels_after: post-step levels, shape (6,) or (N, 6)
    :param valves: commanded valves of the step, same shape
    :param supplied: fuel delivered to the engines over the step (m^3), scalar or (N,)
    :param params: the plant's (or plants') parameters
    :return: dict of arrays keyed centre, activity, spread, level, deficit (shape () or (N,))
    """
    x = np.maximum(np.asarray(levels_after, dtype=np.float64), 0.0)
    u = np.asarray(valves, dtype=np.float64)
    mass = x * params.area
    total_mass = _tank_sum(mass)
    denominator = total_mass + EPS
    moment = _tank_sum(mass * _SIGNED_ARMS)
    centre = np.where(total_mass > 0.0, moment / denominator / 3.0, 0.0)
    activity = _tank_sum(np.clip(u, params.vmin, params.vmax)) / N_TANKS  # the mean, bit for bit
    deviation = (_ARMS - centre[..., None]) ** 2
    spread = np.sqrt(_tank_sum(deviation * mass) / denominator) / _spread_max(
        params.height, params.area
    )
    level = _tank_sum(x) / _tank_sum(params.height)
    demand = params.engine_demand.sum(axis=-1) * params.dt
    deficit = np.clip((demand - np.asarray(supplied, dtype=np.float64)) / demand, 0.0, 1.0)
    return {
        "centre": centre,
        "activity": activity,
        "spread": spread,
        "level": level,
        "deficit": deficit,
    }


def total_reward(components: dict[str, np.ndarray]) -> np.ndarray:
    """Equation 4: (level + (1 - |centre|) + spread / 2 - activity / 4) * (1 - deficit)."""
    return (
        components["level"]
        + (1.0 - np.abs(components["centre"]))
        + components["spread"] / 2.0
        - components["activity"] / 4.0
    ) * (1.0 - components["deficit"])


def compute_reward(
    levels_after: np.ndarray,
    valves: np.ndarray,
    supplied: np.ndarray | float,
    params: PlantParams | BatchParams,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The reward and its components (see :func:`reward_components`)."""
    components = reward_components(levels_after, valves, supplied, params)
    return total_reward(components), components


def compute_reward_scalar(
    levels_after: tuple[float, ...] | list[float],
    valves: tuple[int, ...] | list[int],
    supplied: float,
    params: PlantParams,
) -> tuple[float, dict[str, float]]:
    """The reward and components of one plant with plain floats (same arithmetic as the numpy form)."""
    p = params.scalars
    x = [v if v > 0.0 else 0.0 for v in levels_after]
    mass = [x[i] * p.area[i] for i in range(N_TANKS)]
    total_mass = sum(mass)
    denominator = total_mass + EPS
    moment = (
        LEVER_ARMS[3] * mass[3] + LEVER_ARMS[4] * mass[4] + LEVER_ARMS[5] * mass[5]
        - LEVER_ARMS[0] * mass[0] - LEVER_ARMS[1] * mass[1] - LEVER_ARMS[2] * mass[2]
    )
    centre = moment / denominator / 3.0 if total_mass > 0.0 else 0.0
    activity = 0.0
    for i in range(N_TANKS):
        u = float(valves[i])
        lo, hi = p.vmin[i], p.vmax[i]
        activity += lo if u < lo else (hi if u > hi else u)
    activity /= N_TANKS
    deviation = 0.0
    for i in range(N_TANKS):
        d = LEVER_ARMS[i] - centre
        deviation += d * d * mass[i]
    h, a = p.height, p.area
    spread_max = math.sqrt((9.0 * h[0] * a[0] + 9.0 * h[5] * a[5]) / (h[0] * a[0] + h[5] * a[5] + EPS))
    spread = math.sqrt(deviation / denominator) / spread_max
    level = sum(x) / sum(h)
    demand = (p.engine_demand[0] + p.engine_demand[1]) * p.dt
    deficit = (demand - supplied) / demand
    deficit = 0.0 if deficit < 0.0 else (1.0 if deficit > 1.0 else deficit)
    reward = (level + (1.0 - abs(centre)) + spread / 2.0 - activity / 4.0) * (1.0 - deficit)
    return reward, {
        "centre": centre,
        "activity": activity,
        "spread": spread,
        "level": level,
        "deficit": deficit,
    }


#: the internal-layout row (feed order) of each tank, in tank order
_ROW = tuple(FEED_ORDER.index(tank) for tank in range(N_TANKS))
_SIGNED_ARMS_FED = _SIGNED_ARMS[list(FEED_ORDER)][:, None]
_ARMS_FED = _ARMS[list(FEED_ORDER)][:, None]


def _fed_sum(a: np.ndarray) -> np.ndarray:
    """The sum over tanks 0..5, in tank order, of a (6, N) internal-layout array: the additions (and the
    bits) of ``sum(axis=-1)`` over the same values in tank layout."""
    total = a[_ROW[0]] + a[_ROW[1]]
    for tank in range(2, N_TANKS):
        total += a[_ROW[tank]]
    return total


class FedReward:
    """:func:`compute_reward` for N plants whose post-step levels are in the batched step's internal
    layout (6, N), with the terms that depend on the parameters alone computed once."""

    def __init__(self, params: BatchParams) -> None:
        self.params = params
        self.spread_max = _spread_max(params.height, params.area)
        self.height_total = _tank_sum(params.height)
        self.demand = params.engine_demand.sum(axis=-1) * params.dt
        unit_area = bool(np.all(params.area == 1.0))
        self.area = None if unit_area else np.ascontiguousarray(params.area.T[list(FEED_ORDER)])

    def activity(self, valves: np.ndarray) -> np.ndarray:
        """The activity component (N,) of commanded ``valves`` (N, 6), tank order."""
        u = np.asarray(valves, dtype=np.float64)
        return _tank_sum(np.clip(u, self.params.vmin, self.params.vmax)) / N_TANKS

    def __call__(self, levels: np.ndarray, activity: np.ndarray, supplied: np.ndarray) -> np.ndarray:
        """The reward (N,) of post-step ``levels`` (6, N, internal layout), the valves' ``activity`` and
        the fuel ``supplied`` (N,)."""
        x = np.maximum(levels, 0.0)
        mass = x if self.area is None else x * self.area  # x * 1.0 == x
        total_mass = _fed_sum(mass)
        denominator = total_mass + EPS
        moment = _fed_sum(mass * _SIGNED_ARMS_FED)
        centre = np.where(total_mass > 0.0, moment / denominator / 3.0, 0.0)
        deviation = (_ARMS_FED - centre[None]) ** 2
        spread = np.sqrt(_fed_sum(deviation * mass) / denominator) / self.spread_max
        level = _fed_sum(x) / self.height_total
        deficit = np.clip((self.demand - supplied) / self.demand, 0.0, 1.0)
        return (level + (1.0 - np.abs(centre)) + spread / 2.0 - activity / 4.0) * (1.0 - deficit)

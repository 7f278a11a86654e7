"""The structure search: which components of the fault family are present, and their magnitudes.

Faults are few: from a start (the nominal plant, and the diagnosis when there is one) every absent
parameter is tried at every value of a coarse grid in one batch (and every pair of absent stuck valves at
a common opening: two stuck valves are needed for any flow while all others are closed); the best few are
refined jointly (a bounded Levenberg-Marquardt whose finite-difference Jacobian is one batched call, then
a batched line search that crosses the multi-step prediction's small discontinuities) and the first
whose chi-square drops by ``significance`` (in units of the noise's chi-square) is added. Repeated until
no addition is significant; present parameters whose removal is not significant are pruned. The start
with the lower penalised cost (chi-square plus ``significance`` per component) wins; a winner that does
not fit to the noise level gets one more round of restarts, from itself less each of its components and
from the nominal plant with each of its components barred.
"""

from __future__ import annotations

import numpy as np

from service.reuse.identification_family import (
    LOWER,
    N_PARAMETERS,
    NOMINAL_THETA,
    SCALE,
    UPPER,
    block,
    magnitude,
)
from service.reuse.identification_predictor import Predictor
from service.reuse.identification_settings import IdentificationSettings
from simulator.plant import N_TANKS

#: Values each absent parameter is tried at, per block (vmin, leak, pump).
_SEARCH_GRIDS = (
    np.array([0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0]),  # vmin
    np.array([0.0005, 0.001, 0.002, 0.004, 0.006, 0.008, 0.01, 0.02, 0.05, 0.1]),  # leak
    np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 0.9]),  # pump
)
#: Common openings tried for a pair of stuck valves.
_PAIR_GRID = np.array([0.05, 0.1, 0.25, 0.5, 0.75, 1.0])
#: Relative moves (of a parameter's distance from nominal) tried by the refinement's line search.
_POLISH_MOVES = np.array([-3e-2, -1e-2, -3e-3, -1e-3, -3e-4, -1e-4, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2])
_POLISH_ROUNDS = 4
#: Finite-difference step of the refinement's Jacobian, relative to each parameter's scale.
_FD_STEP = 1e-4
#: A refinement near the noise level stops when an iteration lowers the chi-square by less than this.
_REFINE_TOLERANCE = 1e-2


def _search_grid(p: int) -> np.ndarray:
    """The coarse grid a parameter is tried at when the search considers adding it."""
    return _SEARCH_GRIDS[block(p)]



def _levenberg_marquardt(
    pred: Predictor, theta: np.ndarray, idx: np.ndarray, iterations: int
) -> tuple[np.ndarray, float]:
    """Bounded LM on ``theta[idx]``; the Jacobian (forward differences) and the trial steps of several
    dampings are each one batched evaluation."""
    scale = SCALE[idx]
    lam = 1e-3
    base = pred.vector(theta[None])[0]
    cost = float(base @ base)
    for _ in range(iterations):
        h = _FD_STEP * scale
        step_dir = np.where(theta[idx] + h > UPPER[idx], -h, h)
        probes = np.repeat(theta[None], len(idx), axis=0)
        probes[np.arange(len(idx)), idx] += step_dir
        jac = ((pred.vector(probes) - base) / step_dir[:, None]).T  # (R, A)
        g = jac.T @ base
        hess = jac.T @ jac
        diag = np.diag(hess).copy()
        diag[diag <= 0] = 1.0
        lams = np.concatenate([[0.0], lam * np.array([0.01, 1.0, 100.0, 1e4])])
        trials = np.repeat(theta[None], len(lams), axis=0)
        for r, lm in enumerate(lams):
            try:
                delta = np.linalg.lstsq(hess + lm * np.diag(diag), -g, rcond=None)[0]
            except np.linalg.LinAlgError:
                delta = np.zeros(len(idx))
            trials[r, idx] = np.clip(theta[idx] + delta, LOWER[idx], UPPER[idx])
        vectors = pred.vector(trials)
        costs = (vectors**2).sum(axis=1)
        best = int(np.argmin(costs))
        if costs[best] < cost:
            improvement = cost - costs[best]
            theta, base, cost = trials[best], vectors[best], float(costs[best])
            lam = max(lams[best] / 10.0, 1e-9)
            # converged, or (near the noise level) no longer moving the chi-square measurably
            noisy_fit = cost > 0.1 * pred.observations
            if improvement <= 1e-12 * cost or cost < 1e-20 or (noisy_fit and improvement < _REFINE_TOLERANCE):
                break
        else:
            lam = lams[-1] * 10.0
            if lam > 1e8:
                break
    return theta, cost


def refine(
    pred: Predictor, theta: np.ndarray, active: list[int], iterations: int
) -> tuple[np.ndarray, float]:
    """Refine the active parameters jointly; returns (theta, chi2).

    Levenberg-Marquardt, then a batched line search of small relative moves of each parameter, which
    crosses the small discontinuities of the multi-step prediction (a tank that empties one step
    earlier, a tie between sources) where LM stalls; LM again after every accepted move.
    """
    theta = theta.copy()
    if not active:
        return theta, float(pred.chi2(theta[None])[0])
    idx = np.array(active)
    theta, cost = _levenberg_marquardt(pred, theta, idx, iterations)
    for _ in range(_POLISH_ROUNDS):
        if cost < 1e-20:
            break
        trials = []
        for p in idx:
            span = max(abs(theta[p] - NOMINAL_THETA[p]), 0.01 * SCALE[p])
            for f in _POLISH_MOVES:
                trial = theta.copy()
                trial[p] = np.clip(theta[p] + f * span, LOWER[p], UPPER[p])
                trials.append(trial)
        costs = pred.chi2(np.array(trials))
        best = int(np.argmin(costs))
        if costs[best] >= cost - max(_REFINE_TOLERANCE, 1e-9 * cost):
            break
        theta, cost = _levenberg_marquardt(pred, trials[best], idx, iterations)
    return theta, cost


def _candidates(
    theta: np.ndarray, active: list[int], free: np.ndarray
) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """Every absent free parameter at every search-grid value, and every pair of absent free stuck valves
    at a common opening (two stuck valves are needed for any flow while all others are closed)."""
    rows, labels = [], []
    for p in range(N_PARAMETERS):
        if p in active or not free[p]:
            continue
        for v in _search_grid(p):
            trial = theta.copy()
            trial[p] = v
            rows.append(trial)
            labels.append((p,))
    free_valves = [p for p in range(N_TANKS) if p not in active and free[p]]
    for i, p in enumerate(free_valves):
        for q in free_valves[i + 1 :]:
            for v in _PAIR_GRID:
                trial = theta.copy()
                trial[[p, q]] = v
                rows.append(trial)
                labels.append((p, q))
    return np.array(rows), labels


def greedy(
    pred: Predictor,
    screen: Predictor,
    start: np.ndarray,
    settings: IdentificationSettings,
    barred: tuple[int, ...] = (),
) -> tuple[np.ndarray, float]:
    """Forward selection with joint refinement, then pruning; returns (theta, chi2).

    Candidates are screened on ``screen`` (fewer windows); the best few are refined on ``pred`` and
    the first whose refined chi2 drops by ``significance`` is kept. Parameters in ``barred`` are
    treated as outside the family (never added, dropped from the start).
    """
    tau = settings.significance
    free = settings.free.copy()
    free[list(barred)] = False
    theta = np.where(free, start, NOMINAL_THETA)  # a start's components outside the family are dropped
    active = [p for p in range(N_PARAMETERS) if theta[p] != NOMINAL_THETA[p]]
    quick = max(1, settings.refine_iterations // 3)
    theta, cost = refine(pred, theta, active, quick)
    while len(active) < settings.max_parameters:
        candidates, labels = _candidates(theta, active, free)
        if not len(candidates):
            break
        order = np.argsort(screen.chi2(candidates))
        tried: set[tuple[int, ...]] = set()
        accepted = False
        for r in order:
            if labels[r] in tried:
                continue
            tried.add(labels[r])
            if len(tried) > settings.tries:
                break
            trial_active = active + [p for p in labels[r] if p not in active]
            new_theta, new_cost = refine(pred, candidates[r], trial_active, quick)
            if cost - new_cost >= tau:
                theta, cost, active = new_theta, new_cost, trial_active
                accepted = True
                break
        if not accepted:
            break
    # prune: a parameter whose removal costs less than tau goes back to nominal
    changed = True
    while changed and active:
        changed = False
        trials = np.repeat(theta[None], len(active), axis=0)
        for r, p in enumerate(active):
            trials[r, p] = NOMINAL_THETA[p]
        costs = pred.chi2(trials)
        r = int(np.argmin(costs))
        if costs[r] - cost < tau:
            active.pop(r)
            theta, cost = refine(pred, trials[r], active, quick)
            changed = True
    absent = [p for p in range(N_PARAMETERS) if p not in active]
    theta[absent] = NOMINAL_THETA[absent]
    return refine(pred, theta, active, settings.refine_iterations)


def _score(theta: np.ndarray, cost: float, settings: IdentificationSettings) -> float:
    """Chi-square plus ``significance`` per present component (what the starts compete on)."""
    present = sum(magnitude(p, theta[p]) != NOMINAL_THETA[p] for p in range(N_PARAMETERS))
    return cost + settings.significance * present


def search(
    pred: Predictor, screen: Predictor, starts: list[np.ndarray], settings: IdentificationSettings
) -> tuple[np.ndarray, float]:
    """:func:`greedy` from each start; the result with the lowest chi-square plus ``significance`` per
    present component (the first on a tie): (theta, chi2).

    When the winner does not fit to the noise level (chi-square above ``(1 + explain_margin)^2`` times
    the observations: the data would be unexplained), the greedy search restarts, for each of the
    winner's components in turn: from the winner less that component (round 4) and, when no such
    restart fits to the noise level either, from the nominal plant with that component barred (the
    search may not add it; round 5). The best penalised result is kept. Both are ways out of the
    search's local minima where an early, wrong component blocks the right fit (the forward search never
    removes what it added while it still helps, and pruning only removes what no longer helps):

    - less the component (issue 12, round 4): pump[1,4]@0.2937+pump[2]@0.2402+valve_stuck[5]@0.1168
      kept a valve_stuck[0] at 0.0003 at noise 0; from the winner less it the search finds the exact
      fault (barring it there lost that case).
    - barred from nominal (round 5): the first pick can be a wrong tank that a near-equivalent structure
      then compensates, which no start that keeps the rest of the winner undoes.
      leak[3,5]@0.00672+pump[3,5]@0.1609+valve_stuck[3]@0.2971 fitted leak[4] first (pumps 3 and 4
      swapped their shares of the demand to match: tank 3's and 4's drains are then the same until a
      tank empties); barred from leak[4] the search finds the fault. Likewise
      pump[1,2]@0.4267+pump[3,5]@0.4912+valve_stuck[0,5]@0.2782 with a valve_stuck[1] at 0.66 for the
      outer tank 0's valve.

    Fits at the noise level (nearly every fault of the family) pay nothing for it; an unexplained fit
    pays one greedy search per component, and one more per component when those do not fit either.
    """
    best_theta, best_score, best_cost = NOMINAL_THETA.copy(), np.inf, np.inf
    for start in starts:
        theta, cost = greedy(pred, screen, start, settings)
        score = _score(theta, cost, settings)
        if score < best_score:
            best_theta, best_score, best_cost = theta, score, cost
    fits = (1.0 + settings.explain_margin) ** 2 * pred.observations
    winner = best_theta.copy()
    components = np.flatnonzero(winner != NOMINAL_THETA)
    # first from the winner less each component, then (if still not at the noise level) from the nominal
    # plant with each component barred; within each round the best penalised result over all restarts
    # (stopping at the first restart that fits kept a near-fit of the round-4 case, RMS 1.3e-6 m)
    for barred_round in (False, True):
        if best_cost <= fits:
            break
        for p in components:
            if barred_round:
                start, barred = NOMINAL_THETA.copy(), (int(p),)
            else:
                start, barred = winner.copy(), ()
                start[p] = NOMINAL_THETA[p]
            theta, cost = greedy(pred, screen, start, settings, barred=barred)
            score = _score(theta, cost, settings)
            if score < best_score:
                best_theta, best_score, best_cost = theta, score, cost
    return best_theta, best_cost

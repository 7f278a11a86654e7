"""Excitation and the posterior: which parameters the buffer did not excite, and samples of the rest.

**Excitation.** Each parameter is scanned over a uniform grid of its range with the others at the
estimate; a parameter for which the nominal value and most of its range fit the data as well as the
estimate (a pump that never had to supply, a valve never closed while another was open, a leak in an
empty tank) is reported *unidentified*: nominal in the point estimate, uniform over its range in the
posterior. A parameter whose nominal value does not fit is identified even when its magnitude is poorly
determined (its posterior is then wide). These scans run on the screening windows (every
``screen_stride`` steps, as before round 2); on all windows the bench gave the same structure on the same
faults (issue 12: the 0.957 -> 0.867 drop blamed on them was two different samples).

**Posterior.** For each identified parameter, a 1-D conditional likelihood ``exp(-chi2 / 2)`` on a grid
around the estimate (and the coarse grid) with the others fixed, on all windows, under a spike-and-slab
prior (the nominal value, where the prediction jumps, against a uniform slab over the range, with prior
odds slab : spike = exp(-significance / 2), the search's own charge for a component: with even odds the
posterior put small spurious leaks and weak pumps into most samples, which the point estimate had rightly
left out, and the sampled twin's returns drifted by several per cent); samples are drawn from these
independently (correlations between parameters are ignored: an approximation), and the draws of a
non-nominal parameter are spread ``posterior_inflation`` times further from the estimate (the
conditional scans are too narrow: their 90 % intervals held 61 % of the true magnitudes at 2 mm).
"""

from __future__ import annotations

import numpy as np

from service.reuse.identification_family import LOWER, N_PARAMETERS, NOMINAL_THETA, SCALE, UPPER
from service.reuse.identification_predictor import Predictor
from service.reuse.identification_settings import IdentificationSettings

#: Points of the uniform scan grid over each parameter's range (the excitation test).
_SCAN_POINTS = 11


def _scan_grid(p: int) -> np.ndarray:
    """The uniform grid over parameter ``p``'s admissible range."""
    return np.linspace(LOWER[p], UPPER[p], _SCAN_POINTS)



def scan(
    pred: Predictor, theta: np.ndarray, free: np.ndarray | None = None
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, float]:
    """Per parameter: scan values and chi2 (others at the estimate); the curvature sigma (18,) and the
    estimate's own chi2. A parameter outside ``free`` (a restricted family) is scanned at its estimate
    only."""
    # curvature from one-sided finite differences
    h = 1e-6 * SCALE
    step_dir = np.where(theta + h > UPPER, -h, h)
    probes = np.repeat(theta[None], N_PARAMETERS, axis=0)
    probes[np.arange(N_PARAMETERS), np.arange(N_PARAMETERS)] += step_dir
    base = pred.vector(theta[None])[0]
    jac = (pred.vector(probes) - base) / step_dir[:, None]
    info = (jac**2).sum(axis=1)
    sigma = np.where(info > 0, 1.0 / np.sqrt(np.maximum(info, 1e-300)), UPPER - LOWER)
    sigma = np.minimum(sigma, UPPER - LOWER)
    values: list[np.ndarray] = []
    for p in range(N_PARAMETERS):
        if free is not None and not free[p]:
            values.append(np.array([theta[p]]))
            continue
        local = theta[p] + sigma[p] * np.array([-3, -2, -1, -0.5, 0.5, 1, 2, 3])
        grid = np.concatenate([_scan_grid(p), local, [theta[p], NOMINAL_THETA[p]]])
        values.append(np.unique(np.clip(grid, LOWER[p], UPPER[p])))
    sizes = [len(v) for v in values]
    trials = np.repeat(theta[None], sum(sizes), axis=0)
    offset = 0
    for p, v in enumerate(values):
        trials[offset : offset + len(v), p] = v
        offset += len(v)
    costs = pred.chi2(np.vstack([trials, theta[None]]))
    split = np.split(costs[:-1], np.cumsum(sizes)[:-1])
    return values, [np.asarray(s) for s in split], sigma, float(costs[-1])


def _conditional(
    values: np.ndarray, costs: np.ndarray, cost: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The density exp(-(chi2 - min) / 2) on sorted ``values``, with chi2 interpolated linearly on 16
    sub-cells of each cell: (points, cell masses, rates). Within a sub-cell the density is
    exp(-rate (x - left end)), integrated exactly: the trapezoid rule gave a sub-cell next to a sharp
    peak (noise 0: chi2 from 9 to 1e10 over 0.006) half its width times the peak's edge, more than the
    peak itself, and the posterior of a noise-free pump spread over +-12 %."""
    cells_of = zip(values[:-1], values[1:], strict=True)
    fine = np.unique(np.concatenate([np.linspace(a, b, 17) for a, b in cells_of]))
    chi2 = np.interp(fine, values, costs)
    shifted = np.maximum(chi2 - min(cost, chi2.min()), 0.0)
    dens = np.exp(-0.5 * shifted)
    widths = np.diff(fine)
    drop = 0.5 * np.diff(shifted)  # exponent's change over each sub-cell
    flat = np.abs(drop) < 1e-9
    safe = np.where(flat, 1.0, drop)
    # the integral of exp(-c0/2 - drop t / w) over t in [0, w]: w (d0 - d1) / drop
    cells = np.where(flat, 0.5 * (dens[:-1] + dens[1:]) * widths, widths * (dens[:-1] - dens[1:]) / safe)
    rates = np.where(widths > 0, drop / np.where(widths > 0, widths, 1.0), 0.0)
    return fine, np.maximum(cells, 0.0), rates


def _sample_conditional(
    values: np.ndarray, cells: np.ndarray, n: int, rng: np.random.Generator, rates: np.ndarray | None = None
) -> np.ndarray:
    """``n`` draws: a cell by its mass, then a point in it by the density exp(-rate (x - left end))
    (uniform where ``rates`` is None or a rate is ~0)."""
    if len(values) < 2 or cells.sum() <= 0:
        return np.full(n, values[int(np.argmin(np.abs(values - values.mean())))] if len(values) else 0.0)
    cell = rng.choice(len(cells), size=n, p=cells / cells.sum())
    width = values[cell + 1] - values[cell]
    u = rng.random(n)
    if rates is None:
        return values[cell] + u * width
    exponent = np.abs(rates[cell]) * width
    tiny = exponent < 1e-9
    # inverse CDF of exp(-|r| t) on [0, w], measured from the cell's denser end
    rate = np.where(tiny, 1.0, np.abs(rates[cell]))
    t = np.where(tiny, u * width, -np.log1p(u * np.expm1(-exponent)) / rate)
    t = np.clip(t, 0.0, width)
    return np.where(rates[cell] >= 0, values[cell] + t, values[cell + 1] - t)


def _cell_moments(values: np.ndarray, cells: np.ndarray) -> tuple[float, float]:
    """Mean and standard deviation of the piecewise density with masses ``cells`` on ``values``."""
    total = cells.sum()
    if total <= 0:
        return float(values.mean()), 0.0
    mids = 0.5 * (values[:-1] + values[1:])
    widths = np.diff(values)
    mean = float((cells * mids).sum() / total)
    second = float((cells * (mids**2 + widths**2 / 12.0)).sum() / total)
    return mean, float(np.sqrt(max(second - mean**2, 0.0)))


def parameter_posterior(
    values: np.ndarray, costs: np.ndarray, cost: float, p: int, n: int, rng: np.random.Generator,
    penalty: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Samples (n,) and 1-sigma of one parameter's conditional posterior under a spike-and-slab prior:
    the nominal value (the prediction jumps there: a valve at 0 leaves the conduit) against a uniform
    slab over the range, with prior odds slab : spike = exp(-penalty / 2) (``penalty``: the chi-square
    the search charges for a component, so that the posterior agrees with the point estimate on which
    components are present). The spike weighs exp(-chi2_nominal / 2); the slab the likelihood's
    integral over the non-nominal scan values divided by the range."""
    nominal = NOMINAL_THETA[p]
    off = values != nominal
    floor = min(cost, costs.min())
    spike = float(np.exp(-0.5 * max(costs[~off][0] - floor, 0.0))) if (~off).any() else 0.0
    if off.sum() >= 2:
        v, cells, rates = _conditional(values[off], costs[off], floor)
    else:
        v, cells, rates = values[off], np.zeros(0), np.zeros(0)
    slab = float(cells.sum()) / (UPPER[p] - LOWER[p]) * float(np.exp(-0.5 * penalty))
    if spike + slab <= 0:
        return np.full(n, nominal), 0.0
    share = spike / (spike + slab)
    draws = _sample_conditional(v, cells, n, rng, rates) if slab > 0 else np.full(n, nominal)
    draws = np.where(rng.random(n) < share, nominal, draws)
    mean_slab, std_slab = _cell_moments(v, cells) if slab > 0 else (nominal, 0.0)
    mean = share * nominal + (1 - share) * mean_slab
    second = share * nominal**2 + (1 - share) * (std_slab**2 + mean_slab**2)
    return draws, float(np.sqrt(max(second - mean**2, 0.0)))


def unidentified_mask(screen: Predictor, theta: np.ndarray, settings: IdentificationSettings) -> np.ndarray:
    """Mask (18,) of the parameters unidentified at ``theta``: on ``screen``'s scans (the others at the
    estimate), the nominal value fits within ``significance`` and so does at least
    ``unidentified_share`` of the parameter's uniform scan grid. Parameters outside the family's
    kinds are held nominal, not estimated, so never unidentified."""
    free = settings.free
    values, costs, _, scan_cost = scan(screen, theta, free)
    tau = settings.significance
    mask = np.zeros(N_PARAMETERS, dtype=bool)
    for p in range(N_PARAMETERS):
        if not free[p]:
            continue
        on_grid = np.isin(values[p], _scan_grid(p))
        consistent = (costs[p][on_grid] - scan_cost) < tau
        nominal_fits = costs[p][values[p] == NOMINAL_THETA[p]][0] - scan_cost < tau
        # the data may fix a component's presence (nominal does not fit) but hardly its magnitude (a
        # stuck valve of the fullest tank drains at the sinks' rate): identified, with a wide posterior
        mask[p] = bool(nominal_fits) and consistent.mean() >= settings.unidentified_share
    return mask


def posterior_samples(
    pred: Predictor,
    theta: np.ndarray,
    unidentified: np.ndarray,
    settings: IdentificationSettings,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Posterior samples (S, 18) and 1-sigma uncertainties (18,) at the estimate ``theta``: unidentified
    parameters uniform over their range, the others from their conditional scans on ``pred`` (all
    windows), the non-nominal ones inflated by ``posterior_inflation``; parameters outside the family's
    kinds nominal in every sample, with uncertainty 0."""
    free = settings.free
    values, costs, _, scan_cost = scan(pred, theta, free)
    n_samples = settings.posterior_samples
    samples = np.empty((n_samples, N_PARAMETERS))
    uncertainty = np.empty(N_PARAMETERS)
    for p in range(N_PARAMETERS):
        if not free[p]:
            samples[:, p] = NOMINAL_THETA[p]
            uncertainty[p] = 0.0
            continue
        if unidentified[p]:
            samples[:, p] = rng.uniform(LOWER[p], UPPER[p], n_samples)
            uncertainty[p] = (UPPER[p] - LOWER[p]) / np.sqrt(12.0)
            continue
        samples[:, p], uncertainty[p] = parameter_posterior(
            values[p], costs[p], scan_cost, p, n_samples, rng, settings.significance
        )
        if theta[p] != NOMINAL_THETA[p] and settings.posterior_inflation != 1.0:
            # the conditional scan holds the others fixed and ignores the start-noise bias, so it is too
            # narrow: bench_identify's 90 % intervals held 61 % of the true faulty magnitudes at 2 mm
            off = samples[:, p] != NOMINAL_THETA[p]
            spread = settings.posterior_inflation * (samples[off, p] - theta[p])
            samples[off, p] = np.clip(theta[p] + spread, LOWER[p], UPPER[p])
            uncertainty[p] *= settings.posterior_inflation
    return samples, uncertainty

"""Fault identification: the fault family's 18 parameters measured from a transition buffer.

The family (spec/plant.md) has, per tank i, the valve's minimum opening ``vmin_i`` in [0, 1], the leak
rate ``leak_i`` in [0, 0.1] m^3/s and the pump's remaining capacity ``pump_i`` in [0, 1] (a fraction of
the nominal capacity). :func:`identify` estimates them from a :class:`~service.reuse.buffer.TransitionBuffer`
(measured levels, commanded valves, measured next levels, fuel supplied) and an optional diagnosis, and
returns an :class:`Identification`.

The dynamics are piecewise (min/max in the pumps, a valve joins the conduit only when its opening is
above zero), so a plain descent from the nominal point gets stuck. The stages, each in its module:

1. :mod:`~service.reuse.identification_family`: the parameter vector, its bounds and its conversions to
   plants and faults.
2. :mod:`~service.reuse.identification_predictor`: the buffer's windows and the batched multi-step
   predictor whose whitened chi-square every later stage minimises or compares.
3. :mod:`~service.reuse.identification_search`: the greedy structure search with joint refinement,
   from the nominal plant and from the diagnosis.
4. :mod:`~service.reuse.identification_posterior`: which parameters the buffer did not excite
   (unidentified: nominal in the point estimate, uniform in the posterior) and posterior samples of
   the others.
5. :mod:`~service.reuse.identification_verdict`: the noise floor from replays of the fitted plant, the
   out-of-family alternatives and the explained verdict.

This module is the public entry point: it runs the stages in order and re-exports the names the
controller, the commands, the benchmarks and the tests import from it (``identify``,
``IdentificationSettings``, ``Identification``, the parameter layout and its conversions, ``measured``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.reuse.buffer import TransitionBuffer
from service.reuse.identification_family import (
    KIND_OF_BLOCK,
    LOWER,
    N_PARAMETERS,
    NOMINAL_THETA,
    PARAMETER_NAMES,
    SCALE,
    UPPER,
    fault_to_theta,
    structure,
    theta_to_fault,
    theta_to_params,
)
from service.reuse.identification_posterior import posterior_samples, unidentified_mask
from service.reuse.identification_predictor import Predictor, make_windows, measured, segments
from service.reuse.identification_search import refine, search
from service.reuse.identification_settings import IdentificationSettings
from service.reuse.identification_verdict import ALTERNATIVES, verdict
from simulator.faults import Fault, parse_fault
from simulator.plant import PlantParams

__all__ = [
    "ALTERNATIVES",
    "KIND_OF_BLOCK",
    "LOWER",
    "N_PARAMETERS",
    "NOMINAL_THETA",
    "PARAMETER_NAMES",
    "SCALE",
    "UPPER",
    "Identification",
    "IdentificationSettings",
    "fault_to_theta",
    "identify",
    "measured",
    "segments",
    "structure",
    "theta_to_fault",
    "theta_to_params",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Identification:
    """The outcome of :func:`identify`.

    ``fault`` is the point estimate (unidentified parameters nominal), ``estimate`` and ``uncertainty``
    (1-sigma) give all 18 parameters by :data:`PARAMETER_NAMES`, ``unidentified`` the parameters the
    buffer did not excite, ``residuals`` the RMS multi-step level-prediction error (m) of the
    identified, nominal and diagnosed plants and the noise floor, ``explained`` whether the family
    explains the data, ``diagnosis_agrees`` whether the diagnosis has the identified structure (None
    without one), ``samples`` (S, 18) posterior samples, ``out_of_family`` per alternative kind
    (``valve_max``, ``sensor_offset``; empty at zero noise) the tank and value that fit best, the
    chi-square drop on the data and on the noise-floor replays, and whether it flags the data (a
    flagged alternative makes ``explained`` False).
    """

    fault: Fault
    estimate: dict[str, float]
    uncertainty: dict[str, float]
    unidentified: tuple[str, ...]
    residuals: dict[str, float | None]
    explained: bool
    diagnosis_agrees: bool | None
    samples: np.ndarray = field(repr=False)
    diagnosis: Fault | None = None
    sensor_noise: float = 0.0
    noise_estimate: float | None = None
    transitions: int = 0
    wall_s: float = 0.0
    out_of_family: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: the fault kinds the family was restricted to (``IdentificationSettings.kinds``); not in
    #: :meth:`to_dict` (the stored record is unchanged)
    kinds: tuple[str, ...] = KIND_OF_BLOCK

    @property
    def params(self) -> PlantParams:
        """The point estimate's plant parameters."""
        return theta_to_params(np.array([self.estimate[name] for name in PARAMETER_NAMES]))

    def posterior_params(self, n: int, seed: int = 0) -> list[PlantParams]:
        """``n`` plants drawn from the posterior samples (without replacement while ``n`` <= S)."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        rng = np.random.default_rng(seed)
        rows = rng.choice(len(self.samples), size=n, replace=n > len(self.samples))
        return [theta_to_params(self.samples[r]) for r in rows]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record without the samples; ``parse_fault(d["fault"])`` gives :attr:`fault` back."""
        return {
            "fault": {"components": [c.to_dict() for c in self.fault.components]},
            "fault_key": self.fault.key,
            "estimate": dict(self.estimate),
            "uncertainty": dict(self.uncertainty),
            "unidentified": list(self.unidentified),
            "residuals": dict(self.residuals),
            "explained": self.explained,
            "diagnosis": None if self.diagnosis is None else {
                "components": [c.to_dict() for c in self.diagnosis.components]
            },
            "diagnosis_agrees": self.diagnosis_agrees,
            "sensor_noise": self.sensor_noise,
            "noise_estimate": self.noise_estimate,
            "transitions": self.transitions,
            "wall_s": self.wall_s,
            "out_of_family": {kind: dict(a) for kind, a in self.out_of_family.items()},
        }


def _diagnosis_agrees(
    diagnosis: Fault, theta: np.ndarray, sigma: np.ndarray, excited: np.ndarray
) -> bool:
    """The diagnosis has the identified structure among excited parameters, and each of its excited
    magnitudes lies within 3 sigma or 20 % of the estimate."""
    diag = fault_to_theta(diagnosis)
    if structure(diag, excited) != structure(theta, excited):
        return False
    for p in np.flatnonzero(excited):
        if diag[p] == NOMINAL_THETA[p] and theta[p] == NOMINAL_THETA[p]:
            continue
        tolerance = max(3.0 * sigma[p], 0.2 * abs(theta[p] - NOMINAL_THETA[p]), 1e-12)
        if abs(diag[p] - theta[p]) > tolerance:
            return False
    return True



def identify(
    buffer: TransitionBuffer,
    diagnosis: Fault | None = None,
    settings: IdentificationSettings | None = None,
    *,
    seed: int = 0,
) -> Identification:
    """Identify the fault family's parameters from ``buffer`` (see the module docstring).

    :param buffer: transitions of the plant under some behaviour (levels as measured)
    :param diagnosis: the fault the diagnosis names, if any (a start of the search and what
        ``diagnosis_agrees`` judges); anything :func:`~simulator.faults.parse_fault` takes
    :param settings: noise level and search knobs (defaults: noise-free sensors)
    :param seed: seeds the noise-floor replay and the posterior samples
    :return: the :class:`Identification`
    :raises ValueError: for an empty buffer
    """
    began = time.perf_counter()
    settings = settings or IdentificationSettings()
    if len(buffer) == 0:
        raise ValueError("cannot identify from an empty buffer")
    if diagnosis is not None:
        diagnosis = parse_fault(diagnosis)
    sigma_noise = settings.sensor_noise
    windows = make_windows(buffer, settings.window, settings.stride, sigma_noise)
    pred = Predictor(windows, sigma_noise, settings.residual_floor)
    screen = Predictor(
        make_windows(buffer, settings.window, max(settings.screen_stride, settings.stride), sigma_noise),
        sigma_noise,
        settings.residual_floor,
    )

    starts = [NOMINAL_THETA.copy()]
    if diagnosis is not None and not diagnosis.is_nominal:
        # its components of kinds outside settings.kinds are dropped by the search
        starts.append(fault_to_theta(diagnosis))
    theta, cost = search(pred, screen, starts, settings)

    # which parameters are unidentified is decided on the screening windows, the posterior's scans use all
    # windows at the final estimate (issue 12; the structure is the same either way on bench_identify's
    # 30 and 46 faults at 2 mm: on leaks-3, removing a spurious valve_stuck[3] at 0.016 costs 162 chi2 on
    # all windows and 261 on the screening ones)
    unidentified = unidentified_mask(screen, theta, settings)
    if np.any(unidentified & (theta != NOMINAL_THETA)):
        theta = theta.copy()
        theta[unidentified] = NOMINAL_THETA[unidentified]
        active = [p for p in range(N_PARAMETERS) if theta[p] != NOMINAL_THETA[p]]
        theta, cost = refine(pred, theta, active, settings.refine_iterations)
    excited = ~unidentified
    samples, uncertainty = posterior_samples(pred, theta, unidentified, settings, np.random.default_rng(seed))

    rms_identified = pred.level_rms(theta)
    rms_nominal = pred.level_rms(NOMINAL_THETA)
    rms_diagnosis = None if diagnosis is None else pred.level_rms(fault_to_theta(diagnosis))
    judged = verdict(buffer, pred, theta, rms_identified, settings, seed)
    agrees = None if diagnosis is None else _diagnosis_agrees(diagnosis, theta, uncertainty, excited)
    wall = time.perf_counter() - began
    logger.debug(
        "identified %s in %.3f s (%d candidate evaluations); rms %.3g m, floor %.3g m",
        theta_to_fault(theta).key, wall, pred.evaluations, rms_identified, judged.noise_floor,
    )
    return Identification(
        fault=theta_to_fault(theta),
        estimate={name: float(theta[p]) for p, name in enumerate(PARAMETER_NAMES)},
        uncertainty={name: float(uncertainty[p]) for p, name in enumerate(PARAMETER_NAMES)},
        unidentified=tuple(name for p, name in enumerate(PARAMETER_NAMES) if unidentified[p]),
        residuals={
            "identified": rms_identified,
            "nominal": rms_nominal,
            "diagnosis": rms_diagnosis,
            "noise_floor": judged.noise_floor,
        },
        explained=judged.explained,
        diagnosis_agrees=agrees,
        samples=samples,
        diagnosis=diagnosis,
        sensor_noise=sigma_noise,
        noise_estimate=judged.noise_estimate,
        transitions=len(buffer),
        wall_s=wall,
        out_of_family=judged.out_of_family,
        kinds=settings.kinds,
    )

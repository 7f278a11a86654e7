"""The knobs of fault identification (:func:`service.reuse.identification.identify`).

One frozen dataclass, validated on construction, so that a controller, a command or a benchmark that
builds settings from user input fails at once on values the search cannot work with, not deep inside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.reuse.identification_family import KIND_OF_BLOCK, parameters_of_kinds


@dataclass(frozen=True)
class IdentificationSettings:
    """Knobs of :func:`identify`.

    :param sensor_noise: standard deviation of the level sensors (m)
    :param posterior_samples: rows of :attr:`Identification.samples`
    :param window: steps simulated ahead from each measured state
    :param stride: steps between window starts
    :param significance: chi-square drop that adds (or keeps) a parameter
    :param max_parameters: most non-nominal parameters the search adds
    :param unidentified_share: a parameter whose range fits the data over at least this share of its
        scan grid is unidentified
    :param explain_margin: relative excess of the RMS residual over the noise floor still explained
    :param explain_atol: absolute excess (m) still explained (covers rounding at zero noise)
    :param floor_replays: seeded noisy replays of the fitted plant averaged into the noise floor
    :param residual_floor: smallest residual scale (m) of the chi-square (keeps zero noise finite)
    :param refine_iterations: Levenberg-Marquardt iterations of the final refinement (a third of them
        for the refinements inside the search)
    :param screen_stride: steps between window starts when screening candidates (fewer windows)
    :param tries: best screened candidates refined per search round before the search stops
    :param alternative_factor: with sensor noise, an out-of-family alternative flags the data when its
        chi-square drop exceeds this multiple of the largest drop it gives on the noise-floor replays of
        the fitted plant, plus ``significance``
    :param posterior_inflation: the posterior draws of a non-nominal parameter are spread this much
        further from the estimate (calibration of the conditional scans, see bench_identify)
    :param kinds: the fault kinds the family is restricted to (any non-empty subset of ``valve_stuck``,
        ``leak``, ``pump``; all three by default). Parameters of the other kinds stay nominal: the search
        never adds them (a diagnosis's components of those kinds are dropped from its start), they are
        neither unidentified nor sampled, and their uncertainty is 0. For experiments that identify with
        a family lacking the true fault's kind (a model mismatch the verdict should see)
    """

    sensor_noise: float = 0.0
    posterior_samples: int = 64
    window: int = 20
    stride: int = 10
    significance: float = 36.0
    max_parameters: int = 8
    unidentified_share: float = 0.5
    explain_margin: float = 0.10
    explain_atol: float = 1e-6
    residual_floor: float = 1e-6
    floor_replays: int = 4
    refine_iterations: int = 25
    screen_stride: int = 20
    tries: int = 3
    alternative_factor: float = 2.5
    posterior_inflation: float = 2.0
    kinds: tuple[str, ...] = KIND_OF_BLOCK

    def __post_init__(self) -> None:
        if isinstance(self.kinds, str):
            raise ValueError(f"kinds must be a sequence of fault kinds (of {', '.join(KIND_OF_BLOCK)}), "
                             f"not the string {self.kinds!r}")
        kinds = tuple(self.kinds)
        unknown = [k for k in kinds if k not in KIND_OF_BLOCK]
        if unknown or not kinds:
            raise ValueError(
                f"kinds must be a non-empty subset of {', '.join(KIND_OF_BLOCK)}; got {list(kinds)}"
            )
        object.__setattr__(self, "kinds", tuple(k for k in KIND_OF_BLOCK if k in kinds))
        if self.sensor_noise < 0 or not np.isfinite(self.sensor_noise):
            raise ValueError(f"sensor_noise must be a finite number >= 0, got {self.sensor_noise}")
        if min(self.window, self.stride, self.posterior_samples, self.floor_replays) < 1:
            raise ValueError("window, stride, posterior_samples and floor_replays must be >= 1")

    @property
    def free(self) -> np.ndarray:
        """Mask (18,) of the parameters identification may move: those of :attr:`kinds`."""
        return parameters_of_kinds(self.kinds)

"""``FuelTanks-v0``: the six-tank fuel-transfer plant as a Gymnasium environment.

The batched Gymnasium form (:func:`make_vector_env`, a ``VectorEnv``) lives in :mod:`simulator.vector` and
is re-exported here; Stable-Baselines3's ``VecEnv`` of the plant is
:class:`service.rl.vecenv.FuelTanksVecEnv` (the simulator never imports Stable-Baselines3 or torch).
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from simulator.episode import (
    MAX_EPISODE_STEPS,
    WING_EMPTY_LEVEL,
    checked_levels,
    checked_noise,
    measure,
    noise_generator,
    random_levels,
)
from simulator.faults import Fault, parse_fault
from simulator.plant import N_TANKS, PlantParams, step
from simulator.reward import compute_reward_scalar
from simulator.vector import FuelTanksVectorEnv, make_vector_env

__all__ = ["FuelTanksEnv", "FuelTanksVectorEnv", "make_vector_env", "RESET_OPTIONS"]

RESET_OPTIONS = ("levels", "fault", "sensor_noise")


class FuelTanksEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    ## Description

    An aircraft fuel system of six tanks in a row across the wings (the test-bed of "Policy reuse for
    transfer reinforcement learning in fault-tolerant control", SysTol 2021). Each tank has a valve to
    one shared conduit and a pump to its wing's engine. The pumps feed the engines on a fixed
    inner-to-outer schedule; the agent only moves the valves, so that fuel flows through the conduit
    from the fullest open tanks to the lower open ones. The goal is to keep the aircraft's centre of
    mass on the centre line, the fuel spread out towards the wing tips (wing-bending relief), the
    engines fed, and the valves still. Faults (stuck valves, leaks, weak pumps) change the plant's
    parameters; they are given at reset or injected mid-episode with :meth:`inject_fault`.

    | Index | Tank                 | Lever arm |
    |-------|----------------------|-----------|
    | 0     | left wing, outermost | 3         |
    | 1     | left wing, middle    | 2         |
    | 2     | left wing, innermost | 1         |
    | 3     | right wing, innermost| 1         |
    | 4     | right wing, middle   | 2         |
    | 5     | right wing, outermost| 3         |

    ## Action Space

    ``MultiBinary(6)``: the commanded state of each tank's valve.

    | Index | Action             | Values              |
    |-------|--------------------|---------------------|
    | i     | valve of tank i    | 0 = closed, 1 = open |

    A stuck valve (``vmin > 0``) stays partly open when commanded closed.

    ## Observation Space

    ``Box(0, H, (6,), float64)``: the fuel level of each tank as its sensor reads it, in full precision.
    With ``sensor_noise = sigma > 0`` a reading is the true level plus N(0, sigma^2) (m), clipped to
    [0, H], drawn from a generator of its own derived from the seed (so sigma = 0, the default, draws
    nothing and the observation is the true level exactly). The plant integrates the true levels and the
    reward is computed from them; ``info["true_levels"]`` carries them.

    | Index | Observation        | Min | Max      | Unit |
    |-------|--------------------|-----|----------|------|
    | i     | level of tank i    | 0   | H = 1.0  | m    |

    ## Rewards

    Equation 4 of the paper, computed in :mod:`simulator.reward` from the action and the post-step levels:
    ``r = (level + (1 - |centre|) + spread / 2 - activity / 4) * (1 - deficit)``, about 1.5 to 2.5 per
    step for a healthy plant. ``info["components"]`` carries the five terms:

    | Component | Meaning                                                      | Range    |
    |-----------|--------------------------------------------------------------|----------|
    | centre    | signed centre-of-mass offset, positive = right-heavy         | [-1, 1]  |
    | activity  | mean valve opening commanded (a stuck valve counts its vmin)  | [0, 1]   |
    | spread    | moment of inertia of the fuel about the centre, normalised   | [0, ~1]  |
    | level     | total fuel / total capacity                                  | [0, 1]   |
    | deficit   | share of the engines' demand the pumps did not meet          | [0, 1]   |

    ``info`` also holds ``supplied`` and ``leaked`` (m^3 over the step), ``fault`` (its name) and
    ``true_levels`` (the post-step levels without sensor noise).

    ## Starting State

    | Quantity       | Value                                                      | Unit |
    |----------------|------------------------------------------------------------|------|
    | level of tank i| ``H_i * (1 - 0.2 * U_i)``, U_i uniform in [0, 1) (seeded)   | m    |
    | fault          | the environment's ``fault`` (nominal by default)            | -    |

    ``reset(options={"levels": [6 floats], "fault": spec, "sensor_noise": sigma})`` sets any of them
    explicitly; ``spec`` is anything :func:`simulator.faults.parse_fault` accepts (catalogue index, name,
    or description). A fault or noise given at reset (or a fault injected) lasts until the end of the
    episode; the next reset without the option returns to the environment's own ``fault`` and
    ``sensor_noise``. Reset info holds ``fault`` and ``true_levels``.

    ## Episode End

    | Condition   | When                                                        |
    |-------------|-------------------------------------------------------------|
    | Termination | after a step, either wing's summed level is below 0.01 m    |
    | Truncation  | 300 steps (= total capacity / total engine demand)          |

    ## Arguments

    ``gymnasium.make("FuelTanks-v0", fault=None, render_mode=None, sensor_noise=0.0)``;
    ``render_mode="rgb_array"`` draws the tanks, valves and pumps; ``sensor_noise`` is the standard
    deviation of the level sensors (m).

    ## Version History

    * v0: initial version, dynamics of spec/plant.md (Heun step of 1 s).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        fault: object = None,
        render_mode: str | None = None,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        sensor_noise: float = 0.0,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.render_mode = render_mode
        self.max_episode_steps = int(max_episode_steps)
        self.default_fault: Fault = parse_fault(fault)
        self.default_sensor_noise: float = checked_noise(sensor_noise)
        self._sensor_noise = self.default_sensor_noise
        self._noise_rng: np.random.Generator | None = None
        self._fault: Fault = self.default_fault
        self._params: PlantParams = self._fault.apply()
        height = self._params.height
        self.observation_space = spaces.Box(0.0, height.copy(), shape=(N_TANKS,), dtype=np.float64)
        self.action_space = spaces.MultiBinary(N_TANKS)
        self._levels: tuple[float, ...] = tuple(height.tolist())
        self._elapsed = 0
        self._last_valves: tuple[int, ...] = (0,) * N_TANKS
        self._last_info: dict[str, Any] = {}

    # -- state ------------------------------------------------------------------------------------

    @property
    def fault(self) -> Fault:
        """The fault acting on the plant now."""
        return self._fault

    @property
    def params(self) -> PlantParams:
        """The plant's parameters now (nominal with the fault's overrides)."""
        return self._params

    @property
    def sensor_noise(self) -> float:
        """Standard deviation of the level sensors in this episode (m)."""
        return self._sensor_noise

    @property
    def levels(self) -> np.ndarray:
        """A copy of the current true levels (m), without sensor noise."""
        return np.array(self._levels, dtype=np.float64)

    @property
    def elapsed_steps(self) -> int:
        """Steps taken in the current episode."""
        return self._elapsed

    def _set_fault(self, fault: Fault) -> None:
        self._fault = fault
        self._params = fault.apply()

    def _observe(self, levels: tuple[float, ...] | np.ndarray) -> np.ndarray:
        """The sensors' reading of ``levels`` (the levels themselves when the noise is 0)."""
        if self._sensor_noise == 0.0:
            return np.array(levels, dtype=np.float64)
        if self._noise_rng is None:
            self._noise_rng = noise_generator(self.np_random)
        return measure(np.array(levels), self._sensor_noise, self._noise_rng, self._params.height)

    # -- gymnasium API ----------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options`` may hold ``levels`` (six floats in [0, H]), ``fault`` and
        ``sensor_noise`` (m, >= 0)."""
        super().reset(seed=seed)
        if seed is not None:
            self._noise_rng = None  # derived again from the new seed when first needed
        options = options or {}
        unknown = set(options) - set(RESET_OPTIONS)
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: {', '.join(RESET_OPTIONS)}")
        fault_spec = options.get("fault")
        self._set_fault(parse_fault(fault_spec) if fault_spec is not None else self.default_fault)
        noise = options.get("sensor_noise")
        self._sensor_noise = checked_noise(noise) if noise is not None else self.default_sensor_noise
        height = self._params.height
        if options.get("levels") is not None:
            levels = checked_levels(options["levels"], height)
        else:
            levels = random_levels(self.np_random, height)
        self._levels = tuple(levels.tolist())
        self._elapsed = 0
        self._last_valves = (0,) * N_TANKS
        self._last_info = {}
        true_levels = np.array(self._levels, dtype=np.float64)
        return self._observe(self._levels), {"fault": self._fault.name, "true_levels": true_levels}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply the valve command for one control step (dt = 1 s); the observation is the sensors'
        reading, the reward and ``info["true_levels"]`` the true plant's."""
        valves = action.tolist() if isinstance(action, np.ndarray) else list(action)
        if len(valves) != N_TANKS:
            raise ValueError(f"action must hold {N_TANKS} valve states, got {action!r}")
        params = self._params
        levels, supplied, leaked = step(self._levels, valves, params)
        reward, components = compute_reward_scalar(levels, valves, supplied, params)  # type: ignore[arg-type]
        self._levels = levels  # type: ignore[assignment]
        self._elapsed += 1
        self._last_valves = tuple(valves)
        terminated = (
            levels[0] + levels[1] + levels[2] < WING_EMPTY_LEVEL
            or levels[3] + levels[4] + levels[5] < WING_EMPTY_LEVEL
        )
        truncated = self._elapsed >= self.max_episode_steps
        info = {
            "components": components,
            "supplied": supplied,
            "leaked": leaked,
            "fault": self._fault.name,
            "true_levels": np.array(levels, dtype=np.float64),
        }
        self._last_info = info
        return self._observe(levels), reward, terminated, truncated, info

    def inject_fault(self, spec: object) -> Fault:
        """An abrupt fault from now on (levels and step count kept); returns the parsed fault.

        :param spec: anything :func:`simulator.faults.parse_fault` accepts
        """
        fault = parse_fault(spec)
        self._set_fault(fault)
        return fault

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """An RGB picture of the tanks, valves and pumps (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; use render_mode='rgb_array'")
            return None
        from simulator.render import draw_plant

        return draw_plant(
            np.array(self._levels),
            np.array(self._last_valves),
            self._params,
            fault=self._fault,
            step=self._elapsed,
            info=self._last_info,
        )

"""Random valid faults and plant states for the simulator's property tests."""

from __future__ import annotations

import numpy as np

from simulator.faults import Fault, FaultComponent, parse_fault


def random_fault(rng: np.random.Generator) -> Fault:
    """A valid fault of 1-3 components of random kinds, tanks and magnitudes (extremes included)."""
    components = []
    used: dict[str, set[int]] = {"valve_stuck": set(), "leak": set(), "pump": set()}
    for _ in range(int(rng.integers(1, 4))):
        kind = str(rng.choice(["valve_stuck", "leak", "pump"]))
        free = [t for t in range(6) if t not in used[kind]]
        if not free:
            continue
        size = int(rng.integers(1, min(3, len(free)) + 1))
        tanks = tuple(int(t) for t in rng.choice(free, size=size, replace=False))
        used[kind].update(tanks)
        if kind == "leak":
            magnitude = float(rng.choice([0.005, 0.1, rng.uniform(1e-4, 0.1)]))
        else:
            magnitude = float(rng.choice([0.0, 1.0, rng.uniform(0.0, 1.0)]))
        components.append(FaultComponent(kind, tanks, magnitude))
    return parse_fault([c.to_dict() for c in components])


def random_levels(rng: np.random.Generator, n: int) -> np.ndarray:
    """Levels from full to nearly empty, so that the empty-tank corners are visited."""
    scale = rng.choice([1.0, 0.05, 0.005], size=(n, 1))
    return rng.random((n, 6)) * scale

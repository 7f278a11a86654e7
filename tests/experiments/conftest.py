"""Fixtures of the experiment tests: a tiny library of policies with the one PPO configuration."""

from __future__ import annotations

import io

import pytest

from service.experiments import PolicySet


@pytest.fixture(scope="module")
def tiny_library() -> PolicySet:
    """Five distinct policies with the one PPO configuration (initialised from different seeds)."""
    from service.rl.training import make_ppo
    from service.rl.vecenv import FuelTanksVecEnv

    zips = {}
    for seed, name in enumerate(("nominal", "leaks-1", "leaks-2", "pumps-1", "pumps-2")):
        model = make_ppo(FuelTanksVecEnv(10, faults=name, seed=seed), seed=seed)
        blob = io.BytesIO()
        model.save(blob)
        zips[name] = blob.getvalue()
    return PolicySet(zips=zips)

"""Fixtures of the controller tests: a deterministic torch, a small real library, hubs on it.

A hub from ``hub_factory`` runs in lockstep by default (identification, ranking and PPO updates inside the
step that triggers them), so each run is deterministic; every hub made is closed after the test.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import service.reuse.identification as identification_module
from library_store import LibraryStore
from service.control.hub import ControllerHub
from service.reuse.scorers import SCORERS
from service.reuse.twin_scorer import TwinScorer, TwinScoreSettings
from service.settings import Settings
from tests.control import BUFFER, LEAK_0, PUMP_1, ROLLOUT, library_model


@pytest.fixture(autouse=True)
def _deterministic() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    np.random.seed(0)


@pytest.fixture
def library(store: LibraryStore) -> dict[str, int]:
    """Exactly three active policies: nominal, the leak in tank 0 and a pump fault (fresh for every test).

    The database is shared by the tests of the module, so what earlier tests consolidated is retired.
    """
    for record in store.list_policies(status="active"):
        store.retire_policy(record.id)
    ids = {}
    for seed, (name, fault) in enumerate([("nominal", "nominal"), ("leak-0", LEAK_0), ("pump-1", PUMP_1)]):
        ids[name] = store.add_policy(library_model(seed), name=name, fault=fault, seed=seed).id
    return ids


def controller_settings(data_dir: Path, **overrides: Any) -> Settings:
    """The tests' settings: N = BUFFER, two rollouts of fine-tuning, a checkpoint every update, lockstep,
    the paper's adaptation (a test of the twin's, the default of ``ftc serve``, asks for it)."""
    values: dict[str, Any] = {
        "data_dir": data_dir, "buffer_steps": BUFFER, "finetune_steps": 2 * ROLLOUT,
        "checkpoint_every": 1, "lockstep": True, "scorer": "seed-return", "adaptation": "paper",
    }
    values.update(overrides)
    return Settings(**values)


@pytest.fixture
def hub_factory(store: LibraryStore, tmp_path: Path) -> Iterator[Callable[..., ControllerHub]]:
    """``make(**settings)``: a hub on the test's library (closed after the test)."""
    hubs: list[ControllerHub] = []

    def make(**overrides: Any) -> ControllerHub:
        hub = ControllerHub(store, controller_settings(tmp_path, **overrides))
        hubs.append(hub)
        return hub

    yield make
    for hub in hubs:
        hub.close()


#: The message of the identification a ``failing_identification`` test makes fail.
IDENTIFICATION_FAILURE = "the fit diverged"


@pytest.fixture
def failing_identification(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every identification the controller starts raises (FloatingPointError, ``IDENTIFICATION_FAILURE``)."""

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise FloatingPointError(IDENTIFICATION_FAILURE)

    monkeypatch.setattr(identification_module, "identify", broken)


#: the ``twin`` scorer's defaults before 2026-12-20: 50 steps from the buffer's recent states, PPO
#: deterministic, returns (the gate keeps its own whole-episode settings either way)
SHORT_RANKING = TwinScoreSettings(horizon=50, starts_from="buffer", policy_actions="deterministic",
                                  objective="return")


@pytest.fixture
def short_ranking(monkeypatch: pytest.MonkeyPatch) -> None:
    """The controller ranks with :data:`SHORT_RANKING`, under which the tiny test library's nominal policy
    is the best-ranked one on a leak (the rehearsal's start), as the tests of the rehearsal and the twin
    learning rounds were written; with today's defaults the leak policy is. Those tests check the
    mechanics (rehearsal, gate, rounds), which do not depend on which policy starts; the default ranking
    is tested in test_twin_adaptation.py and tests/reuse."""

    class ShortRanking(TwinScorer):
        def __init__(self, settings: TwinScoreSettings | None = None, **options: Any) -> None:
            super().__init__(settings or SHORT_RANKING, **options)

    monkeypatch.setitem(SCORERS, "twin", ShortRanking)

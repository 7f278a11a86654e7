"""The Ray paths of ``ftc train`` and ``ftc experiment``, on one local Ray instance for both.

Starting Ray and its workers (each imports torch) was most of each test's time when each started its own
instance; the instance here is started once for the module, and the code under test attaches to it as it
attaches to a cluster that is already up (``train_many`` and ``compute_runs`` start one only when none is).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from service.experiments.fmatrix import Run, RunCache, compute_runs, execute_task, load_results
from service.rl.training import TrainJob, train_many
from tests.experiments.test_pipeline import CONFIG

pytestmark = [pytest.mark.slow, pytest.mark.ray]


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """A local Ray instance with two CPUs for the module's tests."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()


def test_ray_path_trains_on_a_local_instance(local_ray: None) -> None:
    jobs = [TrainJob(fault="leaks-2", seed=0, steps=1000)]
    results = dict(train_many(jobs, ray_address="local"))
    assert results[0].summary["fault"] == "leaks-2"
    assert results[0].artifact[:2] == b"PK"


def test_runs_on_ray_match_runs_in_process(local_ray: None, tiny_library, tmp_path) -> None:
    runs = [Run("rule", "closed", "leaks-1", 0), Run("buffer", "nominal", "leaks-1", 0)]
    cache = RunCache(tmp_path / "ray")
    timing = compute_runs(runs, CONFIG, tiny_library, cache, workers=2, ray_address="auto", progress=False)
    assert timing["computed"] == 2
    for run, result in load_results(runs, CONFIG, tiny_library, cache).items():
        [(_, expected)] = execute_task([run], CONFIG, tiny_library.zips)
        np.testing.assert_array_equal(result["reward"], expected["reward"])

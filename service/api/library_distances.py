"""The library's policy distance matrix for the dashboard: computed in a background thread, cached.

The computation is the one ``ftc library distances`` makes (:mod:`service.commands.distances`): the
states come from the nominal policy flying the nominal plant (500 steps, seed 0), every active policy is
compared on them with the chosen metric, and the matrix is normalised to [0, 1]. The server draws nothing:
the page draws the heat map from the numbers.

:meth:`DistanceCache.get` never computes on the caller's thread. It answers at once with the cached
matrix when the library's active policies are still the ones it was computed for, and otherwise starts
(at most one) computation and answers ``computing``; the page asks again.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from library_store.store import LibraryStore

logger = logging.getLogger(__name__)

#: The buffer of ``ftc library distances`` (its defaults).
BUFFER_STEPS = 500
BUFFER_SEED = 0


def compute_distances(
    store: LibraryStore, metric: str, steps: int = BUFFER_STEPS, seed: int = BUFFER_SEED
) -> dict[str, Any]:
    """The normalised distance matrix of the library's active policies (as ``ftc library distances``).

    :return: ``{"metric", "policies": [{id, name, category, fault_name, parent_id}], "matrix", "buffer"}``
    :raises ValueError: unknown metric, fewer than two active policies, or no nominal policy
    """
    from service.reuse.buffer import collect_buffer
    from service.reuse.distances import METRICS, distance_matrix, normalise

    if metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    records = store.list_policies(status="active")
    if len(records) < 2:
        raise ValueError("the library needs two or more active policies (run `ftc train`)")
    nominal = [r for r in records if r.fault_key in (None, "nominal")]
    if not nominal:
        raise ValueError("the library has no nominal policy (run `ftc train --faults 0`)")
    models = [store.load_policy(r.id) for r in records]
    nominal_index = next(i for i, r in enumerate(records) if r.id == nominal[-1].id)
    buffer = collect_buffer(models[nominal_index], None, steps=steps, seed=seed)
    matrix = normalise(distance_matrix(models, buffer, metric))
    return {
        "metric": metric,
        "policies": [
            {
                "id": r.id, "name": r.name, "category": r.category or "nominal", "fault_name": r.fault_name,
                "parent_id": r.parent_id,
            }
            for r in records
        ],
        "matrix": matrix.round(6).tolist(),
        "buffer": {"steps": steps, "seed": seed, "policy_id": records[nominal_index].id},
    }


class DistanceCache:
    """Distance matrices by metric, each valid for the set of active policies it was computed for.

    :param store: the library
    :param compute: the computation (``compute_distances``; tests may pass a slower or failing one)
    """

    def __init__(
        self, store: LibraryStore, compute: Callable[[LibraryStore, str], dict[str, Any]] = compute_distances
    ) -> None:
        self.store = store
        self._compute = compute
        self._lock = threading.Lock()
        self._results: dict[str, tuple[tuple[int, ...], dict[str, Any]]] = {}
        self._running: dict[str, threading.Thread] = {}
        self.computations = 0

    def _active_ids(self) -> tuple[int, ...]:
        return tuple(sorted(r.id for r in self.store.list_policies(status="active")))

    def get(self, metric: str) -> dict[str, Any]:
        """The matrix for ``metric`` (``status`` ready or failed), or ``{"status": "computing"}``.

        Reads the list of active policies (one small query) to check the cache; never computes here.
        """
        ids = self._active_ids()
        with self._lock:
            cached = self._results.get(metric)
            if cached is not None and cached[0] == ids:
                return cached[1]
            if metric not in self._running:
                thread = threading.Thread(
                    target=self._run, args=(metric, ids), name=f"ftc-distances-{metric}", daemon=True
                )
                self._running[metric] = thread
                thread.start()
        return {"status": "computing", "metric": metric}

    def _run(self, metric: str, ids: tuple[int, ...]) -> None:
        try:
            result = {"status": "ready", **self._compute(self.store, metric)}
        except Exception as exc:  # noqa: BLE001 - shown to the operator, never raised in the server
            logger.warning("policy distances (%s) failed: %s", metric, exc)
            result = {"status": "failed", "metric": metric, "error": f"{type(exc).__name__}: {exc}"}
        with self._lock:
            self._results[metric] = (ids, result)
            self._running.pop(metric, None)
            self.computations += 1

"""Prometheus metrics of the controller, on a dedicated registry the API exposes at ``/metrics``.

A dedicated :class:`~prometheus_client.CollectorRegistry` (not the process-global default) keeps the
exposition to what the controller reports and lets tests create several hubs in one process without
duplicate-registration errors. The objects are module-level: every controller in the process updates the
same series, labelled by plant where a per-plant view matters.

Expose with ``prometheus_client.generate_latest(REGISTRY)`` (content type
``prometheus_client.CONTENT_TYPE_LATEST``).
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

REGISTRY = CollectorRegistry(auto_describe=True)

#: Buckets for a control step answered from memory: tens of microseconds up to a slow 50 ms.
STEP_LATENCY_BUCKETS = (
    0.00005, 0.0001, 0.00025, 0.0005, 0.00075, 0.001, 0.0015, 0.0025, 0.005, 0.01, 0.025, 0.05,
)

STEP_LATENCY = Histogram(
    "ftc_step_latency_seconds",
    "Time the controller took to answer one control step (inside the controller, without transport).",
    buckets=STEP_LATENCY_BUCKETS,
    registry=REGISTRY,
)
STEPS = Counter(
    "ftc_steps",
    "Control steps answered (repeated seq answered from the idempotency cache not included).",
    registry=REGISTRY,
)
PLANT_MODE = Gauge(
    "ftc_plant_mode",
    "1 for the mode each plant is in, 0 for the others.",
    labelnames=("plant_id", "mode"),
    registry=REGISTRY,
)
ADAPTATIONS = Counter(
    "ftc_adaptations",
    "Adaptations by the state they reached (started, buffering, ranking, adapting, completed, superseded, "
    "interrupted, failed).",
    labelnames=("state",),
    registry=REGISTRY,
)
PPO_UPDATES = Counter(
    "ftc_ppo_updates",
    "PPO updates run by online fine-tuning.",
    registry=REGISTRY,
)
DROPPED_TRANSITIONS = Counter(
    "ftc_dropped_transitions",
    "Transitions dropped because a bounded queue was full (the learner or the database outbox behind).",
    registry=REGISTRY,
)
PENDING_WRITES = Gauge(
    "ftc_pending_writes",
    "Library writes waiting in the outbox (non-zero while the database is unreachable).",
    registry=REGISTRY,
)
DATABASE_UP = Gauge(
    "ftc_database_up",
    "1 when the last library write or probe succeeded, 0 while the database is unreachable.",
    registry=REGISTRY,
)

__all__ = [
    "ADAPTATIONS",
    "DATABASE_UP",
    "DROPPED_TRANSITIONS",
    "PENDING_WRITES",
    "PLANT_MODE",
    "PPO_UPDATES",
    "REGISTRY",
    "STEPS",
    "STEP_LATENCY",
    "STEP_LATENCY_BUCKETS",
]

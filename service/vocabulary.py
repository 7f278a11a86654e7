"""Names the service's parts agree on, as string enums (light: no torch, so the CLI imports it freely).

A ``StrEnum`` member is equal to its string, so JSON, settings and database values stay plain strings.
"""

from __future__ import annotations

from enum import StrEnum


class Engine(StrEnum):
    """How PPO learning runs are computed (library training, the F-matrix)."""

    #: many runs step and update together as batched tensors (service/rl/cohort.py): the default
    COHORT = "cohort"
    #: one Stable-Baselines3 ``learn()`` per run
    SB3 = "sb3"


class AdaptationMethod(StrEnum):
    """How the controller answers a fault (``FTC_ADAPTATION``)."""

    #: the paper's method: rank the library with ``FTC_SCORER``, fine-tune the pick online
    PAPER = "paper"
    #: the default (issue 13): rank the library and the rules (all valves closed, MPC on the identified
    #: twin) on the twin, rehearse the best policy there, gate what flies on the twin's longer returns,
    #: then fine-tune it live (or fly it) under the live monitor; when the twin does not explain the
    #: buffer, rank with ``FTC_SCORER`` and gate live against the extant policy
    TWIN = "twin"


class DistanceMetric(StrEnum):
    """Policy distances (service/reuse/distances.py; figures 4 and 5 of the paper)."""

    JSD = "jsd"
    VECTOR_JS = "vector-js"
    COSINE = "cosine"
    EUCLIDEAN = "euclidean"
    L1 = "l1"


#: Learning runs per cohort by default (the cohort engine): 320 one-plant runs step as many plants
#: together as the 32 ten-plant runs of the old layout did, so the batched arithmetic stays as efficient.
DEFAULT_COHORT_SIZE = 320

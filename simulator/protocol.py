"""The controller protocol's vocabulary, at the bottom layer so the simulator process needs nothing above.

The controller (service/), the library store (library_store/) and the simulator process
(simulator/runner.py) all name a plant's mode, an adaptation's status and the API-key header from here.
Members are ``StrEnum``s: equal to their strings, so JSON, SQL and metrics labels stay plain text.
"""

from __future__ import annotations

from enum import StrEnum

#: The request header that carries the API key on every /v1 route.
API_KEY_HEADER = "X-API-Key"


class Mode(StrEnum):
    """What a plant's controller is doing (the ``mode`` of every step reply)."""

    NOMINAL = "nominal"
    BUFFERING = "buffering"
    IDENTIFYING = "identifying"
    RANKING = "ranking"
    ADAPTING = "adapting"


class AdaptationStatus(StrEnum):
    """Where an adaptation is: the running stages (as the plant's mode), then how it ended."""

    BUFFERING = "buffering"
    IDENTIFYING = "identifying"
    RANKING = "ranking"
    #: fine-tuning candidates on the twin, off the live plant (issue 13)
    REHEARSING = "rehearsing"
    #: choosing what flies among the rehearsed policy, its start, the rules and the extant policy (issue 13)
    GATING = "gating"
    ADAPTING = "adapting"
    COMPLETED = "completed"
    SUPERSEDED = "superseded"
    INTERRUPTED = "interrupted"
    FAILED = "failed"


#: Statuses after which the controller is done with a fault event.
FINAL_ADAPTATION_STATUSES = frozenset(
    {
        AdaptationStatus.COMPLETED,
        AdaptationStatus.SUPERSEDED,
        AdaptationStatus.INTERRUPTED,
        AdaptationStatus.FAILED,
    }
)

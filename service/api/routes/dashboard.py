"""The dashboard's data routes (key required): a plant's history, push-channel tickets, policy distances.

``GET /v1/plants/{plant_id}/history`` reads the plant's :class:`~service.control.telemetry_ring.TelemetryRing`
and :meth:`~service.control.plant.PlantController.live_view`, never the control step's lock.
``POST /v1/dashboard/tickets`` gives a single-use ticket for ``/v1/dashboard/live`` (see
:mod:`service.api.live`). ``GET /v1/library/distances`` answers with the cached matrix of ``ftc library
distances`` or ``computing`` (202) while a background thread computes it.
"""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response, status

from service.api.deps import HubDep, PlantIdPath
from service.api.library_distances import DistanceCache
from service.api.live import TicketBook
from service.api.schemas import DistancesOut, HistoryOut, Problem, TicketOut
from service.vocabulary import DistanceMetric

router = APIRouter(tags=["dashboard"])

#: Metrics of ``service.reuse.distances``.
MetricName = DistanceMetric


@router.get(
    "/plants/{plant_id}/history",
    response_model=HistoryOut,
    responses={404: {"model": Problem, "description": "Unknown plant."}},
)
async def plant_history(
    plant_id: PlantIdPath,
    hub: HubDep,
    after: Annotated[int, Query(ge=-1, description="Only steps with a greater cursor.")] = -1,
    marks_after: Annotated[int, Query(ge=-1, description="Only marks with a greater id.")] = -1,
    limit: Annotated[
        int, Query(ge=1, le=4096, description="At most this many steps (evenly spaced).")
    ] = 4096,
) -> Response:
    """A plant's recent steps, episode returns, marks (diagnoses, mode changes) and live state."""
    controller = hub.get(plant_id, create=False)
    ring = controller.telemetry
    samples, cursor = ring.since(after, limit=limit)
    body = {
        "plant_id": plant_id,
        "live": controller.live_view(),
        "samples": samples,
        "cursor": cursor,
        "episodes": ring.episodes(),
        "current_episode": ring.current_episode(),
        "marks": ring.marks(marks_after),
    }
    return Response(json.dumps(body, separators=(",", ":")), media_type="application/json")


@router.post("/dashboard/tickets", status_code=status.HTTP_201_CREATED, response_model=TicketOut)
async def issue_ticket(request: Request) -> TicketOut:
    """A single-use ticket that opens the push channel once, within seconds (the key stays in headers)."""
    book: TicketBook = request.app.state.tickets
    return TicketOut(ticket=book.issue(), expires_in_s=book.ttl_s)


@router.get(
    "/library/distances",
    response_model=DistancesOut,
    responses={202: {"model": DistancesOut, "description": "Being computed: ask again."}},
)
async def library_distances(
    request: Request, metric: Annotated[MetricName, Query(description="Distance metric.")] = "jsd"
) -> Response:
    """The normalised policy distance matrix over the library's active policies (``ftc library distances``).

    Computed off the serving thread and cached until the set of active policies changes; 202 while it is
    being computed.
    """
    cache: DistanceCache = request.app.state.distances
    result = cache.get(metric)
    code = status.HTTP_202_ACCEPTED if result["status"] == "computing" else status.HTTP_200_OK
    return Response(json.dumps(result), status_code=code, media_type="application/json")

"""Liveness, readiness and Prometheus metrics (no key needed: probes and scrapers call these)."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request, Response, status
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from library_store.store import LibraryStore
from service import metrics
from service.control.hub import ControllerHub

logger = logging.getLogger(__name__)

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """Say the process is alive."""
    return {"status": "alive"}


@router.get("/readyz", responses={503: {"description": "Not ready; `reasons` says why."}})
def readyz(request: Request) -> JSONResponse:
    """Say whether the service can take traffic: database reachable, schema at head, nominal policy loaded."""
    hub: ControllerHub = request.app.state.hub
    reasons = readiness_problems(hub, request.app.state.store)
    body = {"ready": not reasons, "reasons": reasons, "pending_writes": hub.pending_writes()}
    code = status.HTTP_503_SERVICE_UNAVAILABLE if reasons else status.HTTP_200_OK
    return JSONResponse(body, status_code=code)


@router.get("/metrics", response_class=Response)
def prometheus_metrics() -> Response:
    """Expose the controller's metrics in the Prometheus text format."""
    return Response(generate_latest(metrics.REGISTRY), media_type=CONTENT_TYPE_LATEST)


def readiness_problems(hub: ControllerHub, store: LibraryStore) -> list[str]:
    """Every reason the service is not ready (empty when it is)."""
    reasons: list[str] = []
    if not (hub.database_ok() and store.ping()):
        pending = hub.pending_writes()
        reasons.append(f"database unreachable: control goes on from memory, {pending} writes pending")
    else:
        try:
            if not store.schema_at_head():
                reasons.append("database schema is not at head: run `ftc db upgrade`")
        except Exception as exc:  # noqa: BLE001 -- any failure to read the revision means not ready
            reasons.append(f"database schema unreadable ({type(exc).__name__})")
    if getattr(hub, "nominal_policy_id", None) is None:
        reasons.append("no nominal policy loaded: train one (`ftc train`) or import one")
    return reasons

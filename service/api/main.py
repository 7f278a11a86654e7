"""The FastAPI application of the controller service.

:func:`create_app` builds the app from settings. Its lifespan opens the policy library (refusing a schema
that is not at head: migrations are an explicit step, ``ftc db upgrade``), builds the
:class:`~service.control.hub.ControllerHub` that resumes every known plant, and closes both on shutdown.
A hub passed in by the caller (the experiments, tests) is used as it is and left open.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI
from fastapi.routing import APIRoute

from library_store.store import LibraryStore
from service import __version__
from service.api.auth import resolve_api_key
from service.api.deps import require_api_key
from service.api.errors import install_error_handlers
from service.api.library_distances import DistanceCache
from service.api.limits import BodySizeLimit
from service.api.live import FrameCache, TicketBook, ViewerCount
from service.api.routes import adaptations, dashboard, faults, health, live, plants, policies, stream, ui
from service.api.schemas import Problem
from service.control.hub import ControllerHub
from service.settings import Settings

logger = logging.getLogger(__name__)

API_PREFIX = "/v1"


def operation_id(route: APIRoute) -> str:
    """OpenAPI operation id from the route's tag and name (``plants-get_plant``), for client generators."""
    return f"{route.tags[0]}-{route.name}" if route.tags else route.name


def create_app(settings: Settings, hub: ControllerHub | None = None) -> FastAPI:
    """Build the service.

    :param settings: the service settings (database URL, data directory, key, limits, controller knobs).
    :param hub: an already-built hub to serve (its store is used too); ``None`` opens the store named by
        the settings and builds a hub in the lifespan.
    :return: the app, ready for uvicorn or ``TestClient``.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if hub is not None:
            app.state.hub = hub
            app.state.store = hub.store
            app.state.distances = DistanceCache(hub.store)
            yield
            return
        store = LibraryStore.open(settings.resolved_database_url())
        try:
            app.state.store = store
            app.state.distances = DistanceCache(store)
            app.state.hub = ControllerHub(store, settings)
            logger.info("controller serving %d known plants", len(app.state.hub.plants()))
            try:
                yield
            finally:
                app.state.hub.close()
        finally:
            store.close()

    app = FastAPI(
        title="ftc controller",
        summary="Fault-tolerant control of a six-tank fuel system, adapting by policy reuse.",
        version=__version__,
        lifespan=lifespan,
        generate_unique_id_function=operation_id,
    )
    app.state.settings = settings
    app.state.api_key = resolve_api_key(settings)
    app.state.tickets = TicketBook()  # the dashboard's push channel (service.api.live)
    app.state.viewers = ViewerCount()
    app.state.frames = FrameCache()
    install_error_handlers(app)
    guarded = [Depends(require_api_key)]
    refused: dict[int | str, dict[str, Any]] = {
        401: {"model": Problem, "description": "Missing or wrong key."}
    }
    for module in (plants, faults, adaptations, policies, dashboard):
        app.include_router(module.router, prefix=API_PREFIX, dependencies=guarded, responses=refused)
    app.include_router(stream.router, prefix=API_PREFIX)  # checks the key itself, before accepting
    app.include_router(live.router, prefix=API_PREFIX)  # checks a single-use ticket, before accepting
    app.include_router(ui.router)  # the dashboard's static page: no data, no key
    ui.mount_static(app)
    app.include_router(health.router)
    app.add_middleware(BodySizeLimit, max_body_bytes=settings.max_body_bytes)
    return app

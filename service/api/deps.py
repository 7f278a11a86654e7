"""Dependencies of the routes, as ``Annotated`` aliases so that route signatures stay short.

The hub, the store and the settings live on ``app.state`` (set by :func:`service.api.main.create_app`);
:func:`require_api_key` guards every /v1 HTTP route (the WebSocket checks the same key itself, before it
accepts the connection).

The dependencies are ``async def`` although they never await: FastAPI runs a plain ``def`` dependency in
its threadpool, and two thread hops per request were most of the step route's cost.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request, Security, status
from fastapi.security import APIKeyHeader

from library_store.store import LibraryStore
from service.api.auth import API_KEY_HEADER, key_matches
from service.api.schemas import PLANT_ID_PATTERN
from service.control.hub import ControllerHub
from service.settings import Settings

api_key_header = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    description="The service's API key (FTC_API_KEY, or the generated <data_dir>/api_key).",
)


async def require_api_key(request: Request, api_key: Annotated[str | None, Security(api_key_header)]) -> None:
    """Refuse the request (401) unless it carries the service's key."""
    if not key_matches(request.app.state.api_key, api_key):
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail=f"missing or wrong {API_KEY_HEADER} header",
            headers={"WWW-Authenticate": "APIKey"},
        )


async def get_hub(request: Request) -> ControllerHub:
    """The process's controller hub."""
    return request.app.state.hub


async def get_store(request: Request) -> LibraryStore:
    """The policy library the hub uses."""
    return request.app.state.store


async def get_settings(request: Request) -> Settings:
    """The settings the app was built with."""
    return request.app.state.settings


HubDep = Annotated[ControllerHub, Depends(get_hub)]
StoreDep = Annotated[LibraryStore, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
PlantIdPath = Annotated[
    str, Path(pattern=PLANT_ID_PATTERN, description="The plant's id (letters, digits, _.:-).")
]

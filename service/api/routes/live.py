"""The dashboard's push channel: ``/v1/dashboard/live?ticket=...`` (WebSocket).

The connection is refused (HTTP 403 at the handshake) without a valid single-use ticket from
``POST /v1/dashboard/tickets``, or when the browser says it comes from another origin. Once open, the
client says what it looks at -- ``{"view": "fleet"}`` or ``{"view": "plant", "plant_id": "p1"}`` -- and
the server pushes frames (``{"type": "fleet" | "plant" | "error", ...}``), at most
:data:`service.api.live.PUSH_HZ` a second, built from lock-free reads (see :mod:`service.api.live`).
When the client goes, both of its tasks end and the counters come back down.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import re
from typing import Any
from urllib.parse import urlsplit

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from service.api.live import (
    FRAMES,
    PUSH_HZ,
    REFUSED,
    FrameCache,
    Subscription,
    TicketBook,
    ViewerCount,
    fleet_frame,
)
from service.api.schemas import PLANT_ID_PATTERN
from service.control.plant import UnknownPlantError

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/dashboard", tags=["dashboard"])

#: WebSocket close code for a refused ticket (RFC 6455 "policy violation").
POLICY_VIOLATION = 1008
_PLANT_ID = re.compile(PLANT_ID_PATTERN)
#: Longest subscription message read (bytes).
MAX_MESSAGE = 1024


def same_origin(websocket: WebSocket) -> bool:
    """True unless the browser's ``Origin`` names a host other than the one the client connected to."""
    origin = websocket.headers.get("origin")
    if origin is None:
        return True  # not a browser (or a browser that sends none): the ticket is what guards
    return urlsplit(origin).netloc == websocket.headers.get("host")


@router.websocket("/live")
async def live(websocket: WebSocket) -> None:
    """Push the fleet or one plant to a dashboard, at most PUSH_HZ frames a second."""
    app = websocket.app
    book: TicketBook = app.state.tickets
    if not same_origin(websocket) or not book.redeem(websocket.query_params.get("ticket")):
        REFUSED.inc()
        await websocket.close(code=POLICY_VIOLATION, reason="missing, wrong, used or expired ticket")
        return
    await websocket.accept()
    viewers: ViewerCount = app.state.viewers
    subscription = Subscription()
    errors: list[str] = []
    with viewers.viewer():
        reader = asyncio.create_task(_read_subscriptions(websocket, subscription, errors, viewers))
        try:
            with viewers.task():
                await _push(websocket, subscription, errors, reader, viewers)
        except (WebSocketDisconnect, RuntimeError, OSError):
            logger.debug("dashboard viewer left")
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                await reader


async def _push(
    websocket: WebSocket,
    subscription: Subscription,
    errors: list[str],
    reader: asyncio.Task[None],
    viewers: ViewerCount,
) -> None:
    """Send at most one frame per period until the reader ends (the client left)."""
    hub = websocket.app.state.hub
    frames: FrameCache = websocket.app.state.frames
    period = 1.0 / PUSH_HZ
    loop = asyncio.get_running_loop()
    last_fleet = ""
    watched: dict[str, Any] = {}
    while not reader.done():
        began = loop.time()
        text = None
        if errors:
            text = json.dumps({"type": "error", "detail": errors.pop(0)})
        elif subscription.view == "plant" and subscription.plant_id is not None:
            try:
                # looked up once per plant viewed (the hub's lock), then held: frames take no lock of the hub
                controller = watched.get(subscription.plant_id)
                if controller is None:
                    controller = hub.get(subscription.plant_id, create=False)
                    watched = {subscription.plant_id: controller}
            except UnknownPlantError as exc:
                text = json.dumps({"type": "error", "detail": str(exc)})
                subscription.view, subscription.plant_id = "none", None
            else:
                text = frames.plant_text(controller, subscription, round(began / period))
        elif subscription.view == "fleet":
            fleet = json.dumps(fleet_frame(hub.plant_controllers()), separators=(",", ":"))
            if fleet != last_fleet or subscription.fresh:
                text = last_fleet = fleet
                subscription.fresh = False
        if text is not None:
            with viewers.frame():
                await websocket.send_text(text)
            FRAMES.inc()
        # the next tick of the common clock (at least one period after this frame's: <= PUSH_HZ a second)
        remaining = (math.floor(began / period + 0.5) + 1) * period - loop.time()
        if remaining > 0:
            await asyncio.wait({reader}, timeout=remaining)  # ends early when the client leaves


async def _read_subscriptions(
    websocket: WebSocket,
    subscription: Subscription,
    errors: list[str],
    viewers: ViewerCount,
) -> None:
    """Read the client's messages (what it looks at) until it leaves."""
    with viewers.task():
        while True:
            frame = await websocket.receive()
            if frame["type"] == "websocket.disconnect":
                return
            text = frame.get("text") or (frame.get("bytes") or b"").decode("utf-8", "replace")
            if len(text) > MAX_MESSAGE:
                errors.append(f"message longer than {MAX_MESSAGE} bytes")
                continue
            try:
                message = json.loads(text)
                view = message["view"]
            except (ValueError, KeyError, TypeError):
                errors.append('expected {"view": "fleet"} or {"view": "plant", "plant_id": "..."}')
                continue
            if view == "fleet":
                subscription.view, subscription.plant_id, subscription.fresh = "fleet", None, True
            elif view == "plant" and isinstance(message.get("plant_id"), str) and _PLANT_ID.fullmatch(
                message["plant_id"]
            ):
                subscription.view, subscription.plant_id = "plant", message["plant_id"]
                subscription.cursor, subscription.mark_id, subscription.episodes_sent = -1, -1, -1
                subscription.fresh = True
            else:
                errors.append('view must be "fleet", or "plant" with a valid plant_id')

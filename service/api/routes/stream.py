"""The WebSocket stream of control steps: the step protocol, one JSON message each way, for high rates.

The client sends :class:`StepIn` messages and receives :class:`StepOut` messages in order. A message that
is not a valid step gets ``{"error": {"status": 4xx, "detail": ...}}`` naming the field (and the ``seq``
when it could be read); the stream goes on and the next valid step is answered. The key is checked before
the connection is accepted (a refused handshake is an HTTP 403).
"""

from __future__ import annotations

import json
import logging
import re
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from service.api.auth import API_KEY_HEADER, key_matches
from service.api.routes.plants import encode_reply, to_step_request
from service.api.schemas import PLANT_ID_PATTERN, StepIn
from service.control.plant import PlantLimitError, SeqOutOfOrderError

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/plants", tags=["plants"])

#: WebSocket close code for a refused key (RFC 6455 "policy violation").
POLICY_VIOLATION = 1008
#: WebSocket close code for a controller that serves no more plants (its FTC_MAX_PLANTS is reached).
TRY_AGAIN_LATER = 1013
_PLANT_ID = re.compile(PLANT_ID_PATTERN)


@router.websocket("/{plant_id}/stream")
async def stream(websocket: WebSocket, plant_id: str) -> None:
    """Stream steps: each text message is a step, each answer the valve command (or an error)."""
    app = websocket.app
    if not key_matches(app.state.api_key, websocket.headers.get(API_KEY_HEADER)):
        await websocket.close(code=POLICY_VIOLATION, reason=f"missing or wrong {API_KEY_HEADER} header")
        return
    if _PLANT_ID.fullmatch(plant_id) is None:
        await websocket.close(code=POLICY_VIOLATION, reason="plant_id must match " + PLANT_ID_PATTERN)
        return
    hub = app.state.hub
    try:
        controller = hub.get(plant_id)  # a plant seen for the first time starts on the nominal policy now
    except PlantLimitError as exc:
        await websocket.close(code=TRY_AGAIN_LATER, reason=str(exc)[:120])
        return
    await websocket.accept()
    # A step is a short CPU call, run on the event loop; in lockstep it may run a PPO update, so it goes
    # to the threadpool (as answer_step does for HTTP).
    lockstep: bool = hub.settings.lockstep
    max_bytes: int = app.state.settings.max_body_bytes
    too_large = [
        {"loc": ["body"], "type": "body_too_large", "msg": f"message is larger than {max_bytes} bytes"}
    ]
    try:
        while True:
            frame = await websocket.receive()
            if frame["type"] == "websocket.disconnect":
                break
            # Text frames are the protocol; a binary frame is read as UTF-8 JSON rather than refused.
            text: str | None = frame.get("text")
            message: str | bytes = text if text is not None else (frame.get("bytes") or b"")
            if len(message) > max_bytes:
                await websocket.send_text(_error(413, too_large))
                continue
            try:
                step = StepIn.model_validate_json(message)
            except ValidationError as exc:
                await websocket.send_text(_error(422, _errors(exc), _seq_of(message)))
                continue
            request = to_step_request(step)
            try:
                if lockstep:
                    reply = await run_in_threadpool(controller.step, request)
                else:
                    reply = controller.step(request)
            except SeqOutOfOrderError as exc:
                await websocket.send_text(
                    _error(
                        409, [{"loc": ["body", "seq"], "msg": str(exc), "type": "seq_out_of_order"}], step.seq
                    )
                )
                continue
            await websocket.send_text(encode_reply(reply))
    except WebSocketDisconnect:
        logger.debug("stream of plant %s closed", plant_id)


def _errors(exc: ValidationError) -> list[dict[str, Any]]:
    return [
        {"loc": ["body", *error["loc"]], "msg": error["msg"], "type": error["type"]}
        for error in exc.errors(include_url=False, include_context=False, include_input=False)
    ]


def _seq_of(message: str | bytes) -> int | None:
    try:
        seq = json.loads(message).get("seq")
    except (ValueError, AttributeError):
        return None
    return seq if isinstance(seq, int) else None


def _error(status: int, detail: list[dict[str, Any]], seq: int | None = None) -> str:
    error: dict[str, Any] = {"status": status, "detail": detail}
    if seq is not None:
        error["seq"] = seq
    return json.dumps({"error": error}, separators=(",", ":"))

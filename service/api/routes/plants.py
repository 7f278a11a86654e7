"""Plants: the control step, and what the controller knows about each plant."""

from __future__ import annotations

import bisect
import json
from typing import Annotated

from fastapi import APIRouter, Query, Response
from starlette.concurrency import run_in_threadpool

from service.api.deps import HubDep, PlantIdPath
from service.api.schemas import (
    DEFAULT_PAGE,
    MAX_PAGE,
    PLANT_ID_PATTERN,
    PlantList,
    PlantOut,
    Problem,
    StepIn,
    StepOut,
)
from service.control.hub import ControllerHub
from service.control.plant import StepReply, StepRequest

router = APIRouter(prefix="/plants", tags=["plants"])


def to_step_request(step: StepIn) -> StepRequest:
    """The controller's view of a validated step."""
    return StepRequest(
        seq=step.seq,
        episode=step.episode,
        levels=tuple(step.levels),
        supplied=step.supplied,
        terminated=step.terminated,
        truncated=step.truncated,
    )


#: The JSON text of a :class:`StepOut` with six valves: ``%d`` of each int, ``null`` or the id, and the
#: mode's name give the same text as ``json.dumps(..., separators=(",", ":"))``, at a fraction of its cost.
_REPLY_FORMAT = '{"seq":%d,"valves":[%d,%d,%d,%d,%d,%d],"policy_id":%s,"mode":"%s","flying":%s}'


#: The JSON text of the usual ``flying`` values, encoded once.
_FLYING = {name: json.dumps(name) for name in ("policy", "mpc", "closed")}


def encode_reply(reply: StepReply) -> str:
    """The JSON text of a :class:`StepOut` (written directly: this is the hot path of every step)."""
    valves = reply.valves
    if len(valves) == 6:
        policy_id = "null" if reply.policy_id is None else str(int(reply.policy_id))
        flying = _FLYING.get(reply.flying) or json.dumps(reply.flying)
        return _REPLY_FORMAT % (reply.seq, *valves, policy_id, reply.mode.value, flying)
    return json.dumps(
        {
            "seq": reply.seq,
            "valves": [int(v) for v in valves],
            "policy_id": reply.policy_id,
            "mode": reply.mode.value,
            "flying": reply.flying,
        },
        separators=(",", ":"),
    )


async def answer_step(hub: ControllerHub, plant_id: str, request: StepRequest) -> StepReply:
    """Run the controller's step for ``plant_id``.

    The step is a short CPU call (the actor's forward pass, no I/O), so it runs on the event loop rather
    than paying a threadpool hop per step (see benchmarks/bench_control_loop.py). In lockstep mode the
    step may run a whole PPO update, so it goes to the threadpool instead, where it cannot stall the
    other plants.
    """
    controller = hub.get(plant_id)
    if hub.settings.lockstep:
        return await run_in_threadpool(controller.step, request)
    return controller.step(request)


@router.post(
    "/{plant_id}/step",
    response_model=StepOut,
    responses={
        409: {"model": Problem, "description": "seq went backwards."},
        413: {"model": Problem, "description": "Body over the size limit."},
    },
)
async def step(plant_id: PlantIdPath, body: StepIn, hub: HubDep) -> Response:
    """Send a measurement and get the valve command; a repeated seq returns the same answer."""
    reply = await answer_step(hub, plant_id, to_step_request(body))
    return Response(encode_reply(reply), media_type="application/json")


@router.get("", response_model=PlantList)
def list_plants(
    hub: HubDep,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Most plants in this page.")] = DEFAULT_PAGE,
    after: Annotated[
        str | None, Query(pattern=PLANT_ID_PATTERN, description="Start after this plant id (`next_after`).")
    ] = None,
) -> PlantList:
    """List the plants the controller knows, with their state, a page at a time in plant-id order."""
    plant_ids = hub.plants()
    start = bisect.bisect_right(plant_ids, after) if after is not None else 0
    page = plant_ids[start : start + limit]
    more = start + limit < len(plant_ids)
    return PlantList(
        plants=[PlantOut.model_validate(hub.get(plant_id, create=False).snapshot()) for plant_id in page],
        total=len(plant_ids),
        next_after=page[-1] if more and page else None,
    )


@router.get(
    "/{plant_id}",
    response_model=PlantOut,
    responses={404: {"model": Problem, "description": "Unknown plant."}},
)
def get_plant(plant_id: PlantIdPath, hub: HubDep) -> PlantOut:
    """Show one plant: mode, active policy, buffer fill, ranking, fine-tuning progress, recent rewards."""
    return PlantOut.model_validate(hub.get(plant_id, create=False).snapshot())

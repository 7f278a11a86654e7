"""Plants: the control step, and what the controller knows about each plant."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import HubDep, PlantIdPath
from service.api.schemas import PlantList, PlantOut, StepIn, StepOut
from service.controller import StepRequest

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


@router.post("/{plant_id}/step", response_model=StepOut)
async def step(plant_id: PlantIdPath, body: StepIn, hub: HubDep) -> dict[str, object]:
    """Send a measurement and get the valve command; a repeated seq returns the same answer."""
    # The controller's step is a short CPU call (actor forward pass, no I/O): run it on the event loop
    # rather than pay a threadpool hop per step (see benchmarks/bench_control_loop.py).
    reply = hub.get(plant_id).step(to_step_request(body))
    return {"seq": reply.seq, "valves": reply.valves, "policy_id": reply.policy_id, "mode": reply.mode.value}


@router.get("", response_model=PlantList)
def list_plants(hub: HubDep) -> PlantList:
    """List every plant the controller knows, with its state."""
    return PlantList(
        plants=[PlantOut.model_validate(hub.get(plant_id).snapshot()) for plant_id in hub.plants()]
    )


@router.get("/{plant_id}", response_model=PlantOut)
def get_plant(plant_id: PlantIdPath, hub: HubDep) -> PlantOut:
    """Show one plant: mode, active policy, buffer fill, ranking, fine-tuning progress, recent rewards."""
    return PlantOut.model_validate(hub.get(plant_id, create=False).snapshot())

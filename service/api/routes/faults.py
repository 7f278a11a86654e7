"""Fault-diagnosis events: each starts (at most) one adaptation of the plant's controller."""

from __future__ import annotations

from fastapi import APIRouter, status

from service.api.deps import HubDep, PlantIdPath
from service.api.schemas import FaultAccepted, FaultIn, Problem
from simulator.faults import parse_fault

router = APIRouter(prefix="/plants", tags=["faults"])


@router.post(
    "/{plant_id}/faults",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=FaultAccepted,
    responses={
        404: {"model": Problem, "description": "Unknown plant (send a step first)."},
        413: {"model": Problem, "description": "Body over the size limit."},
    },
)
def report_fault(plant_id: PlantIdPath, body: FaultIn, hub: HubDep) -> FaultAccepted:
    """Report a diagnosed (or unknown) fault; the same event_id returns the same adaptation."""
    controller = hub.get(plant_id, create=False)
    diagnosis = None
    if body.diagnosis is not None:
        diagnosis = body.diagnosis.model_dump()
        parse_fault(diagnosis)  # the catalogue's own range checks (FaultSpecError names the field -> 422)
    adaptation_id = controller.fault_event(body.event_id, diagnosis)
    return FaultAccepted(plant_id=plant_id, event_id=body.event_id, adaptation_id=adaptation_id)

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
    """Report a diagnosed (or unknown) fault; the same event_id returns the same adaptation.

    The diagnosis takes the forms a fault takes: one component ``{kind, tanks, magnitude}``,
    ``{"components": [...]}`` or a list of components (several are recorded as ``{"components": [...]}``).
    """
    controller = hub.get(plant_id, create=False)
    diagnosis = body.diagnosis_spec()
    if diagnosis is not None:
        parse_fault(diagnosis)  # the catalogue's own range checks (FaultSpecError names the field -> 422)
    adaptation_id = controller.fault_event(body.event_id, diagnosis)
    return FaultAccepted(plant_id=plant_id, event_id=body.event_id, adaptation_id=adaptation_id)

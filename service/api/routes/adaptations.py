"""Adaptations: what the controller did about each fault event."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query

from service.api.deps import StoreDep
from service.api.schemas import (
    DEFAULT_PAGE,
    MAX_ID,
    MAX_PAGE,
    PLANT_ID_PATTERN,
    AdaptationList,
    AdaptationOut,
    Problem,
)

router = APIRouter(prefix="/adaptations", tags=["adaptations"])


@router.get("", response_model=AdaptationList)
def list_adaptations(
    store: StoreDep,
    plant_id: Annotated[str | None, Query(pattern=PLANT_ID_PATTERN)] = None,
    status: Annotated[str | None, Query(max_length=16)] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Most adaptations in a page.")] = DEFAULT_PAGE,
    after_id: Annotated[
        int | None, Query(ge=0, le=MAX_ID, description="Start after this id (`next_after_id`).")
    ] = None,
) -> AdaptationList:
    """List adaptations, optionally of one plant or in one state, oldest first."""
    records = store.list_adaptations(plant_id=plant_id, status=status, after_id=after_id, limit=limit + 1)
    page = records[:limit]
    return AdaptationList(
        adaptations=[AdaptationOut.model_validate(record) for record in page],
        next_after_id=page[-1].id if len(records) > limit else None,
    )


@router.get(
    "/{adaptation_id}",
    response_model=AdaptationOut,
    responses={404: {"model": Problem, "description": "No such id."}},
)
def get_adaptation(adaptation_id: Annotated[int, Path(ge=1, le=MAX_ID)], store: StoreDep) -> AdaptationOut:
    """Show one adaptation: scores of every candidate, the choice, the fine-tuning curve, the outcome."""
    return AdaptationOut.model_validate(store.get_adaptation(adaptation_id))

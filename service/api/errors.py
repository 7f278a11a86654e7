"""Mapping of the domain's errors to HTTP answers that name the field at fault.

Field errors use FastAPI's validation shape, ``{"detail": [{"loc": [...], "msg": ..., "type": ...}]}``,
so a client handles a 409 on ``seq`` the same way it handles a 422 on ``levels``. Nothing here keeps any
state: after any of these answers the plant's next valid step works.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from library_store.errors import (
    AdaptationNotFoundError,
    ArtifactIntegrityError,
    ArtifactValidationError,
    FaultSpecInvalidError,
    PolicyNotFoundError,
)
from service.control.outbox import TRANSIENT_DB_ERRORS
from service.control.plant import PlantLimitError, SeqOutOfOrderError, UnknownPlantError
from simulator.faults import FaultSpecError

logger = logging.getLogger(__name__)


def field_problem(loc: list[str | int], msg: str, kind: str) -> dict[str, Any]:
    """A body naming one field, in FastAPI's validation-error shape."""
    return {"detail": [{"loc": loc, "msg": msg, "type": kind}]}


async def _invalid_request(_: Request, exc: Exception) -> JSONResponse:
    # FastAPI's own handler echoes each offending input, which fails to serialise for NaN/infinity (a 500)
    # and repeats oversize payloads: answer with where, what and why only.
    assert isinstance(exc, RequestValidationError)
    detail = [
        {"loc": list(error.get("loc", ())), "msg": str(error.get("msg")), "type": str(error.get("type"))}
        for error in exc.errors()
    ]
    return JSONResponse({"detail": detail}, status.HTTP_422_UNPROCESSABLE_CONTENT)


async def _seq_out_of_order(_: Request, exc: Exception) -> JSONResponse:
    return JSONResponse(
        field_problem(["body", "seq"], str(exc), "seq_out_of_order"), status.HTTP_409_CONFLICT
    )


async def _plant_limit(_: Request, exc: Exception) -> JSONResponse:
    return JSONResponse({"detail": str(exc)}, status.HTTP_409_CONFLICT)


async def _not_found(_: Request, exc: Exception) -> JSONResponse:
    return JSONResponse({"detail": str(exc)}, status.HTTP_404_NOT_FOUND)


async def _fault_spec(_: Request, exc: Exception) -> JSONResponse:
    field = getattr(exc, "field", None) or "diagnosis"
    loc: list[str | int] = ["body", "diagnosis", field] if field != "diagnosis" else ["body", "diagnosis"]
    return JSONResponse(field_problem(loc, str(exc), "fault_spec"), status.HTTP_422_UNPROCESSABLE_CONTENT)


async def _artifact_invalid(_: Request, exc: Exception) -> JSONResponse:
    return JSONResponse(
        field_problem(["body"], str(exc), "artifact_invalid"), status.HTTP_422_UNPROCESSABLE_CONTENT
    )


async def _artifact_integrity(_: Request, exc: Exception) -> JSONResponse:
    # A stored artifact whose bytes no longer match their sha256: the server's data is at fault.
    logger.error("artifact integrity check failed: %s", exc)
    return JSONResponse({"detail": str(exc)}, status.HTTP_500_INTERNAL_SERVER_ERROR)


async def _database_unreachable(_: Request, exc: Exception) -> JSONResponse:
    # Library reads and uploads need the database; control does not (the controller goes on from memory).
    logger.warning("library request failed, database unreachable: %s", type(exc).__name__)
    return JSONResponse(
        {"detail": "the policy library database is unreachable; retry later (control goes on)"},
        status.HTTP_503_SERVICE_UNAVAILABLE,
        headers={"Retry-After": "5"},
    )


def install_error_handlers(app: FastAPI) -> None:
    """Register the domain-error handlers on ``app``."""
    app.add_exception_handler(RequestValidationError, _invalid_request)
    app.add_exception_handler(SeqOutOfOrderError, _seq_out_of_order)
    app.add_exception_handler(UnknownPlantError, _not_found)
    app.add_exception_handler(PlantLimitError, _plant_limit)
    app.add_exception_handler(PolicyNotFoundError, _not_found)
    app.add_exception_handler(AdaptationNotFoundError, _not_found)
    app.add_exception_handler(FaultSpecError, _fault_spec)
    app.add_exception_handler(FaultSpecInvalidError, _fault_spec)
    app.add_exception_handler(ArtifactValidationError, _artifact_invalid)
    app.add_exception_handler(ArtifactIntegrityError, _artifact_integrity)
    for error in TRANSIENT_DB_ERRORS:
        if issubclass(error, Exception):
            app.add_exception_handler(error, _database_unreachable)

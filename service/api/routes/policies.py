"""The policy library: list, inspect, download and upload SB3 PPO policies."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool

from library_store.models import PolicyStatus
from service.api.deps import StoreDep
from service.api.schemas import DEFAULT_PAGE, MAX_ID, MAX_PAGE, PolicyList, PolicyOut, Problem
from simulator.faults import FaultSpecError, parse_fault

router = APIRouter(prefix="/policies", tags=["policies"])

PolicyId = Annotated[int, Path(ge=1, le=MAX_ID, description="The policy's library id.")]


@router.get("", response_model=PolicyList)
def list_policies(
    store: StoreDep,
    fault_key: Annotated[str | None, Query(max_length=512)] = None,
    category: Annotated[str | None, Query(max_length=64)] = None,
    status: PolicyStatus | None = None,
    parent_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Most policies in this page.")] = DEFAULT_PAGE,
    after_id: Annotated[
        int | None, Query(ge=0, le=MAX_ID, description="Start after this policy id (`next_after_id`).")
    ] = None,
) -> PolicyList:
    """List the library's policies, optionally filtered by fault, category, status or parent; oldest first."""
    records = store.list_policies(
        fault_key=fault_key, category=category, status=status, parent_id=parent_id, after_id=after_id,
        limit=limit + 1,
    )
    page = records[:limit]
    return PolicyList(
        policies=[PolicyOut.model_validate(record) for record in page],
        next_after_id=page[-1].id if len(records) > limit else None,
    )


#: The multipart form of an upload (what OpenAPI client generators handle): the zip and the same fields.
_FORM_SCHEMA = {
    "type": "object",
    "required": ["file"],
    "properties": {
        "file": {"type": "string", "format": "binary", "description": "The SB3 PPO zip."},
        "name": {"type": "string", "description": "Policy name (or the `name` query parameter)."},
        "fault": {"type": "string", "description": "Fault: catalogue name or JSON spec (or the query)."},
        "parent_id": {"type": "integer", "minimum": 1, "description": "Parent policy (or the query)."},
    },
}
_MULTIPART = "multipart/form-data"


def _unprocessable(loc: list[str | int], message: str, kind: str) -> HTTPException:
    return HTTPException(422, detail=[{"loc": loc, "msg": message, "type": kind}])


async def _form_upload(request: Request) -> tuple[bytes, dict[str, str]]:
    """The zip and the text fields of a multipart upload; 422 when the ``file`` part is missing."""
    form = await request.form()
    try:
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            message = "a multipart upload needs the zip as its 'file' part"
            raise _unprocessable(["body", "file"], message, "missing")
        artifact = await upload.read()
        fields = {key: value for key, value in form.items() if key != "file" and isinstance(value, str)}
    finally:
        await form.close()
    return artifact, fields


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=PolicyOut,
    responses={
        404: {"model": Problem, "description": "parent_id names no policy."},
        413: {"model": Problem, "description": "Upload over the size limit."},
        422: {"model": Problem, "description": "Not an SB3 PPO zip for FuelTanks-v0, or a bad fault."},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "The SB3 PPO zip (as written by `model.save`): the raw body, or a multipart form.",
            "content": {
                "application/zip": {"schema": {"type": "string", "format": "binary"}},
                _MULTIPART: {"schema": _FORM_SCHEMA},
            },
        }
    },
)
async def upload_policy(
    request: Request,
    store: StoreDep,
    name: Annotated[
        str | None,
        Query(min_length=1, max_length=200, description="Policy name (versions count up); required here "
              "or as a form field."),
    ] = None,
    fault: Annotated[
        str | None,
        Query(max_length=4096, description="Fault it was trained for: catalogue name or JSON spec."),
    ] = None,
    parent_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
) -> PolicyOut:
    """Upload an SB3 PPO zip with its fault; the library validates it before it becomes a candidate."""
    if request.headers.get("content-type", "").startswith(_MULTIPART):
        artifact, fields = await _form_upload(request)
        name = name or fields.get("name")
        fault = fault if fault is not None else fields.get("fault")
        if parent_id is None and fields.get("parent_id"):
            try:
                parent_id = int(fields["parent_id"])
            except ValueError:
                message = "parent_id must be an integer"
                raise _unprocessable(["body", "parent_id"], message, "int_parsing") from None
    else:
        artifact = await request.body()
    if not name or len(name) > 200:
        raise _unprocessable(["query", "name"], "a policy name of 1-200 characters is required", "missing")
    try:
        fault_spec = parse_fault(fault) if fault is not None else None
    except FaultSpecError as exc:
        loc = ["query", "fault", *([exc.field] if getattr(exc, "field", None) else [])]
        raise _unprocessable(loc, str(exc), "fault_spec") from exc
    record = await run_in_threadpool(
        store.add_policy, artifact, name=name, fault=fault_spec, parent_id=parent_id
    )
    return PolicyOut.model_validate(record)


@router.get(
    "/{policy_id}",
    response_model=PolicyOut,
    responses={404: {"model": Problem, "description": "No such id."}},
)
def get_policy(policy_id: PolicyId, store: StoreDep) -> PolicyOut:
    """Show one policy's metadata: fault, lineage, hyperparameters, versions, sha256."""
    return PolicyOut.model_validate(store.get_policy(policy_id))


@router.get(
    "/{policy_id}/artifact",
    response_class=Response,
    responses={
        200: {"content": {"application/zip": {}}, "description": "The SB3 zip."},
        404: {"model": Problem, "description": "No such id."},
    },
)
def get_artifact(policy_id: PolicyId, store: StoreDep) -> Response:
    """Download the policy's SB3 zip (its sha256 is checked first)."""
    artifact = store.load_artifact(policy_id)
    return Response(
        artifact,
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="policy-{policy_id}.zip"'},
    )

"""``ftc identify``: fault identification on a telemetry CSV, for engineers offline.

``ftc identify --telemetry run.csv [--from-step A --to-step B] [--diagnosis JSON] [--plant-id ID]
[--sensor-noise S] [--json]`` rebuilds the plant's transitions from the CSV that ``ftc simulate`` wrote
(:func:`simulator.telemetry.read_transitions`; the levels as the sensors read them), runs
:func:`service.reuse.identification.identify` on them and prints the identified fault, the uncertainty
of each parameter, the parameters the data did not excite, the fit residuals and whether the fault
family explains the data.

Steps are run steps, ``A`` inclusive and ``B`` exclusive (``--from-step 60 --to-step 560`` is 500
transitions). ``--diagnosis`` takes any fault form ``--fault`` takes (catalogue index or name, a JSON
``{kind, tanks, magnitude}``, a list of them, or ``{"components": [...]}``) and, as scenario files do, a
catalogue fault in words (``"leak in tank 0"``). ``--json`` prints one object::

    {"fault": {"components": [...]}, "uncertainty": {...}, "unidentified": [...], "residuals": {...},
     "explained": true, "diagnosis_agrees": null}

whose ``fault`` is in the form ``--fault`` and the controller's API accept; non-finite numbers are null.
Bad input (a missing or malformed file, a bad diagnosis, an unknown plant, an empty step range) is one
line on stderr and exit code 2.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from simulator.faults import Fault, FaultSpecError
from simulator.scenario import resolve_fault
from simulator.telemetry import TelemetryError, Transitions, read_transitions

if TYPE_CHECKING:
    from service.reuse.identification import Identification

#: The keys of ``--json``'s object, in order.
JSON_KEYS = ("fault", "uncertainty", "unidentified", "residuals", "explained", "diagnosis_agrees")


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _finite(value: Any) -> Any:
    """``value`` with non-finite floats as None, numpy scalars as Python numbers (JSON-ready)."""
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def identification_json(result: Identification) -> dict[str, Any]:
    """The ``--json`` object of an identification (keys :data:`JSON_KEYS`)."""
    record = result.to_dict()
    record["fault"] = {"components": [c.to_dict() for c in result.fault.components]}
    return {key: _finite(record[key]) for key in JSON_KEYS}


def _number(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.4g}"


def format_identification(result: Identification, transitions: Transitions) -> str:
    """The human table: the fault, the verdicts, the residuals and each parameter's estimate."""
    steps = transitions.steps
    lines = [
        f"plant {transitions.plant_id}: steps {int(steps[0])}-{int(steps[-1])} ({len(transitions)} "
        f"transitions), sensor noise {result.sensor_noise:g} m",
        f"identified fault: {result.fault.describe()} ({result.fault.key})",
        f"explained by the fault family: {'yes' if result.explained else 'NO (data outside the family)'}",
    ]
    if result.diagnosis is not None:
        agrees = {True: "agrees with the data", False: "CONTRADICTED by the data", None: "-"}
        lines.append(f"diagnosis {result.diagnosis.describe()}: {agrees[result.diagnosis_agrees]}")
    lines.append(
        "residuals (RMS, m): " + ", ".join(f"{k} {_number(v)}" for k, v in result.residuals.items())
    )
    unidentified = set(result.unidentified)
    header = ("parameter", "estimate", "1-sigma", "")
    rows = [
        (name, _number(value), _number(result.uncertainty.get(name)), "unidentified" if name in unidentified
         else "")
        for name, value in result.estimate.items()
    ]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines.append("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)).rstrip())
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join(lines)


def _diagnosis(text: str | None) -> Fault | None:
    if text is None:
        return None
    try:
        fault = resolve_fault(int(text) if text.strip().isdigit() else text)
    except FaultSpecError as exc:
        raise _fail(f"--diagnosis: {exc}") from None
    if fault.is_nominal:
        raise _fail("--diagnosis: names no fault component (leave --diagnosis out for no diagnosis)")
    return fault


def identify_command(
    telemetry: Annotated[Path, typer.Option(help="Telemetry CSV written by `ftc simulate --telemetry`.")],
    from_step: Annotated[int | None, typer.Option(help="First run step to use (inclusive).")] = None,
    to_step: Annotated[int | None, typer.Option(help="Run step to stop before (exclusive).")] = None,
    diagnosis: Annotated[
        str | None, typer.Option(help="The diagnosed fault, in any form --fault takes (JSON, name, index).")
    ] = None,
    plant_id: Annotated[
        str | None, typer.Option(help="The plant to read (needed when the CSV holds several).")
    ] = None,
    sensor_noise: Annotated[
        float | None, typer.Option(min=0.0, help="Std of the level sensors (m) the identification assumes.")
    ] = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Identify the fault's parameters from a telemetry CSV."""
    diagnosed = _diagnosis(diagnosis)
    try:
        transitions = read_transitions(telemetry, plant_id=plant_id, from_step=from_step, to_step=to_step)
    except TelemetryError as exc:
        raise _fail(str(exc)) from None

    import numpy as np

    from service.reuse.buffer import TransitionBuffer
    from service.reuse.identification import IdentificationSettings, identify

    buffer = TransitionBuffer.from_arrays(
        transitions.levels,
        transitions.valves,
        transitions.rewards,
        transitions.next_levels,
        transitions.dones,
        log_probs=np.zeros(len(transitions)),
        supplied=transitions.supplied,
    )
    settings = IdentificationSettings() if sensor_noise is None else IdentificationSettings(sensor_noise)
    try:
        result = identify(buffer, diagnosed, settings)
    except ValueError as exc:
        raise _fail(str(exc)) from None
    if json_output:
        typer.echo(json.dumps(identification_json(result)))
    else:
        typer.echo(format_identification(result, transitions))


def register(app: typer.Typer) -> None:
    """Add the ``identify`` command to the ``ftc`` app."""
    app.command("identify")(identify_command)

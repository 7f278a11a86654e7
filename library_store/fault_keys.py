"""Faults as the library stores them: a canonical dict and key, taken from :mod:`simulator.faults`.

Equal faults (whatever the order of their components or tanks) get equal keys, so a fault is one row and
policies can be filtered by it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from library_store.errors import FaultSpecInvalidError


@dataclass(frozen=True)
class CanonicalFault:
    """What the ``faults`` table holds for one fault."""

    key: str
    name: str
    category: str | None
    spec: dict[str, Any]


def _from_fault_object(fault: Any) -> CanonicalFault:
    return CanonicalFault(
        key=str(fault.key),
        name=str(getattr(fault, "name", fault.key)),
        category=getattr(fault, "category", None),
        spec=fault.to_dict(),
    )


def canonical_fault(spec: Any) -> CanonicalFault | None:
    """The canonical form of ``spec`` (anything ``simulator.faults.parse_fault`` accepts), or ``None``.

    :raises FaultSpecInvalidError: when the simulator rejects the spec (its message is kept).
    """
    if spec is None:
        return None
    if hasattr(spec, "to_dict") and hasattr(spec, "key"):
        return _from_fault_object(spec)
    from simulator.faults import parse_fault

    try:
        return _from_fault_object(parse_fault(spec))
    except ValueError as exc:  # simulator.faults.FaultSpecError is a ValueError
        raise FaultSpecInvalidError(f"invalid fault {spec!r}: {exc}") from exc

"""Faults: the catalogue as data, user descriptions, canonical keys and clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from simulator.faults import CATALOGUE, CATEGORIES, Fault, FaultSpecError, parse_fault, random_fault
from simulator.plant import NOMINAL_PARAMS


def test_catalogue_holds_the_papers_seventeen_faults() -> None:
    assert [f.index for f in CATALOGUE] == list(range(17))
    assert CATEGORIES == {
        "nominal": [0], "valves25": [1, 2, 3, 4], "valves50": [5, 6, 7, 8],
        "leaks": [9, 10, 11, 12], "pumps": [13, 14, 15, 16],
    }
    assert CATALOGUE[0].apply() == NOMINAL_PARAMS
    assert CATALOGUE[6].apply().vmin.tolist() == [0, 0, 0.5, 0, 0.5, 0]
    assert CATALOGUE[12].apply().leak.tolist() == [0, 0, 0, 0, 0, 0.005]
    assert np.allclose(CATALOGUE[15].apply().pump, [0.01, 0.01, 0.001, 0.001, 0.01, 0.01])
    assert len({f.key for f in CATALOGUE}) == 17 and len({f.name for f in CATALOGUE}) == 17


@pytest.mark.parametrize(
    "spec",
    [
        9,
        "leaks-1",
        "9",
        {"kind": "leak", "tanks": [0], "magnitude": 0.005},
        [{"kind": "leak", "tanks": [0], "magnitude": 0.005}],
        {"components": [{"kind": "leak", "tanks": [0], "magnitude": 0.005}]},
        '{"kind": "leak", "tanks": [0], "magnitude": 0.005}',
        CATALOGUE[9],
    ],
)
def test_every_accepted_form_resolves_to_the_catalogue_entry(spec: object) -> None:
    assert parse_fault(spec) is CATALOGUE[9]


def test_composite_faults_have_order_independent_keys() -> None:
    a = parse_fault([
        {"kind": "valve_stuck", "tanks": [4, 1], "magnitude": 0.3},
        {"kind": "leak", "tanks": [2], "magnitude": 0.02},
    ])
    b = parse_fault([
        {"kind": "leak", "tanks": [2], "magnitude": 0.02},
        {"kind": "valve_stuck", "tanks": [1], "magnitude": 0.3},
        {"kind": "valve_stuck", "tanks": [4], "magnitude": 0.3},
    ])
    assert a.key == b.key and a.category == "custom" and a.index is None
    params = a.apply()
    assert params.vmin.tolist() == [0, 0.3, 0, 0, 0.3, 0] and params.leak[2] == 0.02
    assert parse_fault(a.to_dict()).key == a.key
    assert parse_fault(json.dumps(a.to_dict())).key == a.key
    assert parse_fault(None) is CATALOGUE[0]


@pytest.mark.parametrize(
    ("spec", "field", "allowed"),
    [
        ({"kind": "crack", "tanks": [0], "magnitude": 0.1}, "kind", "valve_stuck, leak, pump"),
        ({"kind": "leak", "tanks": [6], "magnitude": 0.01}, "tanks", "0-5"),
        ({"kind": "leak", "tanks": [-1], "magnitude": 0.01}, "tanks", "0-5"),
        ({"kind": "leak", "tanks": [], "magnitude": 0.01}, "tanks", "0-5"),
        ({"kind": "leak", "tanks": "0", "magnitude": 0.01}, "tanks", "0-5"),
        ({"kind": "leak", "tanks": [0], "magnitude": 0.5}, "magnitude", "(0, 0.1]"),
        ({"kind": "leak", "tanks": [0], "magnitude": 0.0}, "magnitude", "(0, 0.1]"),
        ({"kind": "pump", "tanks": [0], "magnitude": 1.5}, "magnitude", "[0, 1]"),
        ({"kind": "valve_stuck", "tanks": [0], "magnitude": "a lot"}, "magnitude", "[0, 1]"),
        ({"kind": "valve_stuck", "tanks": [0], "magnitude": float("nan")}, "magnitude", "[0, 1]"),
        ({"kind": "leak", "tanks": [0]}, "magnitude", "number"),
        ({"kind": "leak", "tanks": [0], "magnitude": 0.01, "size": 2}, "components",
         "kind, tanks, magnitude"),
        ([{"kind": "leak", "tanks": [0], "magnitude": 0.01},
          {"kind": "leak", "tanks": [0], "magnitude": 0.02}],
         "components", "at most once"),
        (17, "index", "0-16"),
        ("leaks-9", "fault", "leaks-1"),
        (True, "fault", "catalogue index"),
        (3.5, "fault", "catalogue index"),
    ],
)
def test_bad_descriptions_name_the_field_and_the_allowed_values(
    spec: object, field: str, allowed: str
) -> None:
    with pytest.raises(FaultSpecError) as caught:
        parse_fault(spec)
    assert caught.value.field == field
    assert allowed in caught.value.allowed
    assert field in str(caught.value) and allowed in str(caught.value)
    assert isinstance(caught.value, ValueError)


def test_fault_objects_are_plain_data() -> None:
    fault = parse_fault({"kind": "pump", "tanks": [2, 3], "magnitude": 0.1})
    assert fault is CATALOGUE[15] and isinstance(fault, Fault)
    assert fault.to_dict()["components"] == [{"kind": "pump", "tanks": [2, 3], "magnitude": 0.1}]
    assert "pump of tanks 2 and 3 at 10 %" in fault.describe()


def test_random_fault_is_seeded_composite_and_within_its_ranges() -> None:
    from simulator.faults import RANDOM_FAULT_RANGES, random_fault

    faults = [random_fault(np.random.default_rng(seed)) for seed in range(200)]
    assert [f.key for f in faults[:20]] == [random_fault(np.random.default_rng(s)).key for s in range(20)]
    assert len({f.key for f in faults}) > 190
    counts = set()
    for fault in faults:
        assert parse_fault(fault.to_dict()) == fault
        tanks_per_kind: dict[str, list[int]] = {}
        for c in fault.components:
            low, high = RANDOM_FAULT_RANGES[c.kind]
            assert low <= c.magnitude <= high
            tanks_per_kind.setdefault(c.kind, []).extend(c.tanks)
        assert all(len(t) == len(set(t)) for t in tanks_per_kind.values())
        counts.add(len(fault.components))
    assert counts <= {1, 2, 3} and {1, 3} <= counts  # merged equal magnitudes aside, 1-3 components
    kinds = {c.kind for f in faults for c in f.components}
    assert kinds == {"valve_stuck", "leak", "pump"}
    single = [random_fault(np.random.default_rng(s), components=(1, 1)) for s in range(30)]
    assert all(len(f.components) == 1 for f in single)
    with pytest.raises(ValueError, match="components"):
        random_fault(np.random.default_rng(0), components=(0, 2))


def test_a_fault_key_parses_back_to_the_fault() -> None:
    """Experiments name composite targets by their key (a file-safe string): it must round-trip."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        fault = random_fault(rng)
        assert parse_fault(fault.key).components == fault.components
    assert parse_fault(CATALOGUE[5].key) is CATALOGUE[5]
    assert parse_fault("leak[0]@2e-05").components[0].magnitude == 2e-05
    with pytest.raises(FaultSpecError, match="tanks"):
        parse_fault("leak[9]@0.005")
    with pytest.raises(FaultSpecError):
        parse_fault("leak[0]@")

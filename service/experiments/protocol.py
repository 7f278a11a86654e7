"""The paper's experimental protocols as data: which target faults, and which library for each.

- single-mode: within a category, leave one fault out as the target; the library is the other faults of
  that category. Four trials per category (valves25, valves50, leaks, pumps).
- novel: the target's category is absent from the library; the library is every catalogue fault of the
  *other* fault categories among those in the run (the paper's "the library is another category",
  taken as the union of the other categories so that one F-matrix serves every such library).

- composite: random composite targets from the seeded generator (:func:`composite_targets`); the library
  is the whole catalogue. Category "composite".
- mismatch: the novel split's trials, but the twin's identification is restricted to a family that
  lacks the target's fault kinds (:attr:`Trial.identify_kinds`): what happens when the twin is wrong.
- custom: targets from a JSON list of fault descriptions (:func:`custom_targets`); the library is the
  whole catalogue (the target itself left out when it is a catalogue fault). Category "custom".

Targets outside the catalogue are named by their :attr:`~simulator.faults.Fault.key` (which parses
back to the fault and is a valid file name), so every run of them is cached like a catalogue run.

The extant nominal policy is always a candidate on top of the library (it is what controls the plant
when the fault happens), so it is not listed in ``Trial.library``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SPLITS = ("single-mode", "novel", "composite", "mismatch", "custom")
#: Seed of the composite split's generator (target i is drawn from ``[COMPOSITE_SEED, i]``).
COMPOSITE_SEED = 2021
#: Targets of the composite split by default.
COMPOSITE_TARGETS = 20
#: The fault family's kinds (spec/plant.md), what identification searches by default.
FAMILY = ("valve_stuck", "leak", "pump")
DEFAULT_CATEGORIES = ("valves25", "valves50", "leaks", "pumps")
EXTANT = "nominal"


@dataclass(frozen=True)
class Trial:
    """One target fault with the library the selector may choose from."""

    split: str
    category: str
    target: str
    library: tuple[str, ...]
    identify_kinds: tuple[str, ...] = FAMILY

    @property
    def mismatched(self) -> bool:
        """Whether the twin's identification is restricted to less than the whole family."""
        return tuple(self.identify_kinds) != FAMILY

    @property
    def candidates(self) -> tuple[str, ...]:
        """The extant policy first, then the library: what a scorer ranks."""
        return (EXTANT, *self.library)


def catalogue_categories() -> dict[str, list[str]]:
    """Fault names per category from the simulator's catalogue (nominal left out)."""
    from simulator.faults import CATALOGUE, CATEGORIES

    return {
        category: [CATALOGUE[i].name for i in indices]
        for category, indices in CATEGORIES.items()
        if category != "nominal"
    }


def composite_targets(count: int = COMPOSITE_TARGETS, seed: int = COMPOSITE_SEED) -> list[str]:
    """The keys of ``count`` random composite faults (:func:`simulator.faults.random_fault`, target i
    drawn from ``numpy.random.default_rng([seed, i])``, so a longer list extends a shorter one)."""
    import numpy as np

    from simulator.faults import random_fault

    if count < 1:
        raise ValueError(f"the composite split needs at least one target, got {count}")
    return [random_fault(np.random.default_rng([seed, i])).key for i in range(count)]


def custom_targets(source: Path | str | Sequence[Any]) -> list[str]:
    """Target names from a JSON list of fault descriptions (a file path, or the parsed list).

    Each entry is anything :func:`~simulator.faults.parse_fault` takes; a catalogue fault keeps its
    name, any other is named by its key.

    :raises ValueError: naming the file or the entry at fault (and why)
    """
    from simulator.faults import FaultSpecError, parse_fault

    if isinstance(source, Path | str):
        try:
            entries = json.loads(Path(source).read_text())
        except OSError as exc:
            raise ValueError(f"cannot read the targets file {source}: {exc.strerror or exc}") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"the targets file {source} is not JSON: {exc}") from None
    else:
        entries = source
    if not isinstance(entries, list) or not entries:
        raise ValueError("the targets file must hold a non-empty JSON list of fault descriptions")
    names: list[str] = []
    for i, entry in enumerate(entries):
        try:
            fault = parse_fault(entry)
        except FaultSpecError as exc:
            raise ValueError(f"target {i} of the targets file: {exc}") from None
        if fault.is_nominal:
            raise ValueError(f"target {i} of the targets file is the nominal plant (no fault)")
        name = fault.name if fault.index is not None else fault.key
        if name not in names:
            names.append(name)
    return names


def _kinds_of(name: str) -> set[str]:
    from simulator.faults import parse_fault

    return {component.kind for component in parse_fault(name).components}


def make_trials(
    split: str,
    categories: Sequence[str] = DEFAULT_CATEGORIES,
    faults_by_category: Mapping[str, Sequence[str]] | None = None,
    targets: Sequence[str] | None = None,
    extra_targets: Sequence[str] | None = None,
) -> list[Trial]:
    """The trials of one split.

    :param split: one of :data:`SPLITS`.
    :param categories: the fault categories in the run (targets and, for novel, library sources; the
        library of composite and custom trials is every fault of these categories).
    :param faults_by_category: fault names per category; default: the simulator's catalogue.
    :param targets: restrict the catalogue targets to these fault names (a reduced run); default: all.
    :param extra_targets: the composite and custom splits' targets (default for composite:
        :func:`composite_targets`; custom needs them)
    :raises ValueError: on an unknown split, category or target name.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    table = dict(faults_by_category) if faults_by_category is not None else catalogue_categories()
    if split in ("composite", "custom"):
        return _generated_trials(split, categories, table, extra_targets)
    unknown = [c for c in categories if c not in table]
    if unknown:
        raise ValueError(f"unknown categories {unknown}; known: {sorted(table)}")
    if targets is not None:
        known = {name for c in categories for name in table[c]}
        missing = [t for t in targets if t not in known]
        if missing:
            raise ValueError(f"targets {missing} are not faults of the categories {list(categories)}")
    trials: list[Trial] = []
    for category in categories:
        for target in table[category]:
            if targets is not None and target not in targets:
                continue
            if split == "single-mode":
                library = tuple(name for name in table[category] if name != target)
            else:
                library = tuple(name for other in categories if other != category for name in table[other])
            kinds = FAMILY
            if split == "mismatch":  # the family without the target's kinds: the twin cannot be right
                kinds = tuple(kind for kind in FAMILY if kind not in _kinds_of(target))
            trials.append(Trial(split=split, category=category, target=target, library=library,
                                identify_kinds=kinds))
    return trials


def _generated_trials(split: str, categories: Sequence[str], table: Mapping[str, Sequence[str]],
                      extra_targets: Sequence[str] | None) -> list[Trial]:
    """Composite and custom trials: the library is every fault of the categories but the target."""
    unknown = [c for c in categories if c not in table]
    if unknown:
        raise ValueError(f"unknown categories {unknown}; known: {sorted(table)}")
    if extra_targets is None:
        if split == "custom":
            raise ValueError("the custom split needs its targets (ftc experiment custom --targets-file F)")
        extra_targets = composite_targets()
    everything = tuple(name for c in categories for name in table[c])
    return [Trial(split=split, category=split, target=target,
                  library=tuple(name for name in everything if name != target))
            for target in extra_targets]

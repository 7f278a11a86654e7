"""The paper's experimental protocols as data: which target faults, and which library for each.

- single-mode: within a category, leave one fault out as the target; the library is the other faults of
  that category. Four trials per category (valves25, valves50, leaks, pumps).
- novel: the target's category is absent from the library; the library is every catalogue fault of the
  *other* fault categories among those in the run (the paper's "the library is another category",
  taken as the union of the other categories so that one F-matrix serves every such library).

The extant nominal policy is always a candidate on top of the library (it is what controls the plant
when the fault happens), so it is not listed in ``Trial.library``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

SPLITS = ("single-mode", "novel")
DEFAULT_CATEGORIES = ("valves25", "valves50", "leaks", "pumps")
EXTANT = "nominal"


@dataclass(frozen=True)
class Trial:
    """One target fault with the library the selector may choose from."""

    split: str
    category: str
    target: str
    library: tuple[str, ...]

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


def make_trials(
    split: str,
    categories: Sequence[str] = DEFAULT_CATEGORIES,
    faults_by_category: Mapping[str, Sequence[str]] | None = None,
    targets: Sequence[str] | None = None,
) -> list[Trial]:
    """The trials of one split.

    :param split: "single-mode" or "novel".
    :param categories: the fault categories in the run (targets and, for novel, library sources).
    :param faults_by_category: fault names per category; default: the simulator's catalogue.
    :param targets: restrict the targets to these fault names (a reduced run); default: all.
    :raises ValueError: on an unknown split, category or target name.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    table = dict(faults_by_category) if faults_by_category is not None else catalogue_categories()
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
            trials.append(Trial(split=split, category=category, target=target, library=library))
    return trials

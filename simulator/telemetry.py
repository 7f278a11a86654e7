"""Telemetry of a simulator run: one CSV row per plant step, and the end-of-run figure.

The CSV is written as the run goes (a crash leaves every step so far on disk) and holds what an engineer
looks at afterwards: the post-step tank levels, the valves applied, the reward and its components (from
:mod:`simulator.reward` through the environment's ``info``), the controller's mode and policy id, whether
a fault was active and whether the step used the safe fallback because the controller did not answer.

The figure shows, per plant, the tank levels and the reward over the run, with the fault's injection and
diagnosis marked and the controller's modes shaded.
"""

from __future__ import annotations

import csv
import threading
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from simulator.plant import N_TANKS

COMPONENTS = ("centre", "activity", "spread", "level", "deficit")
FALLBACK_MODE = "fallback"

MODE_COLOURS = {
    "nominal": "#d9f2d9",
    "buffering": "#fff2b3",
    "ranking": "#ffd9b3",
    "adapting": "#cce0ff",
    FALLBACK_MODE: "#e0e0e0",
}


@dataclass(frozen=True)
class StepRecord:
    """One plant step as the simulator saw it.

    ``levels`` are after the step; ``valves`` were applied during it; ``mode`` and ``policy_id`` are what
    the controller reported with those valves (``fallback`` when it did not answer in time).
    """

    plant_id: str
    step: int
    episode: int
    t: int
    levels: tuple[float, ...]
    valves: tuple[int, ...]
    reward: float
    components: dict[str, float]
    supplied: float
    terminated: bool
    truncated: bool
    mode: str
    policy_id: int | None
    fault: str
    fault_active: bool
    diagnosed: bool
    fallback: bool
    latency_ms: float | None


def csv_columns() -> list[str]:
    """The CSV header, in order."""
    columns = ["plant_id", "step", "episode", "t"]
    columns += [f"level_{i}" for i in range(N_TANKS)]
    columns += [f"valve_{i}" for i in range(N_TANKS)]
    columns += ["reward", *COMPONENTS]
    columns += [name for name in (f.name for f in fields(StepRecord)) if name not in _FLATTENED]
    return columns


_FLATTENED = {"plant_id", "step", "episode", "t", "levels", "valves", "reward", "components"}


def record_to_row(record: StepRecord) -> dict[str, Any]:
    """Flatten a record into CSV cells (booleans as 0/1, a missing policy id as an empty cell)."""
    row: dict[str, Any] = {
        "plant_id": record.plant_id,
        "step": record.step,
        "episode": record.episode,
        "t": record.t,
    }
    for i, level in enumerate(record.levels):
        row[f"level_{i}"] = f"{level:.9g}"
    for i, valve in enumerate(record.valves):
        row[f"valve_{i}"] = int(valve)
    row["reward"] = f"{record.reward:.9g}"
    for name in COMPONENTS:
        row[name] = f"{record.components.get(name, float('nan')):.9g}"
    for name, value in asdict(record).items():
        if name in _FLATTENED:
            continue
        if isinstance(value, bool):
            value = int(value)
        elif value is None:
            value = ""
        elif isinstance(value, float):
            value = f"{value:.6g}"
        row[name] = value
    return row


class TelemetryWriter:
    """Appends step records to a CSV file; safe to share between the threads of several plants."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._file = self.path.open("w", newline="", encoding="utf-8")
        self._writer = csv.DictWriter(self._file, fieldnames=csv_columns())
        self._writer.writeheader()
        self.rows = 0

    def write(self, record: StepRecord) -> None:
        """Append one step."""
        row = record_to_row(record)
        with self._lock:
            self._writer.writerow(row)
            self.rows += 1
            if self.rows % 500 == 0:
                self._file.flush()

    def close(self) -> None:
        """Flush and close the file."""
        with self._lock:
            if not self._file.closed:
                self._file.close()

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_telemetry(path: str | Path) -> list[dict[str, str]]:
    """The CSV's rows as dicts of strings (for checks and plots of a finished run)."""
    with Path(path).open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def _spans(values: Sequence[str], steps: Sequence[int]) -> list[tuple[str, int, int]]:
    """Contiguous runs of equal values as (value, first step, last step + 1)."""
    spans: list[tuple[str, int, int]] = []
    for value, step in zip(values, steps, strict=True):
        if spans and spans[-1][0] == value and spans[-1][2] == step:
            spans[-1] = (value, spans[-1][1], step + 1)
        else:
            spans.append((value, step, step + 1))
    return spans


def _episode_running_mean(rewards: Sequence[float], episodes: Sequence[int], window: int) -> list[float]:
    """Trailing mean of up to ``window`` rewards of the same episode; NaN at an episode's first step so
    that the curve breaks between episodes (the reward falls as the tanks drain and jumps at a reset)."""
    running: list[float] = []
    total, start = 0.0, 0
    for i, (reward, episode) in enumerate(zip(rewards, episodes, strict=True)):
        if i == 0 or episode != episodes[i - 1]:
            total, start = 0.0, i
        total += reward
        if i - start >= window:
            total -= rewards[i - window]
        count = min(i - start + 1, window)
        running.append(float("nan") if i == start else total / count)
    return running


def plot_run(records: Iterable[StepRecord], path: str | Path, title: str | None = None) -> Path:
    """Draw the run's figure (one column per plant): tank levels, and reward with the modes shaded.

    The fault's injection is a solid red line, its diagnosis a dashed one; steps on the safe fallback show
    in grey.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    by_plant: dict[str, list[StepRecord]] = {}
    for record in records:
        by_plant.setdefault(record.plant_id, []).append(record)
    if not by_plant:
        raise ValueError("no steps to plot")
    columns = len(by_plant)
    figure, axes = plt.subplots(
        3, columns, figsize=(11 * columns, 9), sharex="col", squeeze=False, height_ratios=(3, 3, 2)
    )
    for column, (plant_id, plant_records) in enumerate(sorted(by_plant.items())):
        steps = [r.step for r in plant_records]
        levels_axis, reward_axis, return_axis = axes[0][column], axes[1][column], axes[2][column]
        for tank in range(N_TANKS):
            levels_axis.plot(steps, [r.levels[tank] for r in plant_records], lw=0.8, label=f"tank {tank}")
        levels_axis.set_ylabel("level (m)")
        levels_axis.set_ylim(-0.02, 1.02)
        levels_axis.legend(loc="upper right", ncol=6, fontsize=7)
        levels_axis.set_title(f"{title + ': ' if title else ''}plant {plant_id}")

        modes = [FALLBACK_MODE if r.fallback else r.mode for r in plant_records]
        for mode, start, stop in _spans(modes, steps):
            reward_axis.axvspan(start, stop, color=MODE_COLOURS.get(mode, "#ffffff"), lw=0)
        rewards = [r.reward for r in plant_records]
        reward_axis.plot(steps, rewards, lw=0.5, color="#555555", label="reward")
        window = 50
        running = _episode_running_mean(rewards, [r.episode for r in plant_records], window)
        reward_axis.plot(steps, running, lw=1.5, color="black", label=f"mean of last {window} (per episode)")
        reward_axis.set_ylabel("reward")
        ends = [r for r in plant_records if r.terminated or r.truncated]
        returns, total = [], 0.0
        for record in plant_records:
            total += record.reward
            if record.terminated or record.truncated:
                returns.append(total)
                total = 0.0
        colours = [MODE_COLOURS.get(FALLBACK_MODE if r.fallback else r.mode, "#ffffff") for r in ends]
        return_axis.plot([r.step for r in ends], returns, color="#555555", lw=0.8)
        return_axis.scatter([r.step for r in ends], returns, c=colours, edgecolors="black", s=28, zorder=3)
        return_axis.set_ylabel("episode return")
        return_axis.set_xlabel("step (episode returns at each episode's end, coloured by mode)")

        injected = [
            r.step
            for prev, r in zip(plant_records, plant_records[1:], strict=False)
            if r.fault_active and not prev.fault_active
        ]
        if plant_records[0].fault_active:
            injected.insert(0, plant_records[0].step)
        diagnosed = [
            r.step
            for prev, r in zip(plant_records, plant_records[1:], strict=False)
            if r.diagnosed and not prev.diagnosed
        ]
        for axis in (levels_axis, reward_axis, return_axis):
            for step in injected:
                axis.axvline(step, color="red", lw=1.2)
            for step in diagnosed:
                axis.axvline(step, color="red", lw=1.0, ls="--")
        handles: list[Any] = [
            Patch(color=colour, label=mode) for mode, colour in MODE_COLOURS.items() if mode in modes
        ]
        handles += [
            plt.Line2D([], [], color="red", lw=1.2, label="fault injected"),
            plt.Line2D([], [], color="red", lw=1.0, ls="--", label="diagnosis sent"),
        ]
        curves = [line for line in reward_axis.get_lines() if not str(line.get_label()).startswith("_")]
        reward_axis.legend(handles=handles + curves, loc="lower left", ncol=4, fontsize=7)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path

"""Telemetry of a simulator run: one CSV row per plant step, and the end-of-run figure.

The CSV is written as the run goes (a crash leaves every step so far on disk) and holds what an engineer
looks at afterwards: the post-step tank levels, the valves applied, the reward and its components (from
:mod:`simulator.reward` through the environment's ``info``), the controller's mode, policy id and what
flew the step (a policy or a rule), whether a fault was active and whether the step used the safe
fallback because the controller did not answer.
It also holds what rebuilds every transition ``(x_t, u_t, r_t, x_{t+1}, done_t, supplied_t)`` of the run,
the first of each episode included (:func:`read_transitions`).

Format (one header line, then one row per plant step, rows of several plants interleaved):

| column | meaning |
|---|---|
| ``plant_id``, ``step``, ``episode``, ``t`` | the plant; run step; episode; step within the episode |
| ``level_0`` .. ``level_5`` | post-step levels as the sensors read them (m; what the controller is sent) |
| ``valve_0`` .. ``valve_5`` | the valves applied during the step (0/1) |
| ``reward``, ``centre`` .. ``deficit`` | the true reward of the step and its components |
| ``supplied`` | fuel supplied to the engines over the step (m^3) |
| ``terminated``, ``truncated`` | 0/1: the episode ended after this step |
| ``mode``, ``policy_id`` | the controller's mode and policy with those valves (``fallback``: no answer) |
| ``flying`` | what chose those valves: ``policy``, a rule's name, ``fallback`` or empty (see below) |
| ``fault``, ``fault_active``, ``diagnosed``, ``fallback``, ``latency_ms`` | as in :class:`StepRecord` |
| ``true_level_0`` .. ``true_level_5`` | post-step true levels, without sensor noise (empty when unknown) |
| ``reset_level_0`` .. ``reset_level_5`` | on ``t = 0`` rows only: the reset levels as read (else empty) |
| ``reset_true_level_0`` .. ``reset_true_level_5`` | the same, true (empty when unknown) |

Levels, ``reward`` and ``supplied`` are written with full (round-trip) precision; booleans as 0/1; a
missing value is an empty cell. The levels before step ``t > 0`` are the ``level_*`` of the same plant's
row ``t - 1``; before ``t = 0``, the ``reset_level_*``.

``flying`` is the step reply's field of that name (:func:`flying_of`): ``policy`` (``policy_id`` names
it) or the name of the rule the twin adaptation's gate chose (``mpc``, ``closed``; ``policy_id`` is then
empty). A step on the safe fallback says ``fallback`` (as its ``mode`` does). A controller that does not
send the field (an older one) gives ``policy`` when it sent a policy id and an empty cell otherwise:
empty means "not known" (a rule, most likely; ``ftc simulate`` without a controller leaves it empty
too). CSVs written before the column existed lack it; their readers (:func:`read_transitions`,
:func:`read_telemetry`, ``ftc identify``) read them as before, and :func:`row_flying` infers it from
``policy_id`` and ``fallback`` the same way.

The figure shows, per plant, the tank levels and the reward over the run, with the fault's injection and
diagnosis marked and the controller's modes shaded.
"""

from __future__ import annotations

import csv
import threading
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from simulator.plant import N_TANKS
from simulator.protocol import Mode
from simulator.reward import COMPONENTS

FALLBACK_MODE = "fallback"
#: ``flying`` of a step a policy answered (``policy_id`` names it); a rule's steps carry its name.
POLICY_FLYING = "policy"

MODE_COLOURS = {
    Mode.NOMINAL: "#d9f2d9",
    Mode.BUFFERING: "#fff2b3",
    Mode.IDENTIFYING: "#e6d9ff",
    Mode.RANKING: "#ffd9b3",
    Mode.ADAPTING: "#cce0ff",
    FALLBACK_MODE: "#e0e0e0",
}
#: Colours for modes the table does not know (a newer controller's), in order of appearance.
EXTRA_MODE_COLOURS = ("#f2d9e6", "#d9f2f2", "#f2e6d9", "#e6f2d9", "#d9d9f2")


class TelemetryError(ValueError):
    """A telemetry CSV that cannot give what was asked (missing columns, unknown plant, a gap...)."""


@dataclass(frozen=True)
class StepRecord:
    """One plant step as the simulator saw it.

    ``levels`` are after the step, as the sensors read them; ``valves`` were applied during it; ``mode``
    and ``policy_id`` are what the controller reported with those valves (``fallback`` when it did not
    answer in time), ``flying`` what chose them (:func:`flying_of`; keyword-only, empty: not known).
    ``true_levels`` are the post-step levels without sensor noise (None: unknown);
    ``reset_levels`` and ``reset_true_levels`` are set on an episode's first step (``t == 0``) only: the
    levels at the reset, before the step.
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
    flying: str = field(default="", kw_only=True)
    fault: str
    fault_active: bool
    diagnosed: bool
    fallback: bool
    latency_ms: float | None
    true_levels: tuple[float, ...] | None = None
    reset_levels: tuple[float, ...] | None = None
    reset_true_levels: tuple[float, ...] | None = None


def flying_of(answer_flying: object, policy_id: int | None, fallback: bool) -> str:
    """What flew a step: ``fallback`` on the safe fallback; else the reply's ``flying`` when it sent one;
    else (an older controller) ``policy`` when it named a policy, empty (not known) when it did not."""
    if fallback:
        return FALLBACK_MODE
    if isinstance(answer_flying, str) and answer_flying:
        return answer_flying
    return POLICY_FLYING if policy_id is not None else ""


def row_flying(row: dict[str, str]) -> str:
    """A CSV row's ``flying``; for a CSV written before the column, inferred as :func:`flying_of` does."""
    if "flying" in row and row["flying"] is not None:
        return row["flying"]
    policy_id = int(row["policy_id"]) if row.get("policy_id") else None
    return flying_of(None, policy_id, row.get("fallback") == "1")


#: Per-tank level columns after the scalar ones: record field -> column prefix.
_LEVEL_GROUPS = {
    "true_levels": "true_level",
    "reset_levels": "reset_level",
    "reset_true_levels": "reset_true_level",
}


def csv_columns() -> list[str]:
    """The CSV header, in order (see the module docstring)."""
    columns = ["plant_id", "step", "episode", "t"]
    columns += [f"level_{i}" for i in range(N_TANKS)]
    columns += [f"valve_{i}" for i in range(N_TANKS)]
    columns += ["reward", *COMPONENTS]
    columns += [name for name in (f.name for f in fields(StepRecord)) if name not in _FLATTENED]
    for prefix in _LEVEL_GROUPS.values():
        columns += [f"{prefix}_{i}" for i in range(N_TANKS)]
    return columns


_FLATTENED = {"plant_id", "step", "episode", "t", "levels", "valves", "reward", "components", *_LEVEL_GROUPS}


def record_to_row(record: StepRecord) -> dict[str, Any]:
    """Flatten a record into CSV cells (booleans as 0/1, a missing policy id as an empty cell)."""
    row: dict[str, Any] = {
        "plant_id": record.plant_id,
        "step": record.step,
        "episode": record.episode,
        "t": record.t,
    }
    for i, level in enumerate(record.levels):
        row[f"level_{i}"] = repr(float(level))
    for i, valve in enumerate(record.valves):
        row[f"valve_{i}"] = int(valve)
    row["reward"] = repr(float(record.reward))
    for name in COMPONENTS:
        row[name] = f"{record.components.get(name, float('nan')):.9g}"
    for name, value in asdict(record).items():
        if name in _FLATTENED:
            continue
        if isinstance(value, bool):
            value = int(value)
        elif value is None:
            value = ""
        elif name == "supplied":
            value = repr(float(value))
        elif isinstance(value, float):
            value = f"{value:.6g}"
        row[name] = value
    for name, prefix in _LEVEL_GROUPS.items():
        values = getattr(record, name)
        for i in range(N_TANKS):
            row[f"{prefix}_{i}"] = "" if values is None else repr(float(values[i]))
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


@dataclass(frozen=True)
class Transitions:
    """The transitions of one plant rebuilt from a telemetry CSV, in step order (numpy arrays).

    Row ``k`` is run step ``steps[k]``: in ``levels[k]`` (as measured) the valves ``valves[k]`` were
    applied, the plant went to ``next_levels[k]`` (as measured), supplied ``supplied[k]`` m^3 and earned
    ``rewards[k]``; ``dones[k]`` is 1.0 when the episode ended after it. The arrays are those of
    ``service.reuse.buffer.TransitionBuffer`` (float64). ``true_levels`` and ``true_next_levels`` are the
    same without sensor noise, or None when the CSV does not hold them for every row.
    """

    plant_id: str
    steps: np.ndarray
    episodes: np.ndarray
    levels: np.ndarray
    valves: np.ndarray
    next_levels: np.ndarray
    supplied: np.ndarray
    dones: np.ndarray
    rewards: np.ndarray
    true_levels: np.ndarray | None = None
    true_next_levels: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.steps)


_REQUIRED = (
    ["plant_id", "step", "episode", "t", "reward", "supplied", "terminated", "truncated"]
    + [f"level_{i}" for i in range(N_TANKS)]
    + [f"valve_{i}" for i in range(N_TANKS)]
)
_ARRAYS = ("steps", "episodes", "levels", "valves", "next_levels", "supplied", "dones", "rewards")


@dataclass(frozen=True)
class _Row:
    """One parsed CSV row of the plant being read."""

    line: int
    step: int
    episode: int
    t: int
    levels: tuple[float, ...]
    valves: tuple[float, ...]
    reward: float
    supplied: float
    done: float
    true_levels: tuple[float, ...] | None
    reset_levels: tuple[float, ...] | None
    reset_true_levels: tuple[float, ...] | None


def _cells(row: dict[str, str], prefix: str, line: int) -> tuple[float, ...] | None:
    """The six cells ``prefix_0..5`` as floats; None when they are all empty."""
    texts = [row.get(f"{prefix}_{i}") or "" for i in range(N_TANKS)]
    if not any(texts):
        return None
    try:
        return tuple(float(text) for text in texts)
    except ValueError:
        raise TelemetryError(f"line {line}: {prefix}_0..{N_TANKS - 1} must be numbers, got {texts}") from None


def _parse_row(row: dict[str, str], line: int) -> _Row:
    try:
        step, episode, t = int(row["step"]), int(row["episode"]), int(row["t"])
        valves = tuple(float(row[f"valve_{i}"]) for i in range(N_TANKS))
        reward, supplied = float(row["reward"]), float(row["supplied"] or "nan")
    except (TypeError, ValueError):
        raise TelemetryError(f"line {line}: a step, valve, reward or supplied cell is not a number") from None
    levels = _cells(row, "level", line)
    if levels is None:
        raise TelemetryError(f"line {line}: the levels are empty")
    return _Row(
        line=line,
        step=step,
        episode=episode,
        t=t,
        levels=levels,
        valves=valves,
        reward=reward,
        supplied=supplied,
        done=float(row["terminated"] == "1" or row["truncated"] == "1"),
        true_levels=_cells(row, "true_level", line),
        reset_levels=_cells(row, "reset_level", line),
        reset_true_levels=_cells(row, "reset_true_level", line),
    )


def _plant_rows(path: Path, plant_id: str | None) -> tuple[str, list[_Row]]:
    """The chosen plant's rows of the CSV at ``path``, in step order."""
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            header = list(reader.fieldnames or [])
            rows = list(reader)
    except OSError as exc:
        raise TelemetryError(f"{path}: cannot read the telemetry file ({exc.strerror})") from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise TelemetryError(f"{path}: not a telemetry CSV ({exc})") from None
    missing = [name for name in _REQUIRED if name not in header]
    if missing:
        raise TelemetryError(f"{path}: not a telemetry CSV of ftc simulate: missing columns {missing}")
    if "reset_level_0" not in header:
        raise TelemetryError(
            f"{path}: no reset_level_* columns (written by an older ftc simulate), so the first "
            "transition of each episode cannot be rebuilt"
        )
    plants = list(dict.fromkeys(row["plant_id"] for row in rows))
    if not plants:
        raise TelemetryError(f"{path}: no steps in the file")
    if plant_id is None:
        if len(plants) > 1:
            raise TelemetryError(f"{path}: holds several plants ({', '.join(plants)}); give the plant id")
        plant_id = plants[0]
    elif plant_id not in plants:
        raise TelemetryError(f"{path}: no plant {plant_id!r}; the file holds {', '.join(plants)}")
    try:
        parsed = [_parse_row(row, line) for line, row in enumerate(rows, 2) if row["plant_id"] == plant_id]
    except TelemetryError as exc:
        raise TelemetryError(f"{path}: {exc}") from None
    return plant_id, sorted(parsed, key=lambda row: row.step)


def read_transitions(
    path: str | Path,
    plant_id: str | None = None,
    from_step: int | None = None,
    to_step: int | None = None,
) -> Transitions:
    """Rebuild one plant's transitions from a telemetry CSV, steps ``from_step <= step < to_step``.

    :param plant_id: the plant to read; may be left out when the CSV holds one plant only
    :param from_step: first run step to return (default: the first); inclusive
    :param to_step: run step to stop before (default: after the last); exclusive
    :raises TelemetryError: the file cannot be read or lacks columns; several plants and no ``plant_id``
        (the message names them); an unknown plant; a step in the range whose levels before it are not in
        the file (a gap, or an episode's first row without reset levels); no transition in the range
    """
    path = Path(path)
    plant_id, rows = _plant_rows(path, plant_id)
    first, last = rows[0].step, rows[-1].step
    low = first if from_step is None else from_step
    high = last + 1 if to_step is None else to_step
    out: dict[str, list[Any]] = {name: [] for name in (*_ARRAYS, "true_levels", "true_next_levels")}
    previous: _Row | None = None
    for row in rows:
        if previous is not None and previous.step == row.step:
            raise TelemetryError(f"{path}: line {row.line}: step {row.step} of {plant_id!r} appears twice")
        before, true_before = None, None
        if row.t == 0:
            before, true_before = row.reset_levels, row.reset_true_levels
        elif previous is not None and previous.step == row.step - 1 and previous.episode == row.episode:
            before, true_before = previous.levels, previous.true_levels
        previous = row
        if not low <= row.step < high:
            continue
        if before is None:
            what = "has no reset levels" if row.t == 0 else "follows a missing row"
            raise TelemetryError(f"{path}: line {row.line}: step {row.step} of plant {plant_id!r} {what}")
        values = (row.step, row.episode, before, row.valves, row.levels, row.supplied, row.done, row.reward)
        for name, value in zip(_ARRAYS, values, strict=True):
            out[name].append(value)
        out["true_levels"].append(true_before)
        out["true_next_levels"].append(row.true_levels)
    if not out["steps"]:
        raise TelemetryError(
            f"{path}: no steps of plant {plant_id!r} in [{low}, {high}); the file holds steps {first}-{last}"
        )
    known = all(v is not None for v in out["true_levels"] + out["true_next_levels"])
    arrays = {
        name: np.array(out[name], dtype=np.int64 if name in ("steps", "episodes") else np.float64)
        for name in _ARRAYS
    }
    return Transitions(
        plant_id=plant_id,
        **arrays,
        true_levels=np.array(out["true_levels"], dtype=np.float64) if known else None,
        true_next_levels=np.array(out["true_next_levels"], dtype=np.float64) if known else None,
    )


def mode_colours(modes: Iterable[str]) -> dict[str, str]:
    """A colour for each of ``modes``: :data:`MODE_COLOURS`' own, then :data:`EXTRA_MODE_COLOURS` in turn
    for modes it does not know (so a newer controller's modes still get a shade and a legend entry)."""
    colours: dict[str, str] = {}
    extra = 0
    for mode in modes:
        if mode in colours:
            continue
        if mode in MODE_COLOURS:
            colours[mode] = MODE_COLOURS[mode]
        else:
            colours[mode] = EXTRA_MODE_COLOURS[extra % len(EXTRA_MODE_COLOURS)]
            extra += 1
    return colours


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
    from simulator.plotting import pyplot

    plt = pyplot()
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
        colour_of = mode_colours(modes)
        for mode, start, stop in _spans(modes, steps):
            reward_axis.axvspan(start, stop, color=colour_of[mode], lw=0)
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
        colours = [colour_of[FALLBACK_MODE if r.fallback else r.mode] for r in ends]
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
        handles: list[Any] = [Patch(color=colour, label=mode) for mode, colour in colour_of.items()]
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

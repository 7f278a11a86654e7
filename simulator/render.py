"""Pictures of the plant: one frame of the tanks (``render_mode="rgb_array"``) and episode figures.

:func:`draw_plant` draws the six tanks across the two wings with their fuel levels, each valve to the
shared conduit (green = open, grey = closed, orange ring = stuck partly open) and each pump to its
wing's engine (its capacity when weakened), and marks leaks. :func:`plot_episode` draws levels and
reward components over an episode, like figure 3 of the paper. Both use matplotlib's Agg backend
through ``Figure`` objects (no pyplot state, safe in threads and servers).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyBboxPatch, Polygon, Rectangle

from simulator.faults import Fault
from simulator.plant import N_TANKS, NOMINAL_PARAMS, PlantParams
from simulator.reward import COMPONENTS

TANK_LABELS = ("L outer", "L middle", "L inner", "R inner", "R middle", "R outer")
_FUEL = "#3b7dd8"
_LEAK = "#d62728"
_OPEN = "#2ca02c"
_CLOSED = "#9e9e9e"
_STUCK = "#ff7f0e"

# x centre of each tank (a gap in the middle is the fuselage)
_TANK_X = (0.8, 2.0, 3.2, 5.8, 7.0, 8.2)
_TANK_W = 0.9
_TANK_BOTTOM = 1.2
_TANK_TOP = 3.2
_CONDUIT_Y = 3.9


def draw_plant(
    levels: np.ndarray | Sequence[float],
    valves: np.ndarray | Sequence[int],
    params: PlantParams = NOMINAL_PARAMS,
    fault: Fault | None = None,
    step: int | None = None,
    info: Mapping[str, Any] | None = None,
    size: tuple[float, float] = (8.0, 4.5),
    dpi: int = 100,
) -> np.ndarray:
    """One frame of the plant as an RGB array (height, width, 3), uint8.

    :param levels: six tank levels (m)
    :param valves: the last commanded valve states
    :param params: the plant's parameters (stuck valves, weak pumps and leaks are drawn from them)
    :param fault: its fault, for the title
    :param step: the step number, for the title
    :param info: the last step's info (its reward components are printed underneath)
    """
    levels = np.asarray(levels, dtype=np.float64)
    valves = np.asarray(valves)
    figure = Figure(figsize=size, dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    ax = figure.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0, 9.0)
    ax.set_ylim(-0.6, 5.35)
    ax.axis("off")

    # fuselage, wings, engines
    ax.add_patch(
        FancyBboxPatch((4.15, -0.3), 0.7, 4.9, boxstyle="round,pad=0.05", fc="#eeeeee", ec="#bbbbbb")
    )
    ax.text(4.5, 2.2, "fuselage", rotation=90, ha="center", va="center", color="#888888", fontsize=8)
    for name, x in (("left engine", 2.0), ("right engine", 7.0)):
        ax.add_patch(FancyBboxPatch((x - 0.7, -0.35), 1.4, 0.45, boxstyle="round,pad=0.03", fc="#555555"))
        ax.text(x, -0.12, name, ha="center", va="center", color="white", fontsize=8)
    ax.plot([_TANK_X[0], _TANK_X[-1]], [_CONDUIT_Y, _CONDUIT_Y], color="#444444", lw=4, zorder=1)
    ax.text(4.5, _CONDUIT_Y + 0.2, "shared conduit", ha="center", va="bottom", fontsize=8, color="#444444")

    height_scale = _TANK_TOP - _TANK_BOTTOM
    for i in range(N_TANKS):
        x = _TANK_X[i]
        fraction = float(np.clip(levels[i] / params.height[i], 0.0, 1.0))
        leaking = params.leak[i] > 0.0
        ax.add_patch(
            Rectangle((x - _TANK_W / 2, _TANK_BOTTOM), _TANK_W, height_scale * fraction,
                      fc=_LEAK if leaking else _FUEL, alpha=0.85, zorder=2)
        )
        ax.add_patch(
            Rectangle((x - _TANK_W / 2, _TANK_BOTTOM), _TANK_W, height_scale, fill=False, ec="black", lw=1.5,
                      zorder=3)
        )
        ax.text(x, _TANK_TOP - 0.08, f"{levels[i]:.3f} m", ha="center", va="top", fontsize=8, zorder=4,
                bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 1})
        ax.text(x, _TANK_BOTTOM + 0.12, f"{i}: {TANK_LABELS[i]}", ha="center", va="bottom", fontsize=7,
                color="white" if fraction > 0.12 else "black", zorder=4)
        if leaking:
            ax.text(x, _TANK_BOTTOM - 0.1, f"leak {params.leak[i]:g} m³/s", ha="center", va="top",
                    color=_LEAK, fontsize=7, zorder=4)

        # valve: bow-tie between tank top and conduit
        commanded_open = bool(valves[i] > 0.5)
        opening = params.vmax[i] if commanded_open else params.vmin[i]
        colour = _OPEN if opening > 0.0 else _CLOSED
        vy = (_TANK_TOP + _CONDUIT_Y) / 2 + 0.1
        ax.plot([x, x], [_TANK_TOP, _CONDUIT_Y], color="#444444", lw=2, zorder=1)
        ax.add_patch(Polygon([(x - 0.18, vy - 0.15), (x + 0.18, vy + 0.15), (x + 0.18, vy - 0.15),
                              (x - 0.18, vy + 0.15)], closed=True, fc=colour, ec="black", zorder=3))
        label = "open" if commanded_open else "closed"
        if params.vmin[i] > 0.0:
            ax.add_patch(Circle((x, vy), 0.27, fill=False, ec=_STUCK, lw=2, zorder=4))
            label += f"\nstuck ≥{params.vmin[i] * 100:g}%"
        ax.text(x + 0.3, vy, label, ha="left", va="center", fontsize=6.5,
                color=_STUCK if params.vmin[i] > 0.0 else "black", zorder=4)

        # pump: circle under the tank, line to the engine
        py = 0.55
        weak = params.pump[i] < NOMINAL_PARAMS.pump[i]
        engine_x = 2.0 if i < 3 else 7.0
        ax.plot([x, x], [_TANK_BOTTOM, py], color="#444444", lw=1.5, zorder=1)
        ax.plot([x, engine_x], [py, 0.1], color="#444444", lw=1, zorder=1)
        ax.add_patch(Circle((x, py), 0.14, fc=_STUCK if weak else "white", ec="black", zorder=3))
        ax.text(x, py, "P", ha="center", va="center", fontsize=7, zorder=4)
        if weak:
            ax.text(x + 0.2, py + 0.05, f"{params.pump[i] / NOMINAL_PARAMS.pump[i] * 100:g}%", fontsize=7,
                    color=_STUCK, va="center", zorder=4)

    title = ["six-tank fuel system"]
    if step is not None:
        title.append(f"step {step}")
    if fault is not None:
        title.append(f"fault: {fault.name if fault.index is not None else 'custom'}")
    ax.text(4.5, 5.3, "   ·   ".join(title), ha="center", va="top", fontsize=10, weight="bold")
    if fault is not None:
        ax.text(4.5, 4.95, fault.describe(), ha="center", va="top", fontsize=8, wrap=True)
    if info and "components" in info:
        comps = info["components"]
        text = "   ".join(f"{name} {float(comps[name]):+.3f}" for name in COMPONENTS if name in comps)
        ax.text(4.5, -0.5, text, ha="center", va="center", fontsize=7.5, color="#333333")

    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return image


def plot_episode(
    levels: np.ndarray,
    components: Mapping[str, np.ndarray],
    rewards: np.ndarray,
    path: str | Path,
    title: str = "",
    valves: np.ndarray | None = None,
) -> Path:
    """Write a PNG of an episode: tank levels, reward components and reward per step (paper fig. 3).

    :param levels: (T + 1, 6) levels, the initial ones first
    :param components: component name -> (T,) values
    :param rewards: (T,) rewards
    :param path: where to write the PNG (parent folders are created)
    :param valves: optional (T, 6) valve commands, drawn as a strip
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = 4 if valves is not None else 3
    figure = Figure(figsize=(9, 2.4 * rows), dpi=110)
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, 1, sharex=True)
    t_levels = np.arange(levels.shape[0])
    t_steps = np.arange(1, len(rewards) + 1)
    colours = ("#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#ff7f0e")
    for i in range(N_TANKS):
        axes[0].plot(t_levels, levels[:, i], color=colours[i], label=f"{i}: {TANK_LABELS[i]}")
    axes[0].set_ylabel("level (m)")
    axes[0].legend(ncol=6, fontsize=7, loc="upper right")
    axes[0].grid(alpha=0.3)
    for name in COMPONENTS:
        axes[1].plot(t_steps, components[name], label=name)
    axes[1].set_ylabel("component")
    axes[1].legend(ncol=5, fontsize=7, loc="upper right")
    axes[1].grid(alpha=0.3)
    axes[2].plot(t_steps, rewards, color="black")
    axes[2].set_ylabel("reward")
    axes[2].grid(alpha=0.3)
    if valves is not None:
        axes[3].imshow(np.asarray(valves).T, aspect="auto", interpolation="nearest", cmap="Greens",
                       extent=(0.5, len(valves) + 0.5, N_TANKS - 0.5, -0.5), vmin=0, vmax=1)
        axes[3].set_ylabel("valve open")
        axes[3].set_yticks(range(N_TANKS))
    axes[-1].set_xlabel("step (s)")
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path)
    return path

"""The demo's figure: one representative episode per phase of the story, side by side.

A column per phase (before the fault, right after it, after the swap, after adaptation): on top the six
tank levels over that one episode, below its reward per step with the controller's modes shaded. The
episode shown is the phase's median by return (what a typical episode of the phase looked like), rather
than every episode of the run squashed onto one axis. The fault's injection, its diagnosis and the swap
to what the gate chose are marked where they fall inside a shown episode.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from simulator.plant import N_TANKS
from simulator.telemetry import FALLBACK_MODE, StepRecord, mode_colours


@dataclass(frozen=True)
class PhasePanel:
    """One column of the figure: a phase's label, the episode shown (None: the phase had no whole
    episode) and a line on what flew it."""

    label: str
    episode: Any = None  # a simulator.results.EpisodeSummary
    episodes_in_phase: int = 0
    controller: str = ""


def representative(episodes: Sequence[Any]) -> Any:
    """The episode whose return is the phase's median (the lower middle one of an even count); None
    when there are none."""
    if not episodes:
        return None
    ordered = sorted(episodes, key=lambda e: (e.episode_return, e.episode))
    return ordered[(len(ordered) - 1) // 2]


def plot_phases(
    records: Sequence[StepRecord],
    panels: Sequence[PhasePanel],
    path: str | Path,
    *,
    title: str = "",
    marks: dict[str, int | None] | None = None,
) -> Path:
    """Draw one column per panel (levels on top, reward below) and write a PNG to ``path``.

    ``records`` are one plant's steps in order (``record.step`` is its index in the run); ``marks`` names
    run steps to draw as vertical lines where they fall inside a shown episode (e.g. ``fault injected``).
    """
    from matplotlib.patches import Patch

    from simulator.plotting import pyplot

    if not panels:
        raise ValueError("no phases to plot")
    plt = pyplot()
    by_step = {record.step: record for record in records}
    figure, axes = plt.subplots(
        2, len(panels), figsize=(4.2 * len(panels), 6.8), sharey="row", squeeze=False, height_ratios=(3, 2)
    )
    styles = {"fault injected": ("red", "-"), "diagnosis sent": ("red", "--"), "swap": ("purple", "-")}
    seen_modes: list[str] = []
    for column, panel in enumerate(panels):
        levels_axis, reward_axis = axes[0][column], axes[1][column]
        levels_axis.set_ylim(-0.02, 1.02)
        episode = panel.episode
        if episode is None:
            levels_axis.set_title(f"{panel.label}\n(no whole episode)", fontsize=9)
            levels_axis.text(0.5, 0.5, "no whole episode", ha="center", va="center",
                             transform=levels_axis.transAxes, color="#777777")
            reward_axis.set_xlabel("step of the episode")
            continue
        steps = [s for s in range(episode.first_step, episode.last_step + 1) if s in by_step]
        shown = [by_step[s] for s in steps]
        t = [r.t + 1 for r in shown]  # levels after step t
        first = shown[0]
        for tank in range(N_TANKS):
            ys = [r.levels[tank] for r in shown]
            xs = list(t)
            if first.reset_levels is not None:
                xs, ys = [0, *xs], [first.reset_levels[tank], *ys]
            levels_axis.plot(xs, ys, lw=1.0, label=f"tank {tank}")
        modes = [FALLBACK_MODE if r.fallback else r.mode for r in shown]
        seen_modes += [m for m in modes if m not in seen_modes]
        colour_of = mode_colours(seen_modes)
        start = 0
        for i in range(1, len(shown) + 1):
            if i == len(shown) or modes[i] != modes[start]:
                reward_axis.axvspan(t[start] - 0.5, t[i - 1] + 0.5, color=colour_of[modes[start]], lw=0)
                start = i
        reward_axis.plot(t, [r.reward for r in shown], lw=0.8, color="black")
        for name, step in (marks or {}).items():
            if step is not None and episode.first_step <= step <= episode.last_step:
                colour, style = styles.get(name, ("grey", ":"))
                x = by_step[step].t + 1 if step in by_step else step - episode.first_step + 1
                for axis in (levels_axis, reward_axis):
                    axis.axvline(x, color=colour, ls=style, lw=1.1)
        heading = (
            f"{panel.label}\nepisode {episode.episode} (median of {panel.episodes_in_phase}), "
            f"return {episode.episode_return:.1f}"
        )
        if panel.controller:
            heading += f"\n{panel.controller}"
        levels_axis.set_title(heading, fontsize=9)
        reward_axis.set_xlabel("step of the episode")
    axes[0][0].set_ylabel("tank level (m)")
    axes[1][0].set_ylabel("reward per step")
    axes[0][0].legend(loc="lower left", ncol=2, fontsize=7)
    colour_of = mode_colours(seen_modes)
    handles: list[Any] = [Patch(color=colour, label=mode) for mode, colour in colour_of.items()]
    handles += [plt.Line2D([], [], color=c, ls=s, lw=1.1, label=n) for n, (c, s) in styles.items()]
    figure.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    if title:
        figure.suptitle(title, fontsize=11)
    figure.tight_layout(rect=(0.0, 0.04, 1.0, 1.0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path

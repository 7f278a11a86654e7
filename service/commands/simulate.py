"""``ftc simulate``: run the plant standalone under a fixed valve rule and print what it earned.

``ftc simulate --fault 9 --episodes 1 --actions closed|open|random [--seed S] [--plot out.png]`` plays
episodes of FuelTanks-v0 and prints one row per episode (return and the sums of the reward components);
``--plot`` writes the first episode's tank levels and reward components over time (the paper's fig. 3).
The standalone part is :func:`run_standalone`, so that a controller-driven mode can sit beside it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import gymnasium as gym
import numpy as np
import typer

import simulator  # noqa: F401  (registers FuelTanks-v0)
from simulator.faults import FaultSpecError, parse_fault
from simulator.reward import COMPONENTS

ACTION_RULES = ("closed", "open", "random")


@dataclass
class EpisodeSummary:
    """What one standalone episode did."""

    episode: int
    steps: int
    episode_return: float
    component_sums: dict[str, float]
    end: str  # "terminated" (a wing ran dry) or "truncated" (300 steps)
    levels: np.ndarray = field(repr=False)  # (steps + 1, 6), initial levels first
    valves: np.ndarray = field(repr=False)  # (steps, 6)
    rewards: np.ndarray = field(repr=False)  # (steps,)
    components: dict[str, np.ndarray] = field(repr=False)  # name -> (steps,)


def run_standalone(
    fault: object = 0, episodes: int = 1, actions: str = "closed", seed: int | None = 0
) -> list[EpisodeSummary]:
    """Play ``episodes`` episodes on ``fault`` with a fixed valve rule; episode k resets with seed + k.

    :param fault: anything :func:`simulator.faults.parse_fault` accepts
    :param actions: ``closed`` (all valves shut), ``open`` (all open) or ``random`` (uniform, seeded)
    :raises ValueError: for an unknown action rule or episode count (FaultSpecError for a bad fault)
    """
    if actions not in ACTION_RULES:
        raise ValueError(f"actions must be one of {', '.join(ACTION_RULES)}, got {actions!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    parsed = parse_fault(fault)
    env = gym.make("FuelTanks-v0", fault=parsed)
    rng = np.random.default_rng(seed)
    summaries = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=None if seed is None else seed + episode)
        levels, valves, rewards = [obs], [], []
        components: dict[str, list[float]] = {name: [] for name in COMPONENTS}
        while True:
            if actions == "closed":
                action = np.zeros(6, dtype=np.int8)
            elif actions == "open":
                action = np.ones(6, dtype=np.int8)
            else:
                action = rng.integers(0, 2, size=6, dtype=np.int8)
            obs, reward, terminated, truncated, info = env.step(action)
            levels.append(obs)
            valves.append(action)
            rewards.append(float(reward))
            for name in COMPONENTS:
                components[name].append(info["components"][name])
            if terminated or truncated:
                break
        arrays = {name: np.array(values) for name, values in components.items()}
        summaries.append(
            EpisodeSummary(
                episode=episode,
                steps=len(rewards),
                episode_return=float(np.sum(rewards)),
                component_sums={name: float(values.sum()) for name, values in arrays.items()},
                end="terminated" if terminated else "truncated",
                levels=np.array(levels),
                valves=np.array(valves),
                rewards=np.array(rewards),
                components=arrays,
            )
        )
    env.close()
    return summaries


def format_table(summaries: list[EpisodeSummary]) -> str:
    """The per-episode table ``ftc simulate`` prints."""
    header = ["episode", "steps", "end", "return", *COMPONENTS]
    rows = [
        [
            str(s.episode),
            str(s.steps),
            s.end,
            f"{s.episode_return:.3f}",
            *(f"{s.component_sums[name]:.3f}" for name in COMPONENTS),
        ]
        for s in summaries
    ]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def _parse_fault_option(text: str) -> object:
    return int(text) if text.strip().lstrip("-").isdigit() else text


def simulate(
    fault: Annotated[
        str, typer.Option(help="Catalogue index (0-16), name (e.g. leaks-1) or JSON description.")
    ] = "0",
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes.")] = 1,
    actions: Annotated[str, typer.Option(help="Valve rule: closed, open or random.")] = "closed",
    seed: Annotated[int, typer.Option(help="Episode k resets with seed + k; random valves use it too.")] = 0,
    plot: Annotated[
        Path | None, typer.Option(help="Write a PNG of the first episode's levels and reward components.")
    ] = None,
) -> None:
    """Run the plant standalone and print per-episode return and component sums."""
    try:
        fault_obj = parse_fault(_parse_fault_option(fault))
        summaries = run_standalone(fault_obj, episodes, actions, seed)
    except FaultSpecError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"fault {fault_obj.name}: {fault_obj.describe()}; valves {actions}; seed {seed}")
    typer.echo(format_table(summaries))
    if plot is not None:
        from simulator.render import plot_episode

        first = summaries[0]
        path = plot_episode(
            first.levels, first.components, first.rewards, plot,
            title=f"FuelTanks-v0, fault {fault_obj.name} ({fault_obj.describe()}), valves {actions}",
            valves=first.valves,
        )
        typer.echo(f"figure written to {path}")


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` command to the ``ftc`` app."""
    app.command("simulate")(simulate)

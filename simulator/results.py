"""What a simulator run produced: each plant's result, its episodes, and the before/after phase summary.

* :class:`PlantRunResult`: one plant's step records, finished episodes, fallback and reconnection counts,
  fault and diagnosis steps, and the controller's record of each adaptation;
* :class:`EpisodeSummary`: one finished episode's return and where it lies relative to the fault;
* :func:`phase_summary`: the finished episodes in three phases (:data:`PHASES`), for the before/after story.

Plain data, filled in by :mod:`simulator.flight` and read by ``ftc simulate`` and ``ftc demo``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from simulator.telemetry import StepRecord


@dataclass
class EpisodeSummary:
    """Return of one episode, and where it lies relative to the fault."""

    episode: int
    first_step: int
    steps: int
    episode_return: float
    phase: Literal["before fault", "fault onset", "after fault"]
    fallback_steps: int
    final_mode: str

    @property
    def last_step(self) -> int:
        """Run step of the episode's last step."""
        return self.first_step + self.steps - 1


@dataclass
class PlantRunResult:
    """Everything one plant's run produced."""

    plant_id: str
    records: list[StepRecord] = field(default_factory=list)
    episodes: list[EpisodeSummary] = field(default_factory=list)
    fallback_steps: int = 0
    reconnects: int = 0
    fault_steps: list[int] = field(default_factory=list)
    diagnosis_steps: list[int] = field(default_factory=list)
    adaptation_ids: list[int] = field(default_factory=list)
    adaptation_done_step: int | None = None
    #: The controller's record of each adaptation (``GET /v1/adaptations/{id}``) at the end of the run,
    #: identification included; those the controller could not give are missing.
    adaptations: dict[int, dict[str, Any]] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """Plant steps played."""
        return len(self.records)


PHASES = ("before fault", "right after fault", "after adaptation")


@dataclass(frozen=True)
class PhaseSummary:
    """Whole episodes of one phase of the run: how many, their mean return and mean reward per step."""

    episodes: int
    steps: int
    mean_return: float | None
    mean_reward: float | None


def phase_summary(result: PlantRunResult) -> dict[str, PhaseSummary]:
    """The run's finished episodes in three phases, for the before/after story.

    * ``before fault``: episodes that ended before the first fault;
    * ``right after fault``: episodes with the fault that ended before the adaptation finished (flown by
      the extant policy while buffering and ranking, then by the chosen one while it is fine-tuned);
    * ``after adaptation``: episodes that started after the adaptation finished (the consolidated policy).

    An episode during which the adaptation finished belongs to neither of the last two. Comparing whole
    episodes matters: the reward falls as the tanks drain, so part-episodes are not comparable.
    """
    fault = result.fault_steps[0] if result.fault_steps else None
    done = result.adaptation_done_step
    groups: dict[str, list[EpisodeSummary]] = {phase: [] for phase in PHASES}
    for episode in result.episodes:
        if fault is None or episode.last_step < fault:
            groups["before fault"].append(episode)
        elif done is None or episode.last_step < done:
            groups["right after fault"].append(episode)
        elif episode.first_step >= done:
            groups["after adaptation"].append(episode)
    rewards = np.array([record.reward for record in result.records])
    summary = {}
    for phase, episodes in groups.items():
        steps = sum(e.steps for e in episodes)
        total = sum(float(rewards[e.first_step : e.last_step + 1].sum()) for e in episodes)
        summary[phase] = PhaseSummary(
            episodes=len(episodes),
            steps=steps,
            mean_return=float(np.mean([e.episode_return for e in episodes])) if episodes else None,
            mean_reward=total / steps if steps else None,
        )
    return summary

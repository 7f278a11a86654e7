"""The recent steps of one plant, in a bounded ring buffer the control step writes and the dashboard reads.

:class:`TelemetryRing` keeps the last ``capacity`` control steps of a plant (levels measured, valves
commanded, fuel supplied, the reward of the previous command and its components, the mode and the policy
that answered), the returns of its last episodes, and marks (the fault diagnosis, each mode change), each
bounded. It is written by :meth:`service.control.plant.PlantController.step` and read by the API's history
route and the dashboard's push channel.

Contract: the ring has its own small lock, held only to append one sample (O(1)) or to copy a slice of
references; it never takes, and is never read under, the controller's lock, so a reader can never make a
control step wait for more than such a copy. Samples are stored raw (tuples, the components' dict as the
reward function returned it) and turned into JSON-ready dicts by the reader, outside the lock.

Cursors: every sample gets the next integer of the ring (0, 1, 2, ...), its ``cursor``; ``since(c)``
returns the samples whose cursor is greater than ``c`` that are still held. A mark's cursor is that of the
first sample recorded after it; marks also have their own serial ``id`` (0, 1, 2, ...), so that a reader
can ask for the marks it has not seen yet (``marks(after=id)``).

Episode returns are summed over the rewards the controller computed within one episode (the reward of a
command is known at the next step of the same episode), with the fuel supplied to the engines over the
episode and the mean deficit (the fraction of the engines' demand the pumps did not meet).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

#: Steps kept per plant (about 7 episodes of 300 steps).
DEFAULT_CAPACITY = 2048
#: Episode returns kept per plant.
DEFAULT_EPISODES = 64
#: Marks (diagnoses, mode changes) kept per plant.
DEFAULT_MARKS = 256

# The raw sample tuple, by position (kept as a tuple: building it is the only cost on the step path).
_CURSOR, _TIME, _SEQ, _EPISODE, _LEVELS, _SUPPLIED, _VALVES, _POLICY, _MODE, _REWARD, _PARTS = range(11)


class TelemetryRing:
    """Bounded per-plant history of control steps, episode returns and marks (see the module docstring).

    :param capacity: steps kept (the oldest are overwritten)
    :param episodes: episode returns kept
    :param marks: marks kept
    """

    def __init__(
        self, capacity: int = DEFAULT_CAPACITY, episodes: int = DEFAULT_EPISODES, marks: int = DEFAULT_MARKS
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self._slots: list[tuple[Any, ...] | None] = [None] * capacity
        self._written = 0
        self._lock = threading.Lock()
        self._episodes: deque[dict[str, Any]] = deque(maxlen=episodes)
        self._marks: deque[dict[str, Any]] = deque(maxlen=marks)
        self._mark_serial = 0
        self._episodes_closed = 0
        self._episode: int | None = None
        self._return = 0.0
        self._rewarded = 0
        self._steps = 0
        self._supplied = 0.0
        self._deficit = 0.0
        self._first_cursor = 0
        self._policy_ids: list[int | None] = []

    # ------------------------------------------------------------------------------- writing
    def record(
        self,
        seq: int,
        episode: int,
        levels: tuple[float, ...],
        supplied: float,
        valves: list[int],
        policy_id: int | None,
        mode: str,
        reward: float | None,
        components: Mapping[str, float] | None,
        ended: bool,
    ) -> None:
        """Append one answered control step (the step path: O(1), under the ring's own lock only).

        :param reward: the reward of the previous command (None when this step formed no transition)
        :param components: its components (``simulator.reward``), or None with ``reward``
        :param ended: this step carries ``terminated`` or ``truncated`` (the episode is over)
        """
        now = time.time()
        with self._lock:
            cursor = self._written
            self._slots[cursor % self.capacity] = (
                cursor, now, seq, episode, levels, supplied, valves, policy_id, mode, reward, components,
            )
            self._written = cursor + 1
            if self._episode != episode:
                if self._episode is not None:
                    self._close_episode(cursor - 1, ended=False)
                self._open_episode(episode, cursor)
            self._steps += 1
            self._supplied += supplied
            if reward is not None:
                self._return += reward
                self._rewarded += 1
                if components is not None:
                    self._deficit += float(components.get("deficit", 0.0))
            if not self._policy_ids or self._policy_ids[-1] != policy_id:
                self._policy_ids.append(policy_id)
            if ended:
                self._close_episode(cursor, ended=True)
                self._episode = None

    def mark(self, kind: str, label: str, detail: Mapping[str, Any] | None = None) -> None:
        """Note an event at the current point of the history (``kind``: ``diagnosis``, ``mode``, ...)."""
        with self._lock:
            self._marks.append(
                {
                    "id": self._mark_serial,
                    "cursor": self._written,
                    "time": time.time(),
                    "kind": kind,
                    "label": label,
                    "detail": dict(detail) if detail is not None else None,
                }
            )
            self._mark_serial += 1

    def _open_episode(self, episode: int, cursor: int) -> None:
        self._episode = episode
        self._return, self._rewarded, self._steps, self._supplied, self._deficit = 0.0, 0, 0, 0.0, 0.0
        self._first_cursor = cursor
        self._policy_ids = []

    def _episode_entry(self, last_cursor: int, complete: bool) -> dict[str, Any]:
        """The running episode's figures (the fields of :meth:`episodes`); the caller holds the lock."""
        return {
            "episode": self._episode,
            "return": self._return,
            "steps": self._steps,
            "rewarded_steps": self._rewarded,
            "supplied": self._supplied,
            "mean_deficit": self._deficit / self._rewarded if self._rewarded else 0.0,
            "policy_ids": list(self._policy_ids),
            "first_cursor": self._first_cursor,
            "last_cursor": last_cursor,
            "complete": complete,
        }

    def _close_episode(self, last_cursor: int, *, ended: bool) -> None:
        self._episodes_closed += 1
        self._episodes.append(self._episode_entry(last_cursor, ended))

    # ------------------------------------------------------------------------------- reading
    @property
    def written(self) -> int:
        """How many samples were ever recorded (the next sample's cursor)."""
        return self._written

    @property
    def version(self) -> tuple[int, int, int]:
        """(samples, marks, episodes) ever recorded: equal versions mean nothing new (a lock-free read)."""
        return self._written, self._mark_serial, self._episodes_closed

    def since(
        self, cursor: int = -1, limit: int | None = None, upto: int | None = None
    ) -> tuple[list[dict[str, Any]], int]:
        """The samples after ``cursor`` that are still held, oldest first.

        :param limit: at most this many: when more are held, evenly spaced ones, the newest always
            among them (a chart keeps its time axis; a viewer far behind is not sent everything)
        :param upto: only samples with a cursor below this (a :attr:`version` read earlier: readers
            that agree on it read the same samples)
        :return: ``(samples, last)``: the samples as JSON-ready dicts, and the cursor to pass next time
            (``cursor`` itself when there is nothing new)
        """
        with self._lock:
            written = self._written if upto is None else min(upto, self._written)
            first = max(cursor + 1, written - self.capacity, 0)
            count = written - first
            stride = 1 if limit is None or count <= limit else -(-count // max(limit, 1))
            # from the newest backwards, so the last sample is always sent
            raw = [self._slots[index % self.capacity] for index in range(written - 1, first - 1, -stride)]
        raw.reverse()
        return [_sample_dict(item) for item in raw if item is not None], max(cursor, written - 1)

    def latest(self) -> dict[str, Any] | None:
        """The last sample recorded, or None."""
        with self._lock:
            item = self._slots[(self._written - 1) % self.capacity] if self._written else None
        return _sample_dict(item) if item is not None else None

    def episodes(self) -> list[dict[str, Any]]:
        """The returns of the last finished episodes, oldest first (copies)."""
        with self._lock:
            return [dict(entry) for entry in self._episodes]

    def current_episode(self) -> dict[str, Any] | None:
        """The episode in progress so far (same fields as :meth:`episodes`), or None."""
        with self._lock:
            if self._episode is None:
                return None
            return self._episode_entry(self._written - 1, False)

    def marks(self, after: int = -1, before: int | None = None) -> list[dict[str, Any]]:
        """The marks still held with ``after`` < ``id`` (< ``before``, when given), oldest first."""
        with self._lock:
            return [
                dict(mark)
                for mark in self._marks
                if mark["id"] > after and (before is None or mark["id"] < before)
            ]


def _sample_dict(item: tuple[Any, ...]) -> dict[str, Any]:
    # the values are plain Python numbers already (the step's validated request, the reply's valve list,
    # the reward function's floats): copies only, no conversion
    parts = item[_PARTS]
    return {
        "cursor": item[_CURSOR],
        "time": item[_TIME],
        "seq": item[_SEQ],
        "episode": item[_EPISODE],
        "levels": list(item[_LEVELS]),
        "supplied": item[_SUPPLIED],
        "valves": list(item[_VALVES]),
        "policy_id": item[_POLICY],
        "mode": str(item[_MODE]),
        "reward": item[_REWARD],
        "components": None if parts is None else dict(parts),
    }

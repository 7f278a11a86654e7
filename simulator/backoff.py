"""The one retry policy: exponential backoff, shared by everything that waits for a peer to come back.

The simulator process reconnecting to a controller, the controller's write-behind outbox waiting for the
library database, and the library store retrying a write that lost a race all wait this way: the first
delay, doubled after each further failure up to a ceiling, and back to the first delay after a success.
It lives at the bottom layer (the simulator) so the library store and the service both reach it.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Backoff:
    """Delays ``initial_s``, ``initial_s * factor``, ... capped at ``max_s``; :meth:`reset` starts again.

    :param initial_s: the first delay (seconds), > 0
    :param max_s: the longest delay, >= ``initial_s``
    :param factor: growth per failure, >= 1
    """

    initial_s: float
    max_s: float
    factor: float = 2.0
    _next_s: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.initial_s > 0 or not self.max_s >= self.initial_s or not self.factor >= 1:
            raise ValueError(
                f"backoff needs 0 < initial_s <= max_s and factor >= 1, got {self.initial_s}, {self.max_s}, "
                f"{self.factor}"
            )
        self._next_s = self.initial_s

    def next_delay(self) -> float:
        """The delay to wait after this failure (the next one will be longer, up to ``max_s``)."""
        delay = self._next_s
        self._next_s = min(delay * self.factor, self.max_s)
        return delay

    def reset(self) -> None:
        """After a success: the next failure waits ``initial_s`` again."""
        self._next_s = self.initial_s

"""The dashboard's push channel: single-use tickets, the viewers' accounting, and the frames pushed.

Browsers cannot set ``X-API-Key`` on a WebSocket, so the page first asks ``POST /v1/dashboard/tickets``
(with the key) for a :class:`TicketBook` ticket, then opens ``/v1/dashboard/live?ticket=...``. A ticket
opens one connection, once, within :data:`TICKET_TTL_S` seconds of its issue; the key never travels in a
URL and no cookie is involved.

Each viewer gets at most :data:`PUSH_HZ` frames a second whatever the number of plants (the fleet view is
one aggregated frame), built by :func:`fleet_frame` or :func:`plant_frame` from
:meth:`~service.control.plant.PlantController.live_view` and the plant's
:class:`~service.control.telemetry_ring.TelemetryRing`, neither of which takes the control step's lock. A
viewer has no queue: one frame is built and sent at a time, the next only after the last was written, so a
slow viewer gets fewer frames, never a backlog. Viewers wake on a common clock (multiples of the period), so
the viewers of one plant that are in step share one built frame (:class:`FrameCache`): the work per tick
grows with the plants watched, not with the viewers. The gauges below count what is open; a closed viewer
leaves them where they were before it came.
"""

from __future__ import annotations

import json
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from prometheus_client import Counter, Gauge

from service.metrics import REGISTRY

#: Seconds a ticket stays valid after its issue.
TICKET_TTL_S = 10.0
#: Tickets outstanding at most (issued, neither used nor expired); the oldest is dropped beyond.
MAX_TICKETS = 256
#: Frames a second each viewer gets at most.
PUSH_HZ = 10.0
#: Steps a plant frame carries at most (evenly spaced when more are new: the chart keeps its time axis).
MAX_SAMPLES_PER_FRAME = 20
#: Steps the first frame of a plant view carries at most (its chart's history).
MAX_SAMPLES_FIRST_FRAME = 600

VIEWERS = Gauge(
    "ftc_dashboard_viewers", "Dashboard push connections open.", registry=REGISTRY
)
VIEWER_TASKS = Gauge(
    "ftc_dashboard_viewer_tasks",
    "Tasks serving dashboard viewers (a sender and a reader per open connection).",
    registry=REGISTRY,
)
FRAMES_IN_FLIGHT = Gauge(
    "ftc_dashboard_frames_in_flight",
    "Dashboard frames built and not yet written (at most one per open connection: there is no queue).",
    registry=REGISTRY,
)
FRAMES = Counter("ftc_dashboard_frames", "Dashboard frames pushed.", registry=REGISTRY)
TICKETS = Gauge(
    "ftc_dashboard_tickets", "Push-channel tickets issued and neither used nor expired.", registry=REGISTRY
)
REFUSED = Counter(
    "ftc_dashboard_refused",
    "Push connections refused (missing, wrong, used or expired ticket; foreign origin).",
    registry=REGISTRY,
)


class TicketBook:
    """Single-use tickets that expire ``ttl_s`` seconds after their issue (thread-safe).

    :param ttl_s: lifetime of a ticket
    :param max_outstanding: tickets kept at most (the oldest is forgotten first)
    :param clock: monotonic time source (tests pass a fake one)
    """

    def __init__(
        self,
        ttl_s: float = TICKET_TTL_S,
        max_outstanding: int = MAX_TICKETS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.ttl_s = ttl_s
        self.max_outstanding = max_outstanding
        self._clock = clock
        self._tickets: OrderedDict[str, float] = OrderedDict()
        self._lock = threading.Lock()

    def issue(self) -> str:
        """A new ticket (URL-safe, 192 random bits)."""
        ticket = secrets.token_urlsafe(24)
        with self._lock:
            self._purge_locked()
            self._tickets[ticket] = self._clock() + self.ttl_s
            while len(self._tickets) > self.max_outstanding:
                self._tickets.popitem(last=False)
            TICKETS.set(len(self._tickets))
        return ticket

    def redeem(self, ticket: str | None) -> bool:
        """Use ``ticket``: True once for a ticket issued here less than ``ttl_s`` ago, False otherwise."""
        if not ticket:
            return False
        with self._lock:
            expires = self._tickets.pop(ticket, None)
            self._purge_locked()
            TICKETS.set(len(self._tickets))
        return expires is not None and self._clock() < expires

    def outstanding(self) -> int:
        """Tickets neither used nor expired."""
        with self._lock:
            self._purge_locked()
            TICKETS.set(len(self._tickets))
            return len(self._tickets)

    def _purge_locked(self) -> None:
        now = self._clock()
        while self._tickets:
            ticket, expires = next(iter(self._tickets.items()))
            if expires > now:
                break
            del self._tickets[ticket]


class ViewerCount:
    """Open push connections and their tasks (what the gauges show, kept per app for tests)."""

    def __init__(self) -> None:
        self.viewers = 0
        self.tasks = 0
        self.frames_in_flight = 0

    @contextmanager
    def viewer(self) -> Iterator[None]:
        """Count one open connection for the block's duration."""
        self.viewers += 1
        VIEWERS.inc()
        try:
            yield
        finally:
            self.viewers -= 1
            VIEWERS.dec()

    @contextmanager
    def task(self) -> Iterator[None]:
        """Count one serving task for the block's duration."""
        self.tasks += 1
        VIEWER_TASKS.inc()
        try:
            yield
        finally:
            self.tasks -= 1
            VIEWER_TASKS.dec()

    @contextmanager
    def frame(self) -> Iterator[None]:
        """Count one frame being written for the block's duration."""
        self.frames_in_flight += 1
        FRAMES_IN_FLIGHT.inc()
        try:
            yield
        finally:
            self.frames_in_flight -= 1
            FRAMES_IN_FLIGHT.dec()

    def as_dict(self) -> dict[str, int]:
        return {"viewers": self.viewers, "tasks": self.tasks, "frames_in_flight": self.frames_in_flight}


@dataclass
class Subscription:
    """What one viewer looks at: the fleet, or one plant (with what it was already sent)."""

    view: str = "none"
    plant_id: str | None = None
    cursor: int = -1
    mark_id: int = -1
    episodes_sent: int = -1
    fresh: bool = True


class FrameCache:
    """The last plant frame built for each plant, reused by every viewer in the same position.

    At each tick of the common clock the first viewer of a plant notes the plant history's version, and
    every viewer of that tick reads the history only as far as it: a frame then depends only on what the
    viewer was sent before (its cursors), and viewers that agree on them get the same text. After one tick
    every viewer of a plant is in step (the same cursors), and stays so.
    """

    def __init__(self) -> None:
        self._frames: dict[str, tuple[tuple[Any, ...], str | None, tuple[int, int, int]]] = {}
        self._ticks: dict[str, tuple[int, tuple[int, int, int]]] = {}
        self.built = 0
        self.reused = 0

    def plant_text(self, controller: Any, subscription: Subscription, tick: int) -> str | None:
        """The JSON text of the viewer's next plant frame (None: nothing new), advancing its cursors.

        :param tick: the number of the common clock's tick this frame is for
        """
        noted = self._ticks.get(controller.plant_id)
        if noted is None or noted[0] != tick:
            noted = (tick, controller.telemetry.version)
            self._ticks[controller.plant_id] = noted
        version = noted[1]
        sent = (subscription.cursor, subscription.mark_id, subscription.episodes_sent, subscription.fresh)
        key = (*sent, version)
        cached = self._frames.get(controller.plant_id)
        if cached is not None and cached[0] == key:
            self.reused += 1
            subscription.cursor, subscription.mark_id, subscription.episodes_sent = cached[2]
            subscription.fresh = False
            return cached[1]
        frame = plant_frame(controller, subscription, version)
        self.built += 1
        text = json.dumps(frame, separators=(",", ":")) if frame is not None else None
        after = (subscription.cursor, subscription.mark_id, subscription.episodes_sent)
        self._frames[controller.plant_id] = (key, text, after)
        return text


def plant_summary(controller: Any) -> dict[str, Any]:
    """One plant's line in the fleet view: live state, last levels and reward, recent return."""
    ring = controller.telemetry
    summary = controller.live_view()
    latest = ring.latest()
    episodes = ring.episodes()
    current = ring.current_episode()
    summary["levels"] = latest["levels"] if latest else None
    summary["reward"] = latest["reward"] if latest else None
    summary["recent_return"] = episodes[-1]["return"] if episodes else None
    summary["recent_episode"] = episodes[-1]["episode"] if episodes else None
    summary["current_return"] = current["return"] if current else None
    summary["time"] = latest["time"] if latest else None
    return summary


def fleet_frame(controllers: list[Any]) -> dict[str, Any]:
    """The fleet view: every plant's summary in one frame."""
    plants = sorted((plant_summary(c) for c in controllers), key=lambda p: p["plant_id"])
    return {"type": "fleet", "plants": plants}


def plant_frame(
    controller: Any, subscription: Subscription, version: tuple[int, int, int] | None = None
) -> dict[str, Any] | None:
    """What is new for a plant viewer since its last frame (None when nothing is), advancing its cursors.

    :param version: read the history only as far as this :attr:`TelemetryRing.version` (the same for
        every viewer of one tick, so that viewers in step build the same frame); None: all of it
    """
    ring = controller.telemetry
    limit = MAX_SAMPLES_FIRST_FRAME if subscription.fresh else MAX_SAMPLES_PER_FRAME
    upto, marks_before = (version[0], version[1]) if version is not None else (None, None)
    samples, cursor = ring.since(subscription.cursor, limit=limit, upto=upto)
    marks = ring.marks(subscription.mark_id, before=marks_before)
    episodes = ring.episodes()
    if upto is not None:
        episodes = [episode for episode in episodes if episode["last_cursor"] < upto]
    last_episode = episodes[-1]["last_cursor"] if episodes else -1
    if not samples and not marks and not subscription.fresh and last_episode == subscription.episodes_sent:
        return None
    frame: dict[str, Any] = {
        "type": "plant",
        "plant_id": controller.plant_id,
        "reset": subscription.fresh,
        "live": controller.live_view(),
        "samples": samples,
        "cursor": cursor,
        "marks": marks,
        "current_episode": ring.current_episode(),
    }
    if subscription.fresh or last_episode != subscription.episodes_sent:
        frame["episodes"] = episodes
    subscription.cursor = cursor
    subscription.mark_id = marks[-1]["id"] if marks else subscription.mark_id
    subscription.episodes_sent = last_episode
    subscription.fresh = False
    return frame

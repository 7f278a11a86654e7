"""The write-behind outbox: every database write of the controller, retried while the database is away.

Control never waits for the database: writes are queued as work items and applied in order by one writer
thread, with backoff while the database is unreachable; an :class:`IdRef` stands for a row id that the
writer assigns later.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

from library_store.store import LibraryStore
from service import metrics
from simulator.backoff import Backoff

logger = logging.getLogger(__name__)

#: Errors that mean "the database is not reachable now" (retried by the outbox).
TRANSIENT_DB_ERRORS: tuple[type[BaseException], ...] = (
    OperationalError,
    InterfaceError,
    PoolTimeoutError,
    ConnectionError,
)

class IdRef:
    """An id that the database assigns later: provisional (negative) until the outbox has written it."""

    _provisional = itertools.count(-1, -1)
    _lock = threading.Lock()

    def __init__(self, value: int | None = None) -> None:
        with IdRef._lock:
            self.provisional = next(IdRef._provisional)
        self.value = value

    @property
    def id(self) -> int:
        """The real id when known, else the provisional one."""
        return self.value if self.value is not None else self.provisional


class OutboxTicket:
    """One queued write; ``done`` is set once it has been applied (or has failed for good)."""

    def __init__(self, label: str, work: Callable[[LibraryStore], Any], key: str | None) -> None:
        self.label = label
        self.work = work
        self.key = key
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the write; True if it was applied or failed for good within ``timeout``."""
        return self.done.wait(timeout)


class Outbox:
    """Ordered, retried writes to the library, applied by one writer thread.

    A write that fails because the database is unreachable (:data:`TRANSIENT_DB_ERRORS`) stays at the head
    of the queue and is retried with exponential backoff; the writes behind it wait, so their order is
    kept. Any other error is logged and that write is dropped (it would fail again). Writes submitted with
    a ``key`` replace a still-queued write with the same key (used for checkpoints and progress, where only
    the latest matters), which bounds the queue during a long outage.

    :param store: the library
    :param retry_initial_s: first retry delay
    :param retry_max_s: longest retry delay
    """

    def __init__(
        self, store: LibraryStore, *, retry_initial_s: float = 0.1, retry_max_s: float = 2.0
    ) -> None:
        self.store = store
        self.retry_initial_s = retry_initial_s
        self.retry_max_s = retry_max_s
        self._queue: deque[OutboxTicket] = deque()
        self._current: OutboxTicket | None = None
        self._cond = threading.Condition()
        self._ok = True
        self._stopping = False
        metrics.DATABASE_UP.set(1)
        self._thread = threading.Thread(target=self._run, name="ftc-outbox", daemon=True)
        self._thread.start()

    def submit(
        self, label: str, work: Callable[[LibraryStore], Any], *, key: str | None = None
    ) -> OutboxTicket:
        """Queue ``work(store)``; returns its ticket (a queued write with the same ``key`` is replaced)."""
        with self._cond:
            if key is not None:
                for ticket in self._queue:
                    if ticket.key == key:
                        ticket.work, ticket.label = work, label
                        return ticket
            ticket = OutboxTicket(label, work, key)
            self._queue.append(ticket)
            metrics.PENDING_WRITES.set(self._pending_locked())
            self._cond.notify_all()
            return ticket

    def _pending_locked(self) -> int:
        return len(self._queue) + (1 if self._current is not None else 0)

    def pending(self) -> int:
        """Writes not yet applied."""
        with self._cond:
            return self._pending_locked()

    def database_ok(self) -> bool:
        """False while the last attempted write failed because the database was unreachable."""
        return self._ok

    def note_database(self, ok: bool) -> None:
        """Record what a read found about the database (a failed read marks it down until a write works)."""
        self._ok = ok
        metrics.DATABASE_UP.set(1 if ok else 0)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every queued write is applied; True if the queue emptied within ``timeout``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._pending_locked():
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def close(self, timeout: float = 10.0) -> None:
        """Flush for up to ``timeout`` seconds, then stop the writer (what is left is logged as lost)."""
        flushed = self.flush(timeout)
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join(timeout=max(1.0, self.retry_max_s * 2))
        if not flushed:
            logger.error("outbox closed with %d library writes not applied", self.pending())

    def _run(self) -> None:
        backoff = Backoff(self.retry_initial_s, self.retry_max_s)
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                ticket = self._queue.popleft()
                self._current = ticket
            try:
                ticket.result = ticket.work(self.store)
            except TRANSIENT_DB_ERRORS as exc:
                if self._ok:
                    logger.warning("library database unreachable (%s): writes are queued", type(exc).__name__)
                self.note_database(False)
                with self._cond:
                    self._queue.appendleft(ticket)
                    self._current = None
                    metrics.PENDING_WRITES.set(self._pending_locked())
                    self._cond.wait(backoff.next_delay())
                continue
            except Exception as exc:  # noqa: BLE001 - a write that can never succeed is dropped, loudly
                logger.exception("library write %r failed and is dropped", ticket.label)
                ticket.error = exc
            else:
                if not self._ok:
                    logger.info("library database reachable again: flushing %d queued writes", self.pending())
                self.note_database(True)
                backoff.reset()
            ticket.done.set()
            with self._cond:
                self._current = None
                metrics.PENDING_WRITES.set(self._pending_locked())
                self._cond.notify_all()



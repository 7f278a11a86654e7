"""MPC on the identified twin, planned one step ahead in a process of its own.

Why: a control step flown by MPC (:class:`service.reuse.rules.ModelPredictive`: 64 valve patterns
rolled out over its look-ahead on the twin) costs 2-4 ms of small numpy calls. Planned in the serving
process, it holds the interpreter lock that long at every step: the MPC-flown steps' p99 was 10 ms under
load (target 5 ms) and every other plant's step waited behind it (the probe's p99 grew 2.4-7.4x while
another plant flew MPC; docs/performance.md).

How: when an MPC-flown step has chosen valves ``a`` for levels ``x``, the plant predicts the next levels
on the twin, ``x' = f(x, a)`` (one plant step, about 0.1 ms), and asks the planner process to plan for
``x'`` while the plant's next measurement is on its way. When that measurement arrives and lies within
``tolerance`` of ``x'`` (every level, metres), the step answers with that plan, at once when it is ready
(a *hit*). Otherwise (a reset, sensor noise, a twin that predicts imperfectly: a *miss*) it asks the
planner for a plan of the measured levels and waits for it; the serving process only waits, without
holding the interpreter lock. While none of the last few predictions came true (sensor noise), no plan
ahead is asked for. A planner that does not answer within ``wait_s``, or is not running (starting,
dead), is replaced by planning inline, as before (*inline*), so a step is never lost. A hit is the plan
for levels within ``tolerance`` of the measured ones (0.1 mm by default: no decision differed from an
inline plan in benchmarks/bench_mpc_planner.py); a miss is exactly the inline plan.

Protocol: one duplex pipe, pickled tuples. Serving -> planner: ``("plan", key, ticket, levels, config)``
(``config``: the MPC's fault parameters and look-ahead, sent with a key's first request, then None),
``("forget", key)``, ``("stop",)``. Planner -> serving: ``("ready",)`` once imported, ``("planned",
ticket, valves)`` (None: superseded or unknown key). The planner drains its pipe before planning and
plans only the newest request of each key (an older one is a plan ahead that missed).

One planner per controller (:class:`service.control.hub.ControllerHub`), started on first use, at the
serving process's priority (it is on the control path) but as batch work (:mod:`service.scheduling`:
without it, each request's ``send`` woke the planner onto the serving thread's CPU and the thread waited
out the plan, 3 ms at p90), a daemon that reads end-of-file and exits when the
serving process dies; ``FTC_MAX_MPC_PLANTS`` bounds the plants it plans for. Lockstep runs never use it.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import signal
import threading
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from simulator.plant import BatchParams, step_batch

logger = logging.getLogger(__name__)

#: Default most distance (m, every level) between a measurement and the predicted levels a plan was made
#: for, for the plan to fly.
PLAN_TOLERANCE = 1e-4
#: Default longest wait (s) for the planner's answer before the step plans inline.
PLAN_WAIT_S = 0.05
#: How long :meth:`MPCPlanner.stop` waits for the process.
STOP_WAIT_S = 5.0


@dataclass
class _Ticket:
    """One request's answer, filled by the receiver thread."""

    done: threading.Event = field(default_factory=threading.Event)
    valves: np.ndarray | None = None


class MPCPlanner:
    """The planner process and the serving side of its pipe (thread-safe)."""

    def __init__(self, name: str = "ftc-mpc-planner", cpus: frozenset[int] | None = None) -> None:
        from service.scheduling import place_helper

        context = multiprocessing.get_context("spawn")
        self._conn, child_conn = context.Pipe(duplex=True)
        self._process = context.Process(target=_serve, args=(child_conn, cpus), name=name, daemon=True)
        self._process.start()
        child_conn.close()  # only the child holds its end: its death reads as end-of-file here
        assert self._process.pid is not None
        self.pid: int = self._process.pid
        place_helper(self.pid, cpus=cpus)  # at once: its imports already run there
        self._lock = threading.Lock()
        self._tickets: dict[int, _Ticket] = {}
        self._numbers = itertools.count(1)
        self._keys = itertools.count(1)
        self._configured: set[int] = set()
        self._ready = threading.Event()
        self._dead = False
        self._stopping = False
        self._receiver = threading.Thread(target=self._receive_forever, name=f"{name}-receive", daemon=True)
        self._receiver.start()
        logger.info("MPC planner process started (pid %d)", self.pid)

    @property
    def alive(self) -> bool:
        """Whether the process runs and takes requests."""
        return not self._dead and not self._stopping and self._process.is_alive()

    @property
    def ready(self) -> bool:
        """Whether the process has started (imported numpy and the plant) and answers requests (from the
        receiver's flags alone, no system call: it is asked at every MPC step)."""
        return self._ready.is_set() and not self._dead and not self._stopping

    def wait_ready(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the process to start; whether it did."""
        return self._ready.wait(timeout) and self.alive

    def new_key(self) -> int:
        """A key for one MPC (one plant's flight): its configuration is sent with its first request."""
        return next(self._keys)

    def request(self, key: int, config: dict[str, Any], levels: np.ndarray) -> _Ticket | None:
        """Ask for the plan of ``levels`` (1, 6) with the key's MPC; None when the process is not running."""
        ticket = _Ticket()
        with self._lock:
            if self._dead or self._stopping:
                return None
            number = next(self._numbers)
            self._tickets[number] = ticket
            sent_config = None if key in self._configured else config
            try:
                self._conn.send(("plan", key, number, levels, sent_config))
            except (OSError, ValueError):
                self._tickets.pop(number, None)
                self._dead = True
                return None
            self._configured.add(key)
        return ticket

    def forget(self, key: int) -> None:
        """Drop one MPC's configuration in the process (its flight ended)."""
        with self._lock:
            if key not in self._configured or self._dead or self._stopping:
                return
            self._configured.discard(key)
            try:
                self._conn.send(("forget", key))
            except (OSError, ValueError):
                self._dead = True

    def stop(self, timeout: float = STOP_WAIT_S) -> None:
        """End the process (waits up to ``timeout`` s, then terminates it)."""
        with self._lock:
            self._stopping = True
            try:
                self._conn.send(("stop",))
            except (OSError, ValueError):
                pass
        self._process.join(timeout)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout)
        self._receiver.join(timeout)

    def _receive_forever(self) -> None:
        while True:
            try:
                message = self._conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # noqa: BLE001 - an unreadable message: treat the planner as lost
                logger.exception("unreadable message from the MPC planner %d", self.pid)
                break
            if message[0] == "ready":
                self._ready.set()
                continue
            _, number, valves = message
            with self._lock:
                ticket = self._tickets.pop(number, None)
            if ticket is not None:
                ticket.valves = valves
                ticket.done.set()
        with self._lock:
            self._dead = True
            tickets = list(self._tickets.values())
            self._tickets.clear()
        for ticket in tickets:  # waiting steps plan inline at once
            ticket.done.set()
        if not self._stopping:
            logger.error("the MPC planner process %d exited unexpectedly", self.pid)
        self._conn.close()


def mpc_config(mpc: Any) -> dict[str, Any]:
    """What the planner process needs to rebuild ``mpc`` (a single-fault ModelPredictive)."""
    return {"params": mpc.params, "horizon": mpc.horizon, "hold": mpc.hold, "gamma": mpc.gamma}


class PlannedMPC:
    """One plant's MPC flight through the planner: :meth:`act` answers a step (see the module docstring).

    ``counts`` says how each step was answered (``hit``, ``miss``, ``inline``). The prediction of the next
    levels is made here (one batched plant step of one row, about 0.1 ms), so a measurement is judged at
    once; a plan ahead is asked for only while predictions come true (one of the last ``RECENT``): with
    sensor noise none does, and each step asks for a plan of its measured levels without first waiting
    for a plan nobody will use. Used by one plant's controller under its lock, so not thread-safe.
    """

    name = "mpc"
    #: how many of the last predictions decide whether a plan ahead is asked for
    RECENT = 3

    def __init__(self, mpc: Any, planner: MPCPlanner | None, tolerance: float = PLAN_TOLERANCE,
                 wait_s: float = PLAN_WAIT_S) -> None:
        if tolerance < 0 or wait_s < 0:
            raise ValueError(f"tolerance and wait_s must be >= 0, got {tolerance}, {wait_s}")
        self.mpc = mpc
        self.planner = planner
        self.tolerance = float(tolerance)
        self.wait_s = float(wait_s)
        self.counts = {"hit": 0, "miss": 0, "inline": 0}
        self._key = planner.new_key() if planner is not None else 0
        self._config = mpc_config(mpc)
        self._one = BatchParams.repeat(mpc.params, 1)
        self._predicted: np.ndarray | None = None
        self._ahead: _Ticket | None = None
        self._came_true: deque[bool] = deque(maxlen=self.RECENT)

    def act(self, levels: np.ndarray, final: bool = False) -> np.ndarray:
        """Valves (6,) int8 for one plant's levels (6,); ``final``: the episode ends here (no plan ahead)."""
        x = np.asarray(levels, dtype=np.float64).reshape(1, -1)
        valves = self._planned(x)
        if valves is None:
            self.counts["inline"] += 1
            valves = np.asarray(self.mpc.act(x), dtype=np.int8).reshape(-1)
        self._predicted = self._ahead = None
        planner = self.planner
        if not final and planner is not None and planner.ready:
            self._predicted = np.array(step_batch(x, valves.reshape(1, -1), self._one).levels)
            if not self._came_true or any(self._came_true):
                self._ahead = planner.request(self._key, self._config, self._predicted)
        return valves

    def _planned(self, x: np.ndarray) -> np.ndarray | None:
        planner, predicted, ahead = self.planner, self._predicted, self._ahead
        if planner is None or not planner.ready:
            return None
        ticket = None
        if predicted is not None:
            came_true = float(np.max(np.abs(predicted - x))) <= self.tolerance
            self._came_true.append(came_true)
            if came_true and ahead is not None:
                ticket = ahead
        how = "hit" if ticket is not None else "miss"
        if ticket is None:
            ticket = planner.request(self._key, self._config, x)
        if ticket is None or not ticket.done.wait(self.wait_s) or ticket.valves is None:
            return None  # the planner is gone or behind: this step plans inline
        self.counts[how] += 1
        return np.asarray(ticket.valves, dtype=np.int8).reshape(-1)

    def close(self) -> None:
        """The flight ended: the planner forgets its MPC."""
        if self.planner is not None:
            self.planner.forget(self._key)


# ---------------------------------------------------------------------- the planner process itself
def _serve(conn: Connection, cpus: frozenset[int] | None = None) -> None:
    """The planner process: rebuild each key's MPC, answer the newest request of each key."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is the server's to handle; it stops us
    from service.scheduling import place_helper

    place_helper(cpus=cpus)  # a request that wakes us must not preempt the serving thread that sent it
    from service.reuse.rules import ModelPredictive

    mpcs: dict[int, Any] = {}

    def build(config: dict[str, Any]) -> Any:
        return ModelPredictive.from_params(config["params"], horizon=config["horizon"], hold=config["hold"],
                                           gamma=config["gamma"])

    try:
        conn.send(("ready",))
        while True:
            newest: dict[int, tuple[int, np.ndarray]] = {}
            messages = [conn.recv()]
            while conn.poll():
                messages.append(conn.recv())
            for message in messages:
                kind = message[0]
                if kind == "stop":
                    return
                if kind == "forget":
                    mpcs.pop(message[1], None)
                    continue
                _, key, number, levels, config = message
                if config is not None:
                    mpcs[key] = build(config)
                stale = newest.get(key)
                if stale is not None:  # superseded by a newer request of the same plant: nobody waits
                    conn.send(("planned", stale[0], None))
                newest[key] = (number, levels)
            for key, (number, levels) in newest.items():
                mpc = mpcs.get(key)
                valves = None if mpc is None else np.asarray(mpc.act(levels), dtype=np.int8).reshape(-1)
                conn.send(("planned", number, valves))
    except (EOFError, OSError):
        return  # the serving process is gone

"""MPC on the identified twin, planned one step ahead in a process of its own.

Why: a control step flown by MPC (:class:`service.reuse.rules.ModelPredictive`: 64 valve patterns
rolled out over its look-ahead on the twin) costs 2-4 ms of small numpy calls. Planned in the serving
process, it holds the interpreter lock that long at every step: the MPC-flown steps' p99 was 10 ms under
load (target 5 ms) and every other plant's step waited behind it (the probe's p99 grew 2.4-7.4x while
another plant flew MPC; docs/performance.md).

How: when an MPC-flown step has chosen valves ``a`` for levels ``x``, the plant asks the planner process to
predict the next levels on the twin, ``x' = f(x, a)``, and to plan for ``x'`` while the plant's next
measurement is on its way. When that measurement arrives and lies within ``tolerance`` of ``x'`` (every
level, metres), the step answers with the plan at once (a *hit*). Otherwise (a reset, sensor noise, a
twin that predicts imperfectly: a *miss*) it asks the planner for a plan for the measured levels and waits
for it; the serving process only waits, without holding the interpreter lock. A planner that does not
answer within ``wait_s``, or is not running (starting, dead), is replaced by planning inline, as before
(*inline*), so a step is never lost. With ``tolerance`` 0 a hit is exactly the plan an inline step would
have made; the default, 0.1 mm, changed no decision in the benchmark (benchmarks/bench_mpc_planner.py).

Protocol: one duplex pipe, pickled tuples. Serving -> planner: ``("plan", key, ticket, levels, valves,
config)`` (``valves`` None: plan for ``levels``; else predict the next levels from them and plan for
those; ``config`` the MPC's fault parameters and look-ahead, sent once per key, then None), ``("forget",
key)``, ``("stop",)``. Planner -> serving: ``("ready",)`` once imported, ``("planned", ticket, levels,
valves)`` (the levels planned for). The planner drains its pipe before planning and plans only the newest
request of each key (older ones are stale: their steps have been answered).

One planner per controller (:class:`service.control.hub.ControllerHub`), started on first use, at the
serving process's priority (it is on the control path), a daemon that reads end-of-file and exits when the
serving process dies; ``FTC_MAX_MPC_PLANTS`` bounds the plants it plans for. Lockstep runs never use it.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import signal
import threading
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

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
    levels: np.ndarray | None = None
    valves: np.ndarray | None = None


class MPCPlanner:
    """The planner process and the serving side of its pipe (thread-safe)."""

    def __init__(self, name: str = "ftc-mpc-planner") -> None:
        context = multiprocessing.get_context("spawn")
        self._conn, child_conn = context.Pipe(duplex=True)
        self._process = context.Process(target=_serve, args=(child_conn,), name=name, daemon=True)
        self._process.start()
        child_conn.close()  # only the child holds its end: its death reads as end-of-file here
        assert self._process.pid is not None
        self.pid: int = self._process.pid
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
        """Whether the process has started (imported numpy and the plant) and answers requests."""
        return self._ready.is_set() and self.alive

    def wait_ready(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the process to start; whether it did."""
        return self._ready.wait(timeout) and self.alive

    def new_key(self) -> int:
        """A key for one MPC (one plant's flight): its configuration is sent with its first request."""
        return next(self._keys)

    def request(self, key: int, config: dict[str, Any], levels: np.ndarray,
                valves: np.ndarray | None) -> _Ticket | None:
        """Ask for a plan (see the module docstring); None when the process is not running."""
        ticket = _Ticket()
        with self._lock:
            if self._dead or self._stopping:
                return None
            number = next(self._numbers)
            self._tickets[number] = ticket
            sent_config = None if key in self._configured else config
            try:
                self._conn.send(("plan", key, number, levels, valves, sent_config))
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
            _, number, levels, valves = message
            with self._lock:
                ticket = self._tickets.pop(number, None)
            if ticket is not None:
                ticket.levels, ticket.valves = levels, valves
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

    ``counts`` says how each step was answered (``hit``, ``miss``, ``inline``). Used by one plant's
    controller under its lock, so not thread-safe itself.
    """

    name = "mpc"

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
        self._ahead: _Ticket | None = None

    def act(self, levels: np.ndarray, final: bool = False) -> np.ndarray:
        """Valves (6,) int8 for one plant's levels (6,); ``final``: the episode ends here (no plan ahead)."""
        x = np.asarray(levels, dtype=np.float64).reshape(1, -1)
        valves = self._planned(x)
        if valves is None:
            self.counts["inline"] += 1
            valves = np.asarray(self.mpc.act(x), dtype=np.int8).reshape(-1)
        self._ahead = None
        if not final and self.planner is not None and self.planner.ready:
            self._ahead = self.planner.request(self._key, self._config, x, valves.reshape(1, -1))
        return valves

    def _planned(self, x: np.ndarray) -> np.ndarray | None:
        planner, ahead = self.planner, self._ahead
        if planner is None or not planner.ready:
            return None
        if ahead is not None:
            if not ahead.done.wait(self.wait_s):
                return None  # the planner is behind: this step plans inline
            if ahead.levels is not None and ahead.valves is not None \
                    and float(np.max(np.abs(ahead.levels - x))) <= self.tolerance:
                self.counts["hit"] += 1
                return np.asarray(ahead.valves, dtype=np.int8).reshape(-1)
        ticket = planner.request(self._key, self._config, x, None)
        if ticket is None or not ticket.done.wait(self.wait_s) or ticket.valves is None:
            return None
        self.counts["miss"] += 1
        return np.asarray(ticket.valves, dtype=np.int8).reshape(-1)

    def close(self) -> None:
        """The flight ended: the planner forgets its MPC."""
        if self.planner is not None:
            self.planner.forget(self._key)


# ---------------------------------------------------------------------- the planner process itself
def _serve(conn: Connection) -> None:
    """The planner process: rebuild each key's MPC, answer the newest request of each key."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is the server's to handle; it stops us
    from service.reuse.rules import ModelPredictive
    from simulator.plant import BatchParams, step_batch

    mpcs: dict[int, tuple[Any, Any]] = {}

    def build(config: dict[str, Any]) -> tuple[Any, Any]:
        mpc = ModelPredictive(horizon=config["horizon"], hold=config["hold"], gamma=config["gamma"])
        mpc.params = config["params"]
        return mpc, BatchParams.repeat(config["params"], 1)

    try:
        conn.send(("ready",))
        while True:
            newest: dict[int, tuple[Any, ...]] = {}
            messages = [conn.recv()]
            while conn.poll():
                messages.append(conn.recv())
            for message in messages:
                kind = message[0]
                if kind == "stop":
                    return
                if kind == "forget":
                    mpcs.pop(message[1], None)
                    newest.pop(message[1], None)
                    continue
                _, key, number, levels, valves, config = message
                if config is not None:
                    mpcs[key] = build(config)
                stale = newest.get(key)
                if stale is not None:  # answered by the step itself meanwhile: nobody waits for it
                    conn.send(("planned", stale[0], None, None))
                newest[key] = (number, levels, valves)
            for key, (number, levels, valves) in newest.items():
                if key not in mpcs:
                    conn.send(("planned", number, None, None))
                    continue
                mpc, one = mpcs[key]
                x = levels if valves is None else step_batch(levels, valves, one).levels
                x = np.array(x, dtype=np.float64)
                conn.send(("planned", number, x, np.asarray(mpc.act(x), dtype=np.int8)))
    except (EOFError, OSError):
        return  # the serving process is gone

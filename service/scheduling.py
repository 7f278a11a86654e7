"""Where and how the controller's helper processes (the PPO learner, the rehearsals, the MPC planner) run:
as batch work, on CPUs that leave one to the serving process.

Why: each helper sleeps in ``recv`` until the serving process writes it a message, then computes for
milliseconds (an MPC plan, a PPO update, a rehearsal's steps). On Linux (EEVDF, measured on 6.18 on the
2-core machine) the woken helper ran on the writer's CPU: the serving thread's ``send`` to the MPC
planner lasted 1.2 ms at the median and 3.4-3.6 ms at p90-p99 (a 3 ms plan), and every other plant's step
that arrived meanwhile waited for the plan. Under ``SCHED_BATCH`` a woken helper does not preempt the
thread that woke it (the same send: 0.13-0.26 ms; a lower nice value alone did not stop it, p99 2.4-3.4
ms). That was not enough inside the server: the plans still landed on the CPU that the event loop and the
plants' steps needed, and the other plants' step p99 stayed 4-6x its idle value while a plant flew MPC
during a rehearsal; with the helpers kept off one CPU it was 1.5-1.7x (docs/performance.md, "The control
step during a rehearsal"). So by default (``FTC_HELPER_CPUS=auto``) the helpers run on every CPU the
server may use but the first, when it may use two or more.

``FTC_BACKGROUND_SCHEDULING=idle`` makes the learner and the rehearsals ``SCHED_IDLE`` instead (the
planner, on the control path, stays batch): a serving thread woken on their CPU then preempts them at
once, which lowered the other plants' step p99 beside a plant flying MPC while it rehearsed from
2.1-3.6x to 1.6x its idle value on Linux 7.3; it is not the default because idle work gets almost no
CPU where anything else runs on the machine.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable

logger = logging.getLogger(__name__)

#: ``FTC_HELPER_CPUS`` values that are not CPU lists.
AUTO, ANY = "auto", "any"
#: ``FTC_BACKGROUND_SCHEDULING`` values: the scheduling class of the background helpers (learner, rehearsals)
BATCH, IDLE = "batch", "idle"


def available_cpus() -> frozenset[int]:
    """The CPUs this process may run on (all of them where the platform cannot say)."""
    try:
        return frozenset(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return frozenset(range(os.cpu_count() or 1))


def parse_cpu_list(text: str) -> frozenset[int]:
    """CPUs from a list such as ``1,3-5`` (the form of ``taskset -c``); ValueError when malformed."""
    cpus: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            raise ValueError(f"an empty entry in the CPU list {text!r}")
        first, _, last = part.partition("-")
        try:
            low, high = int(first), int(last) if last else int(first)
        except ValueError:
            raise ValueError(f"{part!r} in the CPU list {text!r} is not a CPU or a range a-b") from None
        if low < 0 or high < low:
            raise ValueError(f"{part!r} in the CPU list {text!r} is not a range of CPU numbers")
        cpus.update(range(low, high + 1))
    return frozenset(cpus)


def resolve_helper_cpus(spec: str, available: Iterable[int] | None = None) -> frozenset[int] | None:
    """The CPUs the helper processes are kept on (None: wherever the kernel puts them).

    ``auto``: every CPU in ``available`` (this process's, by default) but the lowest, when there are two
    or more, else None; ``any``: None; a CPU list (``1,3-5``): those CPUs, which must all be available.
    Raises ValueError for anything else, naming what is wrong."""
    pool = frozenset(available) if available is not None else available_cpus()
    value = spec.strip().lower()
    if value == ANY:
        return None
    if value == AUTO:
        return pool - {min(pool)} if len(pool) >= 2 else None
    cpus = parse_cpu_list(value)
    missing = sorted(cpus - pool)
    if missing:
        raise ValueError(f"CPUs {missing} are not available to this process (available: {sorted(pool)})")
    return cpus


def _tasks(pid: int) -> list[int]:
    """The thread ids of process ``pid`` (0: this one); just ``[pid]`` where /proc cannot say."""
    try:
        return [int(tid) for tid in os.listdir(f"/proc/{pid or 'self'}/task")]
    except OSError:
        return [pid]


def place_helper(pid: int = 0, nice: int | None = None, cpus: Iterable[int] | None = None,
                 policy: str = BATCH) -> bool:
    """Make process ``pid`` (0: this one; every thread it has, and the threads they start later) batch
    work (``SCHED_BATCH``; ``policy="idle"``: ``SCHED_IDLE``, which runs only on CPU time no other task
    wants and is preempted at once by any that wakes), at ``nice`` when given (``SCHED_IDLE`` ignores it)
    and on ``cpus`` when given. What the platform lacks or does not permit is left as it was; returns
    whether the policy was set."""
    if policy not in (BATCH, IDLE):
        raise ValueError(f"scheduling policy {policy!r}: expected {BATCH!r} or {IDLE!r}")
    batch = getattr(os, "SCHED_IDLE" if policy == IDLE else "SCHED_BATCH", None)
    placed = batch is not None
    for tid in _tasks(pid):
        if nice is not None:
            try:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
            except (AttributeError, OSError):  # not Linux/Unix, not permitted, or the thread has ended
                logger.debug("could not set the nice value of thread %d to %d", tid, nice)
        if batch is not None:
            try:
                os.sched_setscheduler(tid, batch, os.sched_param(0))
            except (AttributeError, OSError):
                placed = False
        if cpus is not None:
            try:
                os.sched_setaffinity(tid, set(cpus))
            except (AttributeError, OSError):
                logger.debug("could not keep thread %d on CPUs %s", tid, sorted(cpus))
    return placed

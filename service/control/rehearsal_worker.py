"""The controller's rehearsals: :func:`~service.control.rehearsal.rehearse` as a job, run in a process of
its own (or inline in lockstep), bounded in wall time, capped in number.

Why a process: a rehearsal is minutes of small torch and numpy calls (PPO on the twin, MPC for the
imitation, evaluations). As a thread of the serving process it would hold the interpreter lock between
kernels and the control steps' latency tail would grow while it runs (the learner process exists for the
same reason, :mod:`service.rl.learner_process`). Why not the learner process: it serialises the PPO updates
of every adapting plant, and a rehearsal of tens of seconds would stall all of them. So each of the
``settings.max_rehearsals`` slots has a rehearsal process of its own at a lower priority (nice
+``LEARNER_NICE``, batch scheduling as :mod:`service.scheduling` says, one thread per pool), started at
a fault event and reused: its start-up (a fresh interpreter importing torch) takes seconds, and up to
minutes at nice +15 on a loaded machine, so it
overlaps buffering and ranking. A process is killed when its rehearsal is no longer wanted (the adaptation
superseded, the controller closing) or overruns its wall bound by more than a grace. A wait for a process
still starting counts in the rehearsal's recorded wall time (``process_wall_s``) and is taken out of its
own bound (``wall_s``).

The job carries the start policy (an SB3 zip), the identification, the buffer and the knobs; the outcome
carries the rehearsed policy (an SB3 zip), its numbers and its score by the ranking's own scorer (the
``twin`` scorer with the ranking's settings, on the same posterior draw and start states), so the gate
compares the rehearsed policy with the ranking's rules and extant policy on one scale.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from typing import Any

from service.scheduling import BATCH

logger = logging.getLogger(__name__)

#: How often a waiting caller checks whether the rehearsal is still wanted (s).
POLL_S = 0.05
#: How long past its wall bound a rehearsal process may run before it is killed: its start-up, the last
#: rollout and the final evaluation may overrun the bound (checked between rollouts).
GRACE_S = 30.0
#: Part of the wall bound kept back, inside the process, for what follows the rehearsal proper (the
#: final score on the ranking's scorer, serialising the policy).
SCORE_RESERVE = 0.1


class RehearsalError(RuntimeError):
    """The rehearsal failed (it raised in its process, or the process died)."""


class RehearsalTimeout(RehearsalError):
    """The rehearsal's process overran its wall bound and the grace: it was killed."""


class RehearsalCancelled(RuntimeError):
    """The rehearsal was no longer wanted (its adaptation ended): its process was killed."""


@dataclass(frozen=True)
class RehearsalJob:
    """What a rehearsal needs (picklable: it travels to the rehearsal process).

    :param start: the start policy, an SB3 zip of the one configuration
    :param start_name: its name (for the record)
    :param identification: the twin's posterior (a ``service.reuse.identification.Identification``)
    :param buffer: the adaptation's buffer (start states of the rehearsal and of the score)
    :param settings: the rehearsal's knobs (``service.control.rehearsal.RehearsalSettings``)
    :param score_settings: the ranking's ``twin`` scorer settings (``TwinScoreSettings``)
    """

    start: bytes
    start_name: str
    identification: Any
    buffer: Any
    settings: Any
    score_settings: Any


@dataclass(frozen=True)
class RehearsalOutcome:
    """What a rehearsal returns: the rehearsed policy (``archive``, an SB3 zip), its numbers (``record``,
    JSON-ready) and its score and interval by the ranking's scorer."""

    archive: bytes
    record: dict[str, Any]
    score: float
    interval: tuple[float, float]


def run_job(job: RehearsalJob) -> RehearsalOutcome:
    """Rehearse ``job.start`` on the twin and score the result with the ranking's scorer (in this process)."""
    from library_store import serialization
    from service.control.pipeline import plain_json
    from service.control.rehearsal import rehearse
    from service.reuse.scorers import Candidate
    from service.reuse.twin_scorer import TwinScorer

    model = serialization.load_ppo(job.start)
    rehearsal = rehearse(model, job.identification, job.settings, buffer=job.buffer)
    scorer = TwinScorer(job.score_settings)
    result = scorer.score([Candidate(None, rehearsal.model, "rehearsed")], job.buffer,
                          identification=job.identification)
    record = rehearsal.to_dict()
    record.pop("history", None)  # one entry per evaluation: kept in the logs, not in the adaptation
    record.pop("settings", None)
    record.update(start=job.start_name, twin_return_before=rehearsal.before.low,
                  twin_return_after=rehearsal.after.low)
    interval = result.intervals[0] if result.intervals else (result.scores[0], result.scores[0])
    return RehearsalOutcome(
        serialization.model_to_bytes(rehearsal.model), plain_json(record), float(result.scores[0]),
        (float(interval[0]), float(interval[1])),
    )


def _serve(conn: Connection, nice: int, cpus: frozenset[int] | None = None, policy: str = BATCH) -> None:
    """A rehearsal process: for each ``(payload, started_at)`` received, run the job and send back
    ``("ok", outcome)`` or ``("error", traceback)``; ends on ``None`` or when the controller is gone.

    ``payload`` is the pickled :class:`RehearsalJob`, unpickled here after the thread pools are limited to
    one thread (on a loaded machine a pool of one thread per core made a one-second rehearsal take a
    minute). ``started_at`` (``time.time()`` when the controller sent the job): the wait so far is taken
    out of the rehearsal's wall bound, so the bound is the controller's wait.
    """
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[variable] = "1"
    from service.scheduling import place_helper

    place_helper(0, nice, cpus, policy)
    import torch

    torch.set_num_threads(1)
    conn.send(("ready", None))
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return  # the controller is gone
        if message is None:
            return
        payload, started_at = message
        try:
            job: RehearsalJob = pickle.loads(payload)
            wall = float(job.settings.wall_s) * (1 - SCORE_RESERVE) - (time.time() - started_at)
            job = replace(job, settings=replace(job.settings, wall_s=max(0.0, wall)))
            outcome: tuple[str, Any] = ("ok", run_job(job))
        except Exception:  # noqa: BLE001 - reported to the controller, which goes on without the rehearsal
            outcome = ("error", traceback.format_exc())
        try:
            conn.send(outcome)
        except (OSError, ValueError):
            return


class _Worker:
    """One rehearsal process and the controller's end of its pipe."""

    def __init__(self, nice: int, cpus: frozenset[int] | None = None, policy: str = BATCH) -> None:
        from service.scheduling import place_helper

        context = multiprocessing.get_context("spawn")
        self.conn, child = context.Pipe(duplex=True)
        self.process = context.Process(target=_serve, args=(child, nice, cpus, policy), name="ftc-rehearsal",
                                       daemon=True)
        self.process.start()
        child.close()
        if self.process.pid is not None:
            place_helper(self.process.pid, nice, cpus, policy)  # at once: its imports already run there
        self.ready = False

    @property
    def pid(self) -> int | None:
        return self.process.pid

    def stop(self) -> None:
        """End the process at once (whatever it is doing) and close the pipe."""
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5.0)
            if self.process.is_alive():
                self.process.kill()
                self.process.join(5.0)
        self.conn.close()


class RehearsalRunner:
    """Runs the controller's rehearsals, at most ``slots`` at once (thread-safe).

    Outside ``in_process`` each slot has a rehearsal process, started on first need or by :meth:`warm`
    (at a fault event, so that its start-up, seconds of importing torch, overlaps buffering and ranking)
    and reused by the next rehearsal; one that is cancelled or overruns is killed, and a new one starts
    for the next rehearsal.

    :param slots: most rehearsals at once (``settings.max_rehearsals``); a caller past it is refused
        (:meth:`acquire` returns False) rather than queued, so a fault's swap is never delayed by another's
    :param in_process: run each job in the calling thread (lockstep: reproducible, nothing killed)
    :param nice_increment: how much lower than the serving process's the rehearsal processes' priority is
    :param cpus: the CPUs the rehearsal processes are kept on (None: anywhere; ``FTC_HELPER_CPUS``)
    :param policy: their scheduling class, ``batch`` or ``idle`` (``FTC_BACKGROUND_SCHEDULING``;
        service.scheduling)
    """

    def __init__(self, slots: int, *, in_process: bool = False, nice_increment: int | None = None,
                 cpus: frozenset[int] | None = None, policy: str = BATCH) -> None:
        if slots < 0:
            raise ValueError(f"slots must be >= 0, got {slots}")
        from service.rl.ppo_update import LEARNER_NICE

        self.slots = int(slots)
        self.in_process = in_process
        self.nice_increment = LEARNER_NICE if nice_increment is None else int(nice_increment)
        self.cpus = cpus
        self.policy = policy
        self._lock = threading.Lock()
        self._running = 0
        self._idle: list[_Worker] = []
        self._busy: set[_Worker] = set()
        self._closed = False

    @property
    def running(self) -> int:
        """Rehearsals holding a slot now."""
        return self._running

    @property
    def pids(self) -> list[int]:
        """Process ids of the rehearsal processes (idle or rehearsing)."""
        with self._lock:
            return [w.pid for w in [*self._idle, *self._busy] if w.pid is not None]

    @property
    def rehearsing_pids(self) -> list[int]:
        """Process ids of the rehearsal processes running a rehearsal now."""
        with self._lock:
            return [w.pid for w in self._busy if w.pid is not None]

    def _nice(self) -> int:
        try:
            return os.getpriority(os.PRIO_PROCESS, 0) + self.nice_increment
        except (AttributeError, OSError):
            return self.nice_increment

    def warm(self) -> None:
        """Start the rehearsal processes the free slots lack (no-op in process, or when closed)."""
        if self.in_process:
            return
        with self._lock:
            if self._closed:
                return
            missing = self.slots - self._running - len(self._idle)
            for _ in range(max(0, missing)):
                self._idle.append(_Worker(self._nice(), self.cpus, self.policy))

    def acquire(self) -> bool:
        """Take a slot; False when ``slots`` rehearsals already run (or the runner is closed)."""
        with self._lock:
            if self._closed or self._running >= self.slots:
                return False
            self._running += 1
            return True

    def release(self) -> None:
        """Give a slot back (after :meth:`run`, whatever its outcome)."""
        with self._lock:
            self._running = max(0, self._running - 1)

    def run(
        self, job: RehearsalJob, *, cancelled: Callable[[], bool] = lambda: False,
        grace_s: float | None = None,
    ) -> tuple[RehearsalOutcome, float]:
        """Run ``job`` (a slot must be held) and return its outcome and the wall seconds it took in all.

        Outside ``in_process`` the job runs in a rehearsal process, whose rehearsal is bounded by
        ``job.settings.wall_s`` less the wait so far (the process's start-up, when it was not warm); the
        process is killed when ``cancelled()`` turns true (checked every ``POLL_S``) or when the job runs
        ``grace_s`` (None: ``GRACE_S``) past ``wall_s``.

        :raises RehearsalCancelled: ``cancelled()`` turned true
        :raises RehearsalTimeout: the process overran its bound and the grace
        :raises RehearsalError: the rehearsal raised, or its process died
        """
        started = time.perf_counter()
        if self.in_process:
            return run_job(job), time.perf_counter() - started
        wall = float(job.settings.wall_s)
        grace_s = GRACE_S if grace_s is None else float(grace_s)
        payload = pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL)
        with self._lock:
            if self._closed:
                raise RehearsalCancelled("the controller is closing")
            worker = self._idle.pop() if self._idle else _Worker(self._nice(), self.cpus, self.policy)
            self._busy.add(worker)
        keep = False
        sent = False
        try:
            while True:
                if worker.ready and not sent:  # a large job is sent only once the process reads it
                    worker.conn.send((payload, time.time()))
                    sent = True
                if not worker.conn.poll(POLL_S):
                    if cancelled() or self._closed:
                        raise RehearsalCancelled("the rehearsal is no longer wanted")
                    if time.perf_counter() - started > wall + grace_s:
                        raise RehearsalTimeout(
                            f"the rehearsal ran past its bound of {wall:g} s and a grace of {grace_s:g} s"
                        )
                    if not worker.process.is_alive() and not worker.conn.poll(0):
                        raise RehearsalError(
                            f"the rehearsal process exited (exit code {worker.process.exitcode})"
                        )
                    continue
                try:
                    kind, outcome = worker.conn.recv()
                except (EOFError, OSError) as exc:
                    raise RehearsalError(
                        f"the rehearsal process exited (exit code {worker.process.exitcode})"
                    ) from exc
                if kind == "ready":
                    worker.ready = True
                    continue
                keep = True  # the process is done with this job: the next rehearsal may use it
                if kind != "ok":
                    raise RehearsalError(f"the rehearsal failed in its process:\n{outcome}")
                return outcome, time.perf_counter() - started
        except (OSError, ValueError) as exc:  # the pipe broke: the process is gone
            raise RehearsalError(f"the rehearsal process is gone ({exc})") from exc
        finally:
            with self._lock:
                self._busy.discard(worker)
                if keep and not self._closed:
                    self._idle.append(worker)
                else:
                    keep = False
            if not keep:
                worker.stop()

    def close(self) -> None:
        """Refuse new rehearsals and stop the processes (a running rehearsal's caller gets
        :class:`RehearsalCancelled`)."""
        with self._lock:
            self._closed = True
            workers, self._idle = [*self._idle, *self._busy], []
        for worker in workers:
            if worker.process.is_alive():
                logger.info("stopping rehearsal process %s", worker.pid)
            worker.stop()

"""The PPO learner of online fine-tuning, in a process of its own.

Why a process: a PPO update is hundreds of small torch calls, each holding the interpreter lock between
kernels. As a thread of the serving process it made every control step wait for the lock now and then, and
the step latency's tail doubled while an update ran. In its own process it shares no lock with the steps;
it only competes for a CPU core, and it runs at a lower priority (nice +``LEARNER_NICE``, one torch
thread) as batch work (:mod:`service.scheduling`: a rollout that wakes it does not preempt the serving
thread that sent it), so the kernel favours the steps.

Why one process for all the plants of a controller rather than one per adapting plant: on a machine with
few cores, two updates running at once would only share the same cores; one learner bounds the CPU that
learning takes (one core) and the memory (one torch runtime, a few hundred MB, instead of one per plant),
and its start-up (importing torch and SB3, seconds of CPU) is paid once, not at every fault event. The cost
is that the updates of several adapting plants queue behind one another; each plant's backlog is still
bounded by its tuner (``max_pending_rollouts``, the rest dropped and counted).

Protocol: one duplex pipe, pickled tuples, in order.

* serving process -> learner: ``("open", channel, archive, config)`` (an SB3 zip: weights *and* optimizer
  state), ``("rollout", channel, rollout)``, ``("close", channel, discard)``, ``("stop",)``;
* learner -> serving process: ``("update", channel, report, state)`` with ``state`` the policy weights,
  optimizer state and counters as numpy arrays (:func:`service.rl.ppo_update.model_state`), plus the SB3
  archive after the updates the channel asked for (``archive_every``: the controller's checkpoints),
  ``("error", channel, traceback)`` when an update raised, ``("closed", channel)``.

The serving process writes from a sender thread (a full pipe never blocks a control step) and reads in a
receiver thread, which hands each message to the tuner that opened the channel. The learner drains the pipe
before each update, so a channel closed with ``discard`` skips its rollouts not yet started.

The learner never outlives the server: it is a daemon process (terminated at interpreter exit), and when
the serving process dies without a word (SIGKILL), the learner's end of the pipe reads end-of-file and it
exits. If the learner dies, every tuner it served is told (``"died"``) and fails with
:class:`LearnerProcessError`; the next tuner gets a new process (:class:`service.control.hub.ControllerHub`).
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import os
import signal
import threading
import traceback
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from service.scheduling import BATCH, place_helper

logger = logging.getLogger(__name__)

#: ``handler(kind, payload)``: kind ``update`` (payload ``(report, state)``), ``error`` and ``died``
#: (payload a :class:`LearnerProcessError`), ``closed`` (payload None).
Handler = Callable[[str, Any], None]
#: How long :meth:`LearnerProcess.stop` waits for the process after asking it to stop, by default.
STOP_WAIT_S = 10.0


class LearnerProcessError(RuntimeError):
    """The learner process failed: an update raised an exception there, or the process died."""


class LearnerProcess:
    """A learner process and the serving side of its pipe (thread-safe).

    :param name: process name (shown by ``ps``)
    :param nice_increment: how much lower than the serving process's its priority is (default
        ``service.rl.ppo_update.LEARNER_NICE``)
    :param cpus: the CPUs it is kept on (None: wherever the kernel puts it; ``FTC_HELPER_CPUS``)
    :param policy: its scheduling class, ``batch`` or ``idle`` (``FTC_BACKGROUND_SCHEDULING``;
        service.scheduling)
    """

    def __init__(self, name: str = "ftc-learner", nice_increment: int | None = None,
                 cpus: frozenset[int] | None = None, policy: str = BATCH) -> None:
        from service.rl.ppo_update import LEARNER_NICE

        increment = LEARNER_NICE if nice_increment is None else nice_increment
        try:
            nice = os.getpriority(os.PRIO_PROCESS, 0) + increment
        except (AttributeError, OSError):
            nice = increment
        context = multiprocessing.get_context("spawn")
        self._conn, child_conn = context.Pipe(duplex=True)
        self._process = context.Process(target=_serve, args=(child_conn, nice, cpus, policy), name=name,
                                             daemon=True)
        self._process.start()
        child_conn.close()  # only the child holds its end: its death reads as end-of-file here
        assert self._process.pid is not None
        self.pid: int = self._process.pid
        place_helper(self.pid, nice, cpus, policy)  # at once, so the child's imports already run there
        self._cond = threading.Condition()
        self._outgoing: deque[tuple[Any, ...]] = deque()
        self._handlers: dict[int, Handler] = {}
        self._channels = itertools.count(1)
        self._dead: LearnerProcessError | None = None
        self._stopping = False
        self._sender = threading.Thread(target=self._send_forever, name=f"{name}-send", daemon=True)
        self._receiver = threading.Thread(target=self._receive_forever, name=f"{name}-receive", daemon=True)
        self._sender.start()
        self._receiver.start()
        logger.info("learner process started (pid %d, nice %d)", self.pid, nice)

    # ------------------------------------------------------------------ serving side
    @property
    def alive(self) -> bool:
        """Whether the process runs and takes new channels."""
        return self._dead is None and not self._stopping and self._process.is_alive()

    def open(self, handler: Handler, archive: bytes, config: dict[str, Any]) -> int:
        """Start learning for one tuner from ``archive`` (an SB3 zip); returns the channel's number.

        :raises LearnerProcessError: when the process is no longer running
        """
        with self._cond:
            if self._dead is not None or self._stopping:
                raise LearnerProcessError(f"the learner process (pid {self.pid}) is not running")
            channel = next(self._channels)
            self._handlers[channel] = handler
            self._outgoing.append(("open", channel, archive, config))
            self._cond.notify_all()
        return channel

    def submit(self, channel: int, rollout: Any) -> bool:
        """Queue a rollout for the channel's next update; False when the process is gone (nothing queued)."""
        with self._cond:
            if self._dead is not None or channel not in self._handlers:
                return False
            self._outgoing.append(("rollout", channel, rollout))
            self._cond.notify_all()
        return True

    def close_channel(self, channel: int, discard: bool) -> None:
        """Close a channel: after its queued rollouts, or (``discard``) dropping those not yet started.

        The channel's handler gets ``closed`` once the learner has let go of it (or ``died``).
        """
        with self._cond:
            if self._dead is not None or channel not in self._handlers:
                return
            if discard:
                kept = [m for m in self._outgoing if not (m[0] == "rollout" and m[1] == channel)]
                self._outgoing = deque(kept)
            self._outgoing.append(("close", channel, discard))
            self._cond.notify_all()

    def stop(self, timeout: float | None = STOP_WAIT_S) -> None:
        """Ask the process to end (what is queued is dropped); wait up to ``timeout`` s, then terminate it.

        ``timeout=0`` only asks; the process ends by itself after the update it may be running.
        """
        with self._cond:
            self._stopping = True
            self._outgoing.clear()
            self._outgoing.append(("stop",))
            self._cond.notify_all()
        if timeout == 0:
            return
        self._process.join(timeout)
        if self._process.is_alive():
            logger.warning("learner process %d did not stop in time: terminating it", self.pid)
            self._process.terminate()
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(5.0)
        self._receiver.join(5.0)

    def _send_forever(self) -> None:
        while True:
            with self._cond:
                while not self._outgoing and self._dead is None:
                    self._cond.wait()
                if self._dead is not None:
                    return
                message = self._outgoing.popleft()
            try:
                self._conn.send(message)
            except (OSError, ValueError):  # the pipe is closed: the receiver reports the death
                return
            if message[0] == "stop":
                return

    def _receive_forever(self) -> None:
        while True:
            try:
                message = self._conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # noqa: BLE001 - a message that cannot be read: treat the learner as lost
                logger.exception("unreadable message from the learner process %d", self.pid)
                break
            kind, channel = message[0], message[1]
            with self._cond:
                handler = self._handlers.get(channel)
                if kind == "closed":
                    self._handlers.pop(channel, None)
            if handler is None:
                continue
            if kind == "update":
                payload: Any = (message[2], message[3])
            elif kind == "error":
                self._drop_channel(channel)
                payload = LearnerProcessError(f"the PPO update failed in the learner process:\n{message[2]}")
            else:
                payload = None
            try:
                handler(kind, payload)
            except Exception:  # noqa: BLE001 - one tuner's handler must not stop the others' updates
                logger.exception("learner message handler failed")
        self._process.join(5.0)
        code = self._process.exitcode
        error = LearnerProcessError(
            f"the learner process (pid {self.pid}) "
            + ("was stopped" if self._stopping else f"exited unexpectedly (exit code {code})")
        )
        with self._cond:
            self._dead = error
            handlers = list(self._handlers.values())
            self._handlers.clear()
            self._outgoing.clear()
            self._cond.notify_all()
        self._conn.close()
        if not self._stopping:
            logger.error("%s", error)
        for handler in handlers:
            try:
                handler("died", error)
            except Exception:  # noqa: BLE001
                logger.exception("learner message handler failed")

    def _drop_channel(self, channel: int) -> None:
        """Forget a channel whose learner failed: its queued rollouts are not sent (the learner has none)."""
        with self._cond:
            self._outgoing = deque(m for m in self._outgoing if not (m[0] == "rollout" and m[1] == channel))


# ---------------------------------------------------------------------- the learner process itself
def _serve(conn: Connection, nice: int, cpus: frozenset[int] | None = None, policy: str = BATCH) -> None:
    """The learner process: open channels, train on their rollouts in order, send back each update."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is the server's to handle; it stops us
    place_helper(0, nice, cpus, policy)  # every thread, those started before the parent's call included
    import torch

    # One intra-op thread: a PPO update on minibatches of 100 gains little from more, and it leaves the
    # other cores to the serving process.
    torch.set_num_threads(1)
    from library_store import serialization
    from service.rl.ppo_update import _Learner, model_state

    learners: dict[int, _Learner] = {}
    configs: dict[int, dict[str, Any]] = {}
    jobs: deque[tuple[Any, ...]] = deque()

    def take(message: tuple[Any, ...]) -> bool:
        """Act on one message now (open, discarding close) or queue it (rollout, close); False on stop."""
        nonlocal jobs
        kind = message[0]
        if kind == "stop":
            return False
        if kind == "open":
            _, channel, archive, config = message
            configs[channel] = config
            try:
                learners[channel] = _Learner(
                    serialization.load_ppo(archive),
                    int(config["n_steps"]),
                    total_timesteps=config["total_timesteps"],
                    exact=False,
                    seed=config["seed"],
                    keep_versions=int(config["keep_versions"]),
                    policy_id=config["policy_id"],
                )
            except Exception:  # noqa: BLE001 - reported to the tuner, which fails
                conn.send(("error", channel, traceback.format_exc()))
        elif kind == "close" and message[2]:
            channel = message[1]
            learners.pop(channel, None)
            configs.pop(channel, None)
            jobs = deque(job for job in jobs if job[1] != channel)
            conn.send(("closed", channel))
        else:
            jobs.append(message)
        return True

    try:
        while True:
            if not jobs and not take(conn.recv()):
                return
            while conn.poll():
                if not take(conn.recv()):
                    return
            if not jobs:
                continue
            job = jobs.popleft()
            channel = job[1]
            if job[0] == "close":
                learners.pop(channel, None)
                configs.pop(channel, None)
                conn.send(("closed", channel))
                continue
            learner = learners.get(channel)
            if learner is None:  # its open failed, or an earlier update did
                continue
            try:
                report = learner.update(job[2], reevaluate=True)
                state = model_state(learner.model)
                config = configs[channel]
                every = config.get("archive_every")
                if every and (config.get("archive_offset", 0) + report.updates) % every == 0:
                    state["archive"] = serialization.model_to_bytes(learner.model)  # a checkpoint is due
                reply: tuple[Any, ...] = ("update", channel, report, state)
            except Exception:  # noqa: BLE001 - reported to the tuner, which fails; other channels go on
                learners.pop(channel, None)
                reply = ("error", channel, traceback.format_exc())
            conn.send(reply)
    except (EOFError, OSError):
        return  # the serving process is gone (its end of the pipe closed): nobody left to learn for

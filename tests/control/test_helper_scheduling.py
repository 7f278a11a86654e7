"""Where the helper processes run (service.scheduling, ``FTC_HELPER_CPUS``, ``FTC_BACKGROUND_SCHEDULING``):
batch work (the learner and the rehearsals idle work when asked), kept off the CPU the serving process
needs, every thread of them; bad CPU lists and policies are refused with a clear error."""

from __future__ import annotations

import os
import sys
import time

import pytest
from pydantic import ValidationError

from service.scheduling import available_cpus, parse_cpu_list, place_helper, resolve_helper_cpus
from service.settings import Settings

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="CPU affinity and SCHED_BATCH")


def test_cpu_lists_parse_as_taskset_writes_them() -> None:
    assert parse_cpu_list("1") == {1}
    assert parse_cpu_list("0,2-4, 7") == {0, 2, 3, 4, 7}
    for bad in ("", "1,", "a", "3-1", "-2", "1-x"):
        with pytest.raises(ValueError, match="CPU list"):
            parse_cpu_list(bad)


def test_auto_leaves_the_first_cpu_to_the_serving_process() -> None:
    assert resolve_helper_cpus("auto", {0, 1}) == {1}
    assert resolve_helper_cpus("AUTO", {2, 5, 9}) == {5, 9}
    assert resolve_helper_cpus("auto", {3}) is None  # one CPU: nothing to keep apart
    assert resolve_helper_cpus("any", {0, 1}) is None
    assert resolve_helper_cpus("1-2", {0, 1, 2}) == {1, 2}
    with pytest.raises(ValueError, match=r"CPUs \[4\] are not available"):
        resolve_helper_cpus("3-4", {0, 1, 2, 3})


def test_the_setting_refuses_what_the_machine_lacks() -> None:
    assert Settings().helper_cpus == "auto"
    assert Settings(helper_cpus=" Any ").helper_cpus == "any"
    beyond = max(available_cpus()) + 1
    with pytest.raises(ValidationError, match="not available to this process"):
        Settings(helper_cpus=str(beyond))
    with pytest.raises(ValidationError, match="not a CPU"):
        Settings(helper_cpus="first")


def _threads(pid: int) -> list[int]:
    return [int(tid) for tid in os.listdir(f"/proc/{pid}/task")]


def _wait_for_threads(pid: int, count: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while len(_threads(pid)) < count and time.monotonic() < deadline:
        time.sleep(0.1)


@linux_only
def test_place_helper_makes_every_thread_batch_work_on_the_given_cpus() -> None:
    import multiprocessing

    cpus = frozenset({max(available_cpus())})
    context = multiprocessing.get_context("spawn")
    child = context.Process(target=time.sleep, args=(30,), daemon=True)
    child.start()
    try:
        assert child.pid is not None
        assert place_helper(child.pid, nice=os.getpriority(os.PRIO_PROCESS, 0) + 1, cpus=cpus)
        for tid in _threads(child.pid):
            assert os.sched_getscheduler(tid) == os.SCHED_BATCH
            assert os.sched_getaffinity(tid) == cpus
        assert os.getpriority(os.PRIO_PROCESS, child.pid) == os.getpriority(os.PRIO_PROCESS, 0) + 1
    finally:
        child.kill()
        child.join(10)


@linux_only
def test_the_mpc_planner_and_the_rehearsal_processes_run_as_batch_work_on_the_helper_cpus() -> None:
    from service.control.mpc_planner import MPCPlanner
    from service.control.rehearsal_worker import RehearsalRunner

    cpus = frozenset({max(available_cpus())})
    planner = MPCPlanner(name="ftc-mpc-planner-test", cpus=cpus)
    runner = RehearsalRunner(1, cpus=cpus)
    try:
        assert planner.wait_ready(120.0)
        runner.warm()
        (pid,) = runner.pids
        _wait_for_threads(pid, 1)
        for process in (planner.pid, pid):
            for tid in _threads(process):  # numpy's and torch's pool threads included
                assert os.sched_getscheduler(tid) == os.SCHED_BATCH, (process, tid)
                assert os.sched_getaffinity(tid) == cpus, (process, tid)
        # the serving process itself is left as it was
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        planner.stop()
        runner.close()


@linux_only
def test_the_hub_resolves_the_setting_once_for_its_helpers(hub_factory) -> None:
    hub = hub_factory(helper_cpus="any")
    assert hub.helper_cpus is None and hub.rehearsals.cpus is None
    cpus = str(max(available_cpus()))
    hub = hub_factory(helper_cpus=cpus)
    assert hub.helper_cpus == {int(cpus)} and hub.rehearsals.cpus == {int(cpus)}


def test_the_background_scheduling_setting_takes_batch_or_idle() -> None:
    assert Settings().background_scheduling == "batch"
    assert Settings(background_scheduling="idle").background_scheduling == "idle"
    with pytest.raises(ValidationError, match="'batch' or 'idle'"):
        Settings(background_scheduling="realtime")
    with pytest.raises(ValueError, match="scheduling policy 'fifo'"):
        place_helper(0, policy="fifo")


@linux_only
def test_idle_background_helpers_run_under_sched_idle_and_the_planner_stays_batch() -> None:
    """``FTC_BACKGROUND_SCHEDULING=idle``: the learner and the rehearsal processes, every thread, are
    ``SCHED_IDLE`` on the helper CPUs; the MPC planner (on the control path) stays ``SCHED_BATCH``."""
    from service.control.mpc_planner import MPCPlanner
    from service.control.rehearsal_worker import RehearsalRunner
    from service.rl.learner_process import LearnerProcess

    cpus = frozenset({max(available_cpus())})
    learner = LearnerProcess(name="ftc-learner-test", cpus=cpus, policy="idle")
    runner = RehearsalRunner(1, cpus=cpus, policy="idle")
    planner = MPCPlanner(name="ftc-mpc-planner-test", cpus=cpus)
    try:
        runner.warm()
        (pid,) = runner.pids
        assert planner.wait_ready(120.0)
        expected = {learner.pid: os.SCHED_IDLE, pid: os.SCHED_IDLE, planner.pid: os.SCHED_BATCH}
        for process, policy in expected.items():
            _wait_for_threads(process, 1)
            for tid in _threads(process):
                assert os.sched_getscheduler(tid) == policy, (process, tid)
                assert os.sched_getaffinity(tid) == cpus, (process, tid)
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        learner.stop()
        planner.stop()
        runner.close()


@linux_only
def test_the_hub_hands_the_background_setting_to_its_helpers(hub_factory) -> None:
    assert hub_factory().rehearsals.policy == "batch"
    hub = hub_factory(background_scheduling="idle")
    assert hub.rehearsals.policy == "idle"
    learner = hub.learner_process()  # stopped with the hub
    for tid in _threads(learner.pid):
        assert os.sched_getscheduler(tid) == os.SCHED_IDLE

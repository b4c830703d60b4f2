"""vsgate.gateway.priority: the gateway's threads at SCHED_FIFO 1 with the CPU split, its child processes at
normal scheduling, every thread back at normal scheduling on close (Linux; where the OS refuses SCHED_FIFO the
note says so and nothing changes)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

from vsgate.gateway.client import Client, GatewayError
from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
from vsgate.gateway.priority import GATEWAY_THREAD_PRIORITY, ProcessPriority, normal_scheduling
from vsgate.gateway.service import Gateway, GatewayOptions
from vsgate.profile import load_profile

REQUEST = {"path": {"kind": "joint", "waypoints": [[0, -1.57, 1.57, 0, 1.57, 0], [0.3, -1.4, 1.4, 0.2, 1.4, 0.2]]},
           "grid": 50}


def _policies() -> dict[int, tuple[int, int]]:
    """Every thread of this process: (policy, priority); a thread that exits meanwhile is left out."""
    out = {}
    for t in os.listdir("/proc/self/task"):
        try:
            out[int(t)] = (os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority)
        except OSError:
            continue
    return out


def _fifo_allowed() -> bool:
    """Whether this process may take SCHED_FIFO (root, CAP_SYS_NICE or RLIMIT_RTPRIO), asked of a child."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def _others() -> dict[int, tuple[int, int]]:
    """:func:`_policies` but the calling thread."""
    return {t: p for t, p in _policies().items() if t != threading.get_native_id()}


FIFO = (os.SCHED_FIFO, GATEWAY_THREAD_PRIORITY)
NORMAL = (os.SCHED_OTHER, 0)


def test_every_normal_thread_raised_those_started_meanwhile_inherit_and_restore_puts_all_back():
    stop = threading.Event()
    early = threading.Thread(target=stop.wait, daemon=True)
    early.start()
    prio = ProcessPriority()
    late = threading.Thread(target=stop.wait, daemon=True)
    late.start()
    try:
        policies = _policies()
        if not _fifo_allowed():
            assert not prio.granted and "refused" in prio.note and prio.sweep() == 0
            assert policies[early.native_id] == NORMAL
            return
        assert prio.granted and "SCHED_FIFO 1" in prio.note
        with normal_scheduling():
            newcomer = threading.Thread(target=stop.wait, daemon=True)  # started at normal scheduling
            newcomer.start()
        assert _policies()[newcomer.native_id] == NORMAL
        assert prio.sweep() == 1 and _policies()[newcomer.native_id] == FIFO
        assert policies[early.native_id] == policies[late.native_id] == policies[threading.get_native_id()] == FIFO
        with normal_scheduling():  # a child process started here starts at normal scheduling
            assert os.sched_getscheduler(0) == os.SCHED_OTHER
            child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                                   capture_output=True, text=True, check=True)
        assert int(child.stdout) == os.SCHED_OTHER
        assert _policies()[threading.get_native_id()] == FIFO  # and the thread has its priority back
    finally:
        prio.restore()
    try:
        policies = _policies()
        assert policies[early.native_id] == policies[late.native_id] == policies[threading.get_native_id()] == NORMAL
        prio.restore()  # idempotent
    finally:
        stop.set()


def test_a_gateway_with_the_cpu_split_runs_its_threads_real_time_its_planners_not_and_gives_it_back():
    port = free_port()
    config = build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True))
    allowed = _fifo_allowed() and len(os.sched_getaffinity(0)) >= 2
    with Gateway(config, load_profile("ur10"), None, GatewayOptions(robot="prio", cpu_split=True)) as gw:
        assert gw.wait_planners_warm(120)
        first = gw._planner.worker_pids()
        with Client("prio", connect=[loopback_endpoint(port)], timeout=60) as client:
            client.wait_alive()
            assert client.plan(REQUEST)["duration"] > 0
            for pid in first:  # the replacements start from the gateway's (real-time) lane threads
                os.kill(pid, signal.SIGKILL)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                try:
                    if client.plan(REQUEST)["duration"] > 0 and not set(gw._planner.worker_pids()) & set(first):
                        break
                except GatewayError:  # the request a dead worker had taken
                    continue
            # threads started at normal scheduling meanwhile (the client session's) are raised by the next sweep
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and allowed and set(_others().values()) != {FIFO}:
                time.sleep(0.1)
        workers = gw._planner.worker_pids()
        assert workers and not set(workers) & set(first)
        assert _policies()[threading.get_native_id()] == NORMAL  # the thread that started it is the caller's
        policies = set(_others().values())
        if allowed:
            assert policies == {FIFO}  # Zenoh's threads and the lanes included
        else:
            assert os.SCHED_FIFO not in {p for p, _ in policies}
        # planner workers import and plan at normal scheduling, whatever thread started them
        assert workers and all(os.sched_getscheduler(pid) == os.SCHED_OTHER for pid in workers)
    assert set(_policies().values()) == {NORMAL}


def test_the_gil_switch_interval_is_short_while_any_real_time_loop_runs_and_back_after_the_last():
    import sys

    from vsgate.streaming.loop_cycle import _short_switch_interval

    before = sys.getswitchinterval()
    _short_switch_interval(0.0002)  # loop A (4 ms period)
    _short_switch_interval(0.0005)  # loop B (10 ms period)
    assert abs(sys.getswitchinterval() - 0.0002) < 1e-9  # the shortest (stored in microseconds)
    _short_switch_interval(None)  # A ends: B still runs
    assert sys.getswitchinterval() < before
    _short_switch_interval(None)  # B ends
    assert abs(sys.getswitchinterval() - before) < 1e-9

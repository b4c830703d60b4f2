"""vsgate.gateway.planning.planner_pool: planner worker processes, and that none outlives the gateway."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from vsgate.errors import VsgateError
from vsgate.gateway.planning.planner_pool import PLANNER_NICENESS, Planner, plan_request
from vsgate.planner.samples import SampledTrajectory

REPO = Path(__file__).resolve().parents[1]
REQUEST = {"profile": "ur10", "path": {"kind": "joint", "waypoints": [[0, -1.57, 1.57, 0, 1.57, 0],
                                                                      [0.3, -1.4, 1.4, 0.2, 1.4, 0.2]]}, "grid": 50}

#: a parent process holding a Planner: prints its worker pids and the resource tracker's, then waits
PARENT = textwrap.dedent("""
    import json, sys, time
    from multiprocessing import resource_tracker
    from vsgate.gateway.planning.planner_pool import Planner

    if __name__ == "__main__":
        planner = Planner(2, express=True)
        planner.plan(json.loads(sys.argv[1]))  # workers up and planning
        tracker = resource_tracker._resource_tracker._pid
        print(json.dumps({"workers": planner.worker_pids(), "tracker": tracker}), flush=True)
        time.sleep(600)
""")


def _gone(pid: int) -> bool:
    """True once pid no longer runs (exited, or a zombie nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def test_workers_and_resource_tracker_die_with_a_sigkilled_parent():
    parent = subprocess.Popen([sys.executable, "-c", PARENT, json.dumps(REQUEST)], cwd=REPO, stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        pids = json.loads(parent.stdout.readline())
        children = pids["workers"] + ([pids["tracker"]] if pids["tracker"] else [])
        assert len(pids["workers"]) == 3 and not any(_gone(p) for p in children)  # 2 niced + the express one
        parent.send_signal(signal.SIGKILL)  # no atexit, no pool shutdown: only the children's own watch
        parent.wait(10)
        deadline = time.monotonic() + 20.0  # generous: a loaded CI machine
        while time.monotonic() < deadline and not all(_gone(p) for p in children):
            time.sleep(0.1)
        assert [p for p in children if not _gone(p)] == []
    finally:
        if parent.poll() is None:
            parent.kill()


def test_plans_in_workers_and_reports_planner_errors():
    planner = Planner(1, timeout=120)
    try:
        assert planner.wait_warm(120)
        result = planner.plan(REQUEST)
        assert result.duration > 0 and result.samples.q.shape[1] == 6
        with pytest.raises(VsgateError, match="profile"):
            planner.plan({**REQUEST, "profile": "no-such-robot"})
        assert planner.plan(REQUEST).duration == pytest.approx(result.duration)  # the worker survived the error
        assert len(planner.worker_pids()) == 1 + planner.express
    finally:
        planner.close()
    with pytest.raises(VsgateError, match="shut down"):
        planner.plan(REQUEST)


def test_a_killed_worker_is_replaced():
    planner = Planner(1, timeout=120, express=False)
    try:
        planner.plan(REQUEST)
        (pid,) = planner.worker_pids()
        os.kill(pid, signal.SIGKILL)
        time.sleep(0.2)
        with pytest.raises(VsgateError, match="died"):
            planner.plan(REQUEST)
        assert planner.plan(REQUEST).duration > 0
        assert planner.worker_pids() and planner.worker_pids() != [pid]
    finally:
        planner.close()


def _cpu_ticks(pid: int) -> int:
    """utime + stime of process ``pid`` (clock ticks)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def test_lone_requests_go_to_the_express_worker_and_concurrent_ones_to_the_niced_workers():
    planner = Planner(1, timeout=120, express=True)
    try:
        nice = {w.niceness: w.process.pid for w in planner._workers}
        assert planner.plan(REQUEST).duration > 0  # a lone request: the express worker
        held = planner._take(time.monotonic() + 60)  # as if it were planning: the next request is not lone
        assert held.niceness == 0
        assert planner.plan(REQUEST).duration > 0  # the niced worker (both are warm after this)
        planner._give_back(held)
        base = os.getpriority(os.PRIO_PROCESS, 0)
        assert {n: os.getpriority(os.PRIO_PROCESS, pid) - base for n, pid in nice.items()} == \
            {0: 0, PLANNER_NICENESS: PLANNER_NICENESS}
        before = {n: _cpu_ticks(pid) for n, pid in nice.items()}
        for _ in range(30):  # one at a time: every one a lone request
            planner.plan({**REQUEST, "grid": 400})
        after = {n: _cpu_ticks(pid) for n, pid in nice.items()}
        assert after[0] > before[0] and after[PLANNER_NICENESS] == before[PLANNER_NICENESS]
    finally:
        planner.close()


def test_results_cross_the_pipe_as_planned():
    """Body, samples (and the servo-period samples when the request plans at another period) arrive intact."""
    planner = Planner(1, timeout=120, express=False)
    try:
        for request in (REQUEST, {**REQUEST, "servo_period": 0.002}):
            local = plan_request(request, samples_json=True)
            remote = planner.plan(request, samples_json=True)
            assert remote.duration == local.duration and remote.profile == local.profile
            assert remote.report["samples"] == local.report["samples"] and remote.summary["grid"] == 50
            assert json.loads(remote.samples_json)["q"] == json.loads(local.samples_json)["q"]
            for name in ("samples", "servo_samples"):
                a, b = getattr(remote, name), getattr(local, name)
                assert a.period == b.period
                for key in ("q", "qd", "qdd", "tau", "s", "sd", "sdd"):
                    np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
            assert (remote.servo_samples is remote.samples) == (request is REQUEST)
            reply = json.loads(remote.reply_bytes("plan-0"))
            assert list(reply) == ["plan_id", "duration", "summary", "report", "samples"]
            assert planner.plan(request).samples_json is None
    finally:
        planner.close()


def test_sampled_trajectory_bytes_round_trip():
    rng = np.random.default_rng(0)
    full = SampledTrajectory(q=rng.random((7, 6)), period=0.004, qd=rng.random((7, 6)), qdd=rng.random((7, 6)),
                             tau=rng.random((7, 6)), s=rng.random(7), sd=rng.random(7), sdd=rng.random(7))
    for traj in (full, SampledTrajectory(q=rng.random((3, 2)), period=0.002), SampledTrajectory(np.zeros((0, 6)), 1.0)):
        back = SampledTrajectory.from_bytes(traj.to_bytes())
        assert back.period == traj.period
        for key, value in traj._arrays().items():
            if value is None:
                assert getattr(back, key) is None
            else:
                np.testing.assert_array_equal(getattr(back, key), value)
                assert getattr(back, key).flags.writeable
    with pytest.raises(ValueError):
        SampledTrajectory.from_bytes(full.to_bytes()[:-8])


def test_dispatch_takes_only_an_idle_warm_worker_and_an_abandoned_one_comes_back():
    """Planner.dispatch never waits: a request gets a worker that is idle and warm now, or None; a
    dispatched request nobody collects is drained and its worker comes back; a collected one plans like
    plan_payload."""
    import json as json_

    from vsgate.gateway.planning.planner_pool import DISPATCH_MAX_BYTES

    body = json_.dumps({**REQUEST, "return_samples": True}).encode()
    planner = Planner(1, timeout=120, express=False)
    try:
        assert planner.wait_warm(120)
        first = planner.dispatch(body, "application/json", "ur10")
        assert first is not None and planner.dispatch(body, None, "ur10") is None  # the only worker is taken
        result = first.result()
        assert result.samples_json is not None and result.duration == planner.plan(REQUEST).duration
        planner.dispatch(body, None, "ur10").abandon()
        deadline = time.monotonic() + 60
        again = None
        while again is None and time.monotonic() < deadline:  # back once the drain has read its answer
            again = planner.dispatch(b'{"profile": "ur10", "grid": 1}', None, "ur10")
            time.sleep(0.01)
        assert again is not None
        with pytest.raises(VsgateError, match="path"):
            again.result()
        assert planner.dispatch(b" " * (DISPATCH_MAX_BYTES + 1), None, "ur10") is None
        with pytest.raises(VsgateError, match="drives 'ur10'"):
            planner.plan_payload(b'{"profile": "paper-arm"}', None, "ur10")
    finally:
        planner.close()
    assert Planner(0).dispatch(body, None, "ur10") is None



def test_a_results_arrays_are_read_when_needed_even_after_later_plans_on_the_same_worker():
    """The reply needs only a result's first message; its arrays stay in the worker's pipe until asked for,
    or until that worker's next result is collected, and every result still gets its own arrays."""
    import threading

    planner = Planner(1, timeout=120, express=False)
    try:
        requests = [{**REQUEST, "grid": 40 + 10 * k} for k in range(4)]
        results = [planner.plan(r) for r in requests[:3]]  # one worker: each result's arrays wait in its pipe
        worker = planner._workers[0]
        assert len(worker.unread) == 1  # only the last one's: collecting the next drained the one before
        later = []
        reader = threading.Thread(target=lambda: later.append(planner.plan(requests[3])))
        reader.start()  # the worker plans while this thread reads the arrays of the results before
        for request, result in zip(requests, results):
            local = plan_request(request)
            np.testing.assert_array_equal(result.servo_samples.q, local.servo_samples.q)
            np.testing.assert_array_equal(result.samples.tau, local.samples.tau)
        reader.join(60)
        np.testing.assert_array_equal(later[0].samples.qd, plan_request(requests[3]).samples.qd)
    finally:
        planner.close()


def test_arrays_lost_with_their_worker_raise_a_clear_error_and_nothing_is_wedged():
    """A worker that died between a result and its arrays (a pipe closed after the first message): asking for
    the arrays names it, every result still unread gets the same error, and the next read does not hang."""
    import collections
    import multiprocessing
    import threading

    from vsgate.gateway.planning.plan_wire import PendingSamples, pack_head, plan_request as plan_here, unpack_head

    ours, theirs = multiprocessing.Pipe()
    worker = type("W", (), {})()
    worker.conn, worker.reads, worker.unread = ours, threading.Lock(), collections.deque()
    local = plan_here(REQUEST)
    theirs.send_bytes(pack_head(local))
    results = []
    for _ in range(2):
        pending = PendingSamples(worker)
        worker.unread.append(pending)
        results.append(unpack_head(ours.recv_bytes() if not results else pack_head(local), pending))
    theirs.close()
    for result in results:
        with pytest.raises(VsgateError, match="died before sending a plan's samples"):
            result.servo_samples
    assert not worker.unread and results[0].duration == local.duration


def test_a_long_plans_arrays_in_the_pipe_do_not_block_the_next_large_request():
    """A plan's arrays larger than the pipe holds keep its worker writing until someone reads them; a request
    larger than the pipe holds, sent to that worker next, must still get through (the arrays are read first)."""
    import socket
    import threading

    from vsgate.gateway.planning.plan_wire import pack_samples

    planner = Planner(1, timeout=120, express=False)
    try:
        pipe = socket.socket(fileno=os.dup(planner._workers[0].conn.fileno()))
        try:
            held = pipe.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)  # what the pipe takes before a writer waits
        finally:
            pipe.close()
        slow = {**REQUEST, "servo_period": 0.001, "limits": {"velocity_scale": 0.05, "acceleration_scale": 0.05}}
        first = planner.plan(slow)  # its arrays stay in the pipe: nothing here reads them before the next request
        body = json.dumps(slow).encode()
        padded = body[:-1] + b" " * (2 * held) + b"}"  # JSON whitespace: more than the pipe takes, too
        done = []
        t = threading.Thread(target=lambda: done.append(planner.plan_payload(padded, None, "ur10", 4 << 20)),
                             daemon=True)
        t.start()
        t.join(60)
        assert done and done[0].duration == first.duration
        assert len(pack_samples(first)) > held  # the first plan's arrays were indeed more than the pipe takes
        np.testing.assert_array_equal(first.servo_samples.q, done[0].servo_samples.q)
    finally:
        planner.close()


class _DummyProcess:
    """Stands in for a worker process in the tests that drive a pipe by hand: records kill()."""

    pid = 0

    def __init__(self):
        self.killed = False

    def kill(self):
        self.killed = True

    def is_alive(self):
        return not self.killed

    def join(self, timeout=None):
        pass


def _hand_worker(conn):
    """A planner-pool worker record around ``conn`` (one end of a real pipe), warm, with a dummy process."""
    import collections
    import threading

    from vsgate.gateway.planning.planner_pool import _Worker

    worker = _Worker.__new__(_Worker)
    worker.niceness, worker.warm, worker.conn = PLANNER_NICENESS, True, conn
    worker.unread, worker.reads, worker.process = collections.deque(), threading.Lock(), _DummyProcess()
    return worker


def test_arrays_that_do_not_follow_their_result_in_time_fail_and_the_worker_is_killed(monkeypatch):
    """A worker that sent a result but not its arrays within the timeout is out of step with its pipe: the
    plans waiting for arrays get the timeout, and the worker is killed, so it never answers anyone again."""
    import multiprocessing

    import vsgate.gateway.planning.plan_wire as wire

    monkeypatch.setattr(wire, "SAMPLES_TIMEOUT", 0.05)
    ours, theirs = multiprocessing.Pipe()
    worker = _hand_worker(ours)
    local = plan_request(REQUEST)
    pending = wire.PendingSamples(worker)
    worker.unread.append(pending)
    result = wire.unpack_head(wire.pack_head(local), pending)
    with pytest.raises(wire.PlanTimeout, match="did not send a plan's samples"):
        result.servo_samples
    assert worker.process.killed and not worker.unread
    theirs.close()


def test_a_worker_answering_out_of_turn_is_replaced_and_the_request_fails_clearly():
    """A result is collected where arrays come first (a pipe out of step): the request gets a clear error, not
    another request's plan, and the worker is taken out of the pool."""
    import multiprocessing
    import time as time_

    from vsgate.gateway.planning.plan_wire import pack_samples

    planner = Planner(1, timeout=120, express=False)
    try:
        ours, theirs = multiprocessing.Pipe()
        worker = _hand_worker(ours)
        theirs.send_bytes(pack_samples(plan_request(REQUEST)))  # arrays where a result should be
        with planner._cond:
            planner._running += 1  # as _take would have counted it
        with pytest.raises(VsgateError, match="out of turn"):
            planner._collect(worker, time_.monotonic() + 10)
        assert worker.process.killed or ours.closed
        assert worker not in planner._workers and planner._running == 0
        assert planner.plan(REQUEST).duration > 0  # the pool itself still plans
    finally:
        planner.close()

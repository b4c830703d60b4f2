"""vsgate.gateway.planner_pool: planner worker processes, and that none outlives the gateway."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from vsgate.errors import VsgateError
from vsgate.gateway.planner_pool import Planner

REPO = Path(__file__).resolve().parents[1]
REQUEST = {"profile": "ur10", "path": {"kind": "joint", "waypoints": [[0, -1.57, 1.57, 0, 1.57, 0],
                                                                      [0.3, -1.4, 1.4, 0.2, 1.4, 0.2]]}, "grid": 50}

#: a parent process holding a Planner: prints its worker pids and the resource tracker's, then waits
PARENT = textwrap.dedent("""
    import json, sys, time
    from multiprocessing import resource_tracker
    from vsgate.gateway.planner_pool import Planner

    if __name__ == "__main__":
        planner = Planner(2)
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
        assert len(pids["workers"]) == 2 and not any(_gone(p) for p in children)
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
        result = planner.plan(REQUEST)
        assert result.duration > 0 and result.samples.q.shape[1] == 6
        with pytest.raises(VsgateError, match="profile"):
            planner.plan({**REQUEST, "profile": "no-such-robot"})
        assert planner.plan(REQUEST).duration == pytest.approx(result.duration)  # the worker survived the error
        assert len(planner.worker_pids()) == 1
    finally:
        planner.close()
    with pytest.raises(VsgateError, match="shut down"):
        planner.plan(REQUEST)


def test_a_killed_worker_is_replaced():
    planner = Planner(1, timeout=120)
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

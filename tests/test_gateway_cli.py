"""`vsgate serve` and `vsgate client` as processes: ready line, client subcommands, SIGTERM shutdown."""
from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time

import pytest

from vsgate.gateway.client import Client
from vsgate.gateway.config import LOOPBACK_ENV, free_port, loopback_endpoint
from vsgate.gateway.priority import fifo_allowed

ENV = {**os.environ, LOOPBACK_ENV: "1", "PYTHONUNBUFFERED": "1"}


def vsgate(*args: str, timeout: float = 60.0, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vsgate.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV, input=stdin)


def eventually(predicate, timeout: float, interval: float = 0.2) -> bool:
    """True once ``predicate()`` holds; False if it still does not after ``timeout`` s (real time)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(interval)
    return True


def read_line(proc: subprocess.Popen, timeout: float) -> str:
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    return out[0] if out else ""


@pytest.fixture
def server():
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "serve", "--profile", "ur10",
                             "--can", f"virtual:cli-{secrets.token_hex(4)}", "--sim-drives",
                             "--listen", loopback_endpoint(port), "--plan-processes", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        line = read_line(proc, 60)
        assert "ready on vsgate/ur10/*" in line, (line, proc.poll())
        assert "drives configured, not enabled: send enable" in line, line  # the safe start, said at once
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()
        proc.stderr.close()


def test_serve_client_round_trip_and_sigterm(server, tmp_path):
    proc, port = server
    conn = ["--name", "ur10", "--connect", loopback_endpoint(port)]
    state = vsgate("client", *conn, "state")
    assert state.returncode == 0, state.stderr
    q0 = json.loads(state.stdout)["q"]
    assert len(q0) == 6
    # safe start: configured, not enabled, and the client says so (a stall of this shared host may have faulted
    # the idle simulated drives already: then it says that, and enable resets it)
    status = json.loads(state.stdout)["status"]
    assert json.loads(state.stdout)["enabled"] is False and status in ("not_enabled", "fault"), state.stdout
    assert f"drives: {status}: " in state.stderr
    if status == "not_enabled":
        assert "drives: not_enabled: drives configured, not enabled: send enable" in state.stderr
    enabled = vsgate("client", *conn, "enable")
    assert enabled.returncode == 0 and json.loads(enabled.stdout)["enabled"] is True, enabled.stderr

    request = tmp_path / "move.json"
    q1 = [q0[0] + 0.3] + q0[1:]
    request.write_text(json.dumps({"profile": "ur10", "path": {"kind": "joint", "waypoints": [q0, q1]},
                                   "grid": 200}))
    planned = vsgate("client", *conn, "plan", str(request), "--json")  # the reply itself, not the summary
    assert planned.returncode == 0, planned.stderr
    plan_id = json.loads(planned.stdout)["plan_id"]

    executed = vsgate("client", *conn, "execute", "--plan-id", plan_id)
    assert executed.returncode == 0, executed.stderr
    assert f"execution exec-" in executed.stdout and ": finished" in executed.stdout
    assert "peak following error" in executed.stdout and "cycles:" in executed.stdout

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"profile": "ur10", "path": {"kind": "joint", "waypoints": [q0, q0]}}))
    refused = vsgate("client", *conn, "plan", str(bad))
    assert refused.returncode != 0
    assert "waypoints[1]" in refused.stderr and "Traceback" not in refused.stderr

    again = vsgate("client", *conn, "execute", "--plan-id", plan_id)  # now far from the start
    assert again.returncode != 0 and "approach" in again.stderr

    # a long motion is running when SIGTERM arrives: the arm is stopped, the stop is reported, exit 0
    slow = tmp_path / "slow.json"
    q_now = json.loads(vsgate("client", *conn, "state").stdout)["q"]
    q_far = [q_now[0] - 1.2, q_now[1], q_now[2], q_now[3] + 1.0, q_now[4], q_now[5] + 1.5]
    slow.write_text(json.dumps({"path": {"kind": "joint", "waypoints": [q_now, q_far]}, "grid": 200,
                                "limits": {"velocity_scale": 0.1, "acceleration_scale": 0.1}}))
    with Client("ur10", connect=[loopback_endpoint(port)], timeout=30) as watcher, \
            watcher.subscribe("events") as events:
        started = vsgate("client", *conn, "execute", "--request", str(slow), "--no-wait")
        assert started.returncode == 0, started.stderr
        exec_id = json.loads(started.stdout)["execution_id"]
        proc.send_signal(signal.SIGTERM)
        end = None
        deadline = time.monotonic() + 30
        while end is None and time.monotonic() < deadline:
            event = events.poll(0.1)
            if event and event.get("execution_id") == exec_id and event["event"] in ("finished", "stopped", "fault"):
                end = event
    assert end is not None and end["event"] == "stopped"
    assert end["unconfirmed_nodes"] == []
    assert end["statistics"]["samples_sent"] < end["statistics"]["n_samples"]
    assert proc.wait(30) == 0
    rest = proc.stdout.read()
    assert "stopped" in rest


def test_serve_refuses_a_non_loopback_listen_under_the_test_policy():
    result = vsgate("serve", "--profile", "ur10", "--can", "virtual:never", "--sim-drives",
                    "--listen", "tcp/0.0.0.0:7447")
    assert result.returncode == 8
    assert "not on 127.0.0.1" in result.stderr


def test_client_without_a_gateway_says_so():
    result = vsgate("client", "--name", "nobody", "--connect", loopback_endpoint(free_port()), "stop",
                    timeout=60)
    assert result.returncode != 0
    assert "Traceback" not in result.stderr


def thread_policies(pid: int, others: bool) -> list[int]:
    """The scheduling policies of process ``pid``'s threads: every one but its main thread (``others``), or
    only its main thread."""
    out = []
    for t in os.listdir(f"/proc/{pid}/task"):
        if (int(t) != pid) == others:
            try:
                out.append(os.sched_getscheduler(int(t)))
            except OSError:  # exited meanwhile
                continue
    return out


def test_serve_drives_whatever_is_on_a_cross_process_bus(tmp_path):
    """`vsgate sim-drives` serves its drives on a loopback python-can-remote bus in one process;
    `vsgate serve` (no --sim-drives) boots and drives them from another; the client executes."""
    bus_port, zenoh_port = free_port(), free_port()
    procs = []
    try:
        sim = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "sim-drives", "--profile", "ur10",
                                "--serve-bus", str(bus_port), "--heartbeat-ms", "100"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        procs.append(sim)
        assert "ready" in read_line(sim, 60)
        srv = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "serve", "--profile", "ur10",
                                "--can", f"remote:ws://127.0.0.1:{bus_port}", "--listen", loopback_endpoint(zenoh_port)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        procs.append(srv)
        line = read_line(srv, 60)
        assert "ready" in line and "simulated" not in line, line
        conn = ["--name", "ur10", "--connect", loopback_endpoint(zenoh_port)]
        assert vsgate("client", *conn, "enable").returncode == 0  # serve starts with the drives not enabled
        # both processes' threads above every normal process where the OS allows it, each main thread aside
        # (vsgate.gateway.priority; the gateway's are raised at its start, a sweep catches later ones)
        if fifo_allowed():
            for proc in (sim, srv):
                assert eventually(lambda: all(pol == os.SCHED_FIFO for pol in thread_policies(proc.pid, True)),
                                  timeout=10.0), (proc.args[3], thread_policies(proc.pid, True))
                assert thread_policies(proc.pid, False) == [os.SCHED_OTHER]
        q0 = json.loads(vsgate("client", *conn, "state").stdout)["q"]
        request = tmp_path / "r.json"
        request.write_text(json.dumps({"path": {"kind": "joint", "waypoints": [q0, [q0[0] + 0.3] + q0[1:]]},
                                       "grid": 200}))
        result = vsgate("client", *conn, "execute", "--request", str(request))
        assert result.returncode == 0 and ": finished" in result.stdout, (result.stdout, result.stderr)
        # the simulated drives in the other process may lag the gateway on a loaded host: the arm arrives
        # eventually (a sequence, not a duration; the generous bound only ends a broken run)
        assert eventually(lambda: abs(json.loads(vsgate("client", *conn, "state").stdout)["q"][0]
                                      - (q0[0] + 0.3)) < 2e-3, timeout=60.0)
        srv.send_signal(signal.SIGTERM)
        assert srv.wait(30) == 0
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(10)
            p.stdout.close()
            p.stderr.close()


def test_demo_runs_the_papers_line_and_circle_to_the_end(tmp_path):
    result = vsgate("demo", "--figures", str(tmp_path), timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    out = result.stdout
    assert "== paper-arm line then circle" in out  # one program: the line followed by the circle
    assert out.count(": finished") == 1
    assert "sum of move durations" in out
    for needle in ("compute time", "peak following error", "cycles:", "overruns:", "100.0%"):
        assert needle in out

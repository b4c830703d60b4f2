"""The fault campaign's rig: gateway, simulated drives and a python-can-remote bus server as separate
processes on loopback, an independent bus sniffer and an independent Zenoh client.

Nothing here reads the gateway's logs: every figure comes from frames the sniffer saw on the bus
(timestamps given by the bus server's virtual backend, ``time.time()`` of this machine) or from what
the Zenoh watcher received (stamped with ``time.time()`` on arrival).

    with Rig("ur10") as rig:
        rig.start()                          # bus server, sim-drives, serve, sniffer, watcher; enable
        rig.watcher.execute(slow_move(rig.watcher.state()["q"]))
        ...
"""
from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import zenoh

from drivers.bus import RemoteBusServer, free_loopback_port, open_bus
from vsgate.gateway.client import Client, GatewayError
from vsgate.gateway.config import LOOPBACK_ENV, free_port, loopback_endpoint

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, LOOPBACK_ENV: "1", "PYTHONUNBUFFERED": "1"}
#: niceness added to every process a rig starts (:class:`Proc`; the planner workers add theirs on top). 0 by
#: default; a benchmark on a host shared with unrelated work may ask for a negative one (root only), so that the
#: cell is not starved by it: a real cell does not share its computer with a test suite
CELL_NICENESS = 0


def cell_preexec() -> None:
    """In the child before exec: :data:`CELL_NICENESS` (refused quietly without the right to raise priority)."""
    if CELL_NICENESS:
        try:
            os.nice(CELL_NICENESS)
        except OSError:
            pass

# CANopen COB-IDs the sniffer classifies
SYNC_ID = 0x080
GATEWAY_HB_ID = 0x77F
EMCY_BASE, TPDO1_BASE, RPDO1_BASE, SDO_TX_BASE, SDO_RX_BASE, HB_BASE = 0x80, 0x180, 0x200, 0x580, 0x600, 0x700
QUICK_STOP_CW = 0x0002  # controlword "quick stop" (bits 0-3, 7 = 0xxx x01x)


# --------------------------------------------------------------------------- processes
def proc_stat(pid: int) -> tuple[int, int, str] | None:
    """(ppid, start time in clock ticks, state letter) of ``pid``, or None when it is gone."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = raw[raw.rfind(")") + 2:].split()
    return int(rest[1]), int(rest[19]), rest[0]


def proc_cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` so far (0 when it is gone)."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0.0
    rest = raw[raw.rfind(")") + 2:].split()
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


def all_pids() -> list[int]:
    return [int(p) for p in os.listdir("/proc") if p.isdigit()]


def descendants(root: int) -> dict[int, int]:
    """{pid: start time} of every living descendant of ``root`` (not ``root`` itself)."""
    children: dict[int, list[int]] = {}
    starts: dict[int, int] = {}
    for pid in all_pids():
        st = proc_stat(pid)
        if st is None:
            continue
        children.setdefault(st[0], []).append(pid)
        starts[pid] = st[1]
    out, todo = {}, [root]
    while todo:
        for c in children.get(todo.pop(), []):
            if c in starts and c not in out:
                out[c] = starts[c]
                todo.append(c)
    return out


def alive(pid: int, start: int) -> bool:
    """The process ``pid`` that started at ``start`` still exists and is not a zombie."""
    st = proc_stat(pid)
    return st is not None and st[1] == start and st[2] != "Z"


def orphan_pids() -> set[tuple[int, int]]:
    """(pid, start) of every process whose parent is init (pid 1): where orphans end up."""
    out = set()
    for pid in all_pids():
        st = proc_stat(pid)
        if st is not None and st[0] == 1 and st[2] != "Z":
            out.add((pid, st[1]))
    return out


class Proc:
    """A child process whose stdout lines are collected by a thread (so its pipe never fills)."""

    def __init__(self, name: str, argv: list[str], log_dir: Path):
        self.name = name
        self.argv = argv
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.stderr_path = log_dir / f"{name}-{secrets.token_hex(3)}.err"
        self._err = open(self.stderr_path, "wb")
        self.popen = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._err, stdin=subprocess.DEVNULL,
                                      text=True, env=ENV, cwd=ROOT, preexec_fn=cell_preexec)
        self.pid = self.popen.pid
        self.start_time = (proc_stat(self.pid) or (0, 0, ""))[1]
        self._reader = threading.Thread(target=self._read, name=f"rig-{name}-stdout", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, needle: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for line in self.lines:
                    if needle in line:
                        return line
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.popen.poll() is not None:
                    raise RuntimeError(f"{self.name}: no line with {needle!r} within {timeout:g} s "
                                       f"(exit {self.popen.poll()}): {self.stderr_tail()}")
                self._cond.wait(min(remaining, 0.2))

    def stderr_tail(self, n: int = 1500) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def terminate(self, timeout: float = 20.0) -> int | None:
        """SIGTERM and wait; None when it needed SIGKILL (or was already gone by signal: its code)."""
        if self.popen.poll() is not None:
            return self.popen.returncode
        self.popen.send_signal(signal.SIGTERM)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(10)
            return None
        finally:
            self.close()

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait(10)

    def close(self) -> None:
        self._reader.join(2)
        if self.popen.stdout and self._reader.is_alive() is False:
            self.popen.stdout.close()
        self._err.close()


# --------------------------------------------------------------------------- bus sniffer
@dataclass
class Frame:
    t: float  # bus server timestamp (time.time())
    id: int
    data: bytes


class Sniffer:
    """A python-can-remote client that records every frame on the bus (a thread of this process).

    ``sdo_statusword`` reads 0x6041 of a node by an expedited SDO upload (only when no master is
    using the SDO channel: after the gateway died or stopped)."""

    def __init__(self, spec: str):
        self.spec = spec
        self.bus = open_bus(spec)
        self.frames: list[Frame] = []
        self.error: BaseException | None = None
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rig-sniffer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._closing.is_set():
                msg = self.bus.recv(0.1)
                if msg is not None:
                    self.frames.append(Frame(msg.timestamp, msg.arbitration_id, bytes(msg.data)))
        except BaseException as exc:  # noqa: BLE001 - the bus server went away: stop recording
            self.error = exc

    def mark(self) -> int:
        return len(self.frames)

    def since(self, mark: int = 0, pred: Callable[[Frame], bool] | None = None) -> list[Frame]:
        frames = self.frames[mark:]
        return frames if pred is None else [f for f in frames if pred(f)]

    def wait_for(self, pred: Callable[[Frame], bool], timeout: float, mark: int = 0) -> Frame | None:
        deadline = time.monotonic() + timeout
        i = mark
        while True:
            frames = self.frames
            while i < len(frames):
                if pred(frames[i]):
                    return frames[i]
                i += 1
            if time.monotonic() > deadline:
                return None
            time.sleep(0.01)

    def sdo_statusword(self, node: int, timeout: float = 1.0) -> int | None:
        import can

        mark = self.mark()
        self.bus.send(can.Message(arbitration_id=SDO_RX_BASE + node, is_extended_id=False,
                                  data=bytes([0x40, 0x41, 0x60, 0x00, 0, 0, 0, 0])))
        reply = self.wait_for(lambda f: f.id == SDO_TX_BASE + node and f.data[1:4] == b"\x41\x60\x00", timeout, mark)
        if reply is None or reply.data[0] & 0xE0 != 0x40:
            return None
        return int.from_bytes(reply.data[4:6], "little")

    def close(self) -> None:
        self._closing.set()
        self._thread.join(2)
        try:
            self.bus.shutdown()
        except Exception:  # noqa: BLE001 - the server is gone; python-can must not retry in __del__
            self.bus._is_shutdown = True


def is_gateway_frame(f: Frame) -> bool:
    """What the gateway sends every period: SYNC, RPDO1 and (every heartbeat period) 0x77F."""
    return f.id in (SYNC_ID, GATEWAY_HB_ID) or RPDO1_BASE < f.id <= RPDO1_BASE + 0x7F


def emcy_code(f: Frame) -> int | None:
    if EMCY_BASE < f.id <= EMCY_BASE + 0x7F and len(f.data) >= 2:
        return int.from_bytes(f.data[:2], "little")
    return None


def controlword(f: Frame) -> int | None:
    if RPDO1_BASE < f.id <= RPDO1_BASE + 0x7F and len(f.data) >= 2:
        return int.from_bytes(f.data[:2], "little")
    return None


def statusword(f: Frame) -> int | None:
    if TPDO1_BASE < f.id <= TPDO1_BASE + 0x7F and len(f.data) >= 2:
        return int.from_bytes(f.data[:2], "little")
    return None


def state_of(sw: int | None) -> str:
    from drivers.cia402_objects import Statusword

    if sw is None:
        return "unknown"
    st = Statusword.state(sw)
    return "undefined" if st is None else st.name.lower()


# --------------------------------------------------------------------------- Zenoh watcher
class Watcher:
    """An independent Zenoh client of the gateway: queries, and every event / the last state with its
    arrival time (``time.time()``)."""

    def __init__(self, robot: str, endpoint: str, timeout: float = 15.0):
        self.client = Client(robot, connect=[endpoint], timeout=timeout)
        self.events: list[tuple[float, dict]] = []
        self.last_state: dict | None = None
        self.state_time = 0.0
        s = self.client.session
        self._subs = [s.declare_subscriber(self.client.keys.events, self._on_event),
                      s.declare_subscriber(self.client.keys.state, self._on_state)]

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            self.events.append((time.time(), json.loads(sample.payload.to_bytes())))
        except ValueError:
            pass

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            self.last_state = json.loads(sample.payload.to_bytes())
            self.state_time = time.time()
        except ValueError:
            pass

    def wait_event(self, pred: Callable[[dict], bool], timeout: float, mark: int = 0) -> tuple[float, dict] | None:
        deadline = time.monotonic() + timeout
        while True:
            for t, ev in self.events[mark:]:
                if pred(ev):
                    return t, ev
            if time.monotonic() > deadline:
                return None
            time.sleep(0.01)

    def wait_state(self, pred: Callable[[dict], bool], timeout: float) -> dict | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.last_state
            if st is not None and pred(st):
                return st
            time.sleep(0.02)
        return None

    def query(self, what: str, body: dict | None = None, timeout: float | None = None) -> dict:
        return self.client.query(getattr(self.client.keys, what), body if body is not None else {}, timeout=timeout)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.client.close()


def slow_move(q0: list[float], scale: float = 0.1, span: float = 1.0) -> dict:
    """A joint move of several seconds from ``q0`` (every joint moves, so every drive is in it)."""
    q1 = [q0[0] - span, q0[1] + 0.3 * span, q0[2] - 0.3 * span, q0[3] + span, q0[4] + 0.5 * span, q0[5] + span]
    return {"path": {"kind": "joint", "waypoints": [list(q0), q1]}, "grid": 200,
            "limits": {"velocity_scale": scale, "acceleration_scale": scale}}


def profile_copy(name: str, out_dir: Path, **streaming: float) -> Path:
    """A copy of profile ``name`` with some ``streaming`` settings changed, written to ``out_dir``."""
    import yaml

    src = ROOT / "profiles" / f"{name}.yaml"
    data = yaml.safe_load(src.read_text())
    data["urdf"] = str((src.parent / data["urdf"]).resolve())
    data.setdefault("streaming", {}).update(streaming)
    path = out_dir / f"{name}-campaign.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


# --------------------------------------------------------------------------- the rig
@dataclass
class Teardown:
    sigterm_exit: dict[str, int | None] = field(default_factory=dict)  # None: needed SIGKILL
    orphans: list[str] = field(default_factory=list)


class Rig:
    """One set of fresh processes: bus server, ``vsgate sim-drives``, ``vsgate serve``; plus sniffer and watcher."""

    def __init__(self, profile: str = "ur10", *, robot: str = "ur10", plan_processes: int = 1,
                 sim_args: tuple[str, ...] = (), log_dir: Path | None = None, bus_realtime: bool = False):
        self.profile = profile
        #: the bus server's threads at SCHED_FIFO (BUS_SERVER_PRIORITY) where the OS allows, as
        #: ``vsgate sim-drives --serve-bus`` has them: the "bus" between processes stands for hardware, and at
        #: normal priority on a loaded 2-core host it delivers frames hundreds of ms late (false faults).
        #: Off by default: with the bus server, the drives and the servo loop all real-time on 2 cores, the
        #: gateway's Zenoh threads starved (queries timed out in the test suite); benchmarks ask for it
        self.bus_realtime = bus_realtime
        self.bus_note = ""
        self.robot = robot
        self.plan_processes = plan_processes
        self.sim_args = sim_args
        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="vsgate-fault-"))
        self.bus_port = free_loopback_port()
        self.zenoh_port = free_port()
        self.channel = f"fc-{secrets.token_hex(4)}"
        self.bus: RemoteBusServer | None = None
        self.sim: Proc | None = None
        self.gateway: Proc | None = None
        self.sniffer: Sniffer | None = None
        self.watcher: Watcher | None = None
        self.known: dict[int, tuple[int, str]] = {}  # pid -> (start, what) of every process seen in the rig
        self.orphans_before = orphan_pids()
        self.idle_faults: list[Any] = []  # faults seen before a motion was asked for (see settle)

    @property
    def spec(self) -> str:
        return f"remote:ws://127.0.0.1:{self.bus_port}"

    @property
    def endpoint(self) -> str:
        return loopback_endpoint(self.zenoh_port)

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.teardown()

    # ------------------------------------------------------------------ starting
    def start(self) -> "Rig":
        self.start_bus()
        self.start_sim()
        self.start_gateway()
        self.start_sniffer()
        self.start_watcher()
        self.enable()
        return self

    def enable(self) -> dict:
        """Send ``enable`` as a client does: ``vsgate serve`` starts with its drives configured, not enabled.
        A refusal (a drive that answered late on a loaded host) is recorded in ``idle_faults``, like a fault
        while idle; :meth:`settle` enables again before the first motion."""
        try:
            return self.watcher.query("enable", timeout=20)
        except GatewayError as exc:
            self.idle_faults.append(f"enable after start: {exc}")
            return {}

    def start_bus(self) -> None:
        self.bus = RemoteBusServer(channel=self.channel, port=self.bus_port).start()
        self._remember(self.bus.process.pid, "bus server")
        if self.bus_realtime:
            from drivers.realtime import BUS_SERVER_PRIORITY, process_realtime

            self.bus_note = process_realtime(self.bus.process.pid, BUS_SERVER_PRIORITY)

    def start_sim(self) -> None:
        self.sim = Proc("sim-drives", [sys.executable, "-m", "vsgate.cli", "sim-drives", "--profile", self.profile,
                                       "--can", self.spec, "--heartbeat-ms", "100", *self.sim_args], self.log_dir)
        self._remember(self.sim.pid, "sim-drives")
        self.sim.wait_line("ready", 60)

    def start_gateway(self) -> None:
        self.gateway = Proc("serve", [sys.executable, "-m", "vsgate.cli", "serve", "--profile", self.profile,
                                      "--can", self.spec, "--listen", self.endpoint, "--name", self.robot,
                                      "--plan-processes", str(self.plan_processes), "--no-record"], self.log_dir)
        self._remember(self.gateway.pid, "serve")
        self.gateway.wait_line("ready on", 90)
        self.track()

    def start_sniffer(self) -> None:
        self.sniffer = Sniffer(self.spec)

    def start_watcher(self) -> None:
        self.watcher = Watcher(self.robot, self.endpoint)
        if self.watcher.wait_state(lambda s: True, 15) is None:
            raise RuntimeError("no state from the gateway within 15 s")

    def _remember(self, pid: int, what: str) -> None:
        st = proc_stat(pid)
        if st is not None:
            self.known.setdefault(pid, (st[1], what))

    def track(self) -> None:
        """Remember every living descendant of this rig's processes (the gateway's planner workers and
        resource tracker, ...); other rigs of the same caller are not this rig's business."""
        roots = [pid for pid, (start, _) in list(self.known.items()) if alive(pid, start)]
        for root in roots:
            for pid, start in descendants(root).items():
                self.known.setdefault(pid, (start, proc_cmdline(pid)[:80]))

    # ------------------------------------------------------------------ motion helpers
    def start_slow_motion(self, scale: float = 0.1) -> tuple[str, float]:
        """Execute a slow move from the current position; return (execution_id, time the started event came)."""
        w = self.watcher
        self.settle()
        q0 = self.current_q()
        mark = len(w.events)
        try:
            accepted = w.query("execute", {"request": slow_move(q0, scale)}, timeout=30)
        except GatewayError as exc:  # a fault between settle and execute: recorded, cleared, once more
            if exc.code != "refused" or "fault" not in str(exc):
                raise
            self.idle_faults.append(str(exc))
            w.query("enable", timeout=20)
            q0 = self.current_q()
            accepted = w.query("execute", {"request": slow_move(q0, scale)}, timeout=30)
        exec_id = accepted["execution_id"]
        got = w.wait_event(lambda e: e.get("event") == "started" and e.get("execution_id") == exec_id, 15, mark)
        if got is None:
            raise RuntimeError(f"execution {exec_id} never reported started")
        return exec_id, got[0]

    def wait_workers_idle(self, timeout: float = 10.0) -> None:
        """Wait until the gateway's planner workers finished warming up (no CPU for 0.3 s): on a 2-core
        machine their start competes with the drives' simulation."""
        if self.gateway is None:
            return
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            used = sum(cpu_seconds(pid) for pid in descendants(self.gateway.pid))
            if last is not None and used - last < 0.02:
                return
            last = used
            time.sleep(0.3)

    def settle(self) -> None:
        """Before a motion: a fault that came while idle (not asked for) is recorded in ``idle_faults``
        and cleared by ``enable``, so the case can go on; the campaign reports it."""
        self.wait_workers_idle()
        st = self.watcher.wait_state(lambda s: self.watcher.state_time > time.time() - 0.1, 5)
        if st is not None and (st.get("cause") is not None or not st.get("enabled")):
            self.idle_faults.append(st.get("cause") or st.get("fault") or "not enabled")
            self.watcher.query("enable", timeout=20)

    def current_q(self, timeout: float = 5.0) -> list[float]:
        """The joint positions of a state message that arrived from now on."""
        after = time.time()
        st = self.watcher.wait_state(lambda s: self.watcher.state_time > after, timeout)
        if st is None:
            raise RuntimeError("no state message from the gateway")
        return st["q"]

    def wait_moving(self, cycles: int = 25, timeout: float = 10.0) -> None:
        """Wait until the sniffer saw ``cycles`` SYNCs after now (the motion is under way on the bus)."""
        mark = self.sniffer.mark()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if len(self.sniffer.since(mark, lambda f: f.id == SYNC_ID)) >= cycles:
                return
            time.sleep(0.02)
        raise RuntimeError("no SYNCs on the bus")

    # ------------------------------------------------------------------ ending
    def teardown(self) -> Teardown:
        """SIGTERM every process (gateway, drives, bus server), then list processes of the rig still alive
        and orphans (parent init) that appeared while the rig ran."""
        if getattr(self, "_teardown", None) is not None:
            return self._teardown
        self.track()
        td = Teardown()
        for closer in (self.watcher, self.sniffer):
            if closer is not None:
                try:
                    closer.close()
                except Exception:  # noqa: BLE001
                    pass
        for name, proc in (("serve", self.gateway), ("sim-drives", self.sim)):
            if proc is not None:
                was_running = proc.popen.poll() is None
                rc = proc.terminate()
                if was_running:
                    td.sigterm_exit[name] = rc
        if self.bus is not None and self.bus.process is not None:
            bp = self.bus.process
            bp.terminate()
            try:
                td.sigterm_exit["bus server"] = bp.wait(10)
            except subprocess.TimeoutExpired:
                td.sigterm_exit["bus server"] = None
            self.bus.stop()
        deadline = time.monotonic() + 10.0  # the gateway's workers watch its sentinel: give them a moment
        while True:
            left = [(pid, start, what) for pid, (start, what) in self.known.items() if alive(pid, start)]
            new_orphans = [(pid, start) for pid, start in orphan_pids() - self.orphans_before
                           if pid in self.known]
            if (not left and not new_orphans) or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        td.orphans = [f"{pid} {what}" for pid, _, what in left]
        for pid, start, _ in left:  # leave nothing behind, but report it
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        self._teardown = td
        return td


def ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1000:.1f}"


def describe(obj: Any) -> str:
    return json.dumps(obj, default=str)[:300]

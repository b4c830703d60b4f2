"""A fault campaign to run against a vsgate gateway: every case on fresh processes (a python-can-remote bus
server, ``vsgate sim-drives``, ``vsgate serve``) on loopback, watched by an independent bus sniffer and an
independent Zenoh client; prints one row per case: runs, PASS/MISS, the measured figures.

    .venv/bin/python tools/fault_campaign.py                 # every case, 10 runs of sigkill / sigstop
    .venv/bin/python tools/fault_campaign.py --quick         # 2 runs of those
    .venv/bin/python tools/fault_campaign.py --case stop --case flood --json out.json

Cases (``--case``, repeatable; default all): stop, following_error, flood, bad_inputs, client_gone,
drives_killed, sigkill, sigstop, bus_killed, drives_restarted, second_master (the last two in
``tools/fault_cases_bus.py``). ``--model`` (default ``both``) says on which simulated drives the gateway
SIGKILL / SIGSTOP cases run: the kinematic axes (rows ``sigkill``, ``sigstop``), the twin (rows
``sigkill (twin)``, ``sigstop (twin)``), or both; the target is the same (issue #19: 208 ms on the twin too). Times come from frame timestamps on the bus (the bus
server's clock, ``time.time()``) and from Zenoh arrival times, never from the gateway's logs; every case
also checks that no process of the rig outlives it (planner workers and resource tracker included) and
that each process still running at the end exits on SIGTERM.
"""
from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.fault_rig import (ENV, GATEWAY_HB_ID, QUICK_STOP_CW, ROOT, SYNC_ID, TPDO1_BASE, Rig, controlword,  # noqa: E402
                             emcy_code, is_gateway_frame, ms, profile_copy, slow_move, state_of, statusword)
from tools.fault_cases_bus import case_drives_restarted, case_second_master  # noqa: E402
from vsgate.gateway.client import GatewayError, GatewayUnavailable  # noqa: E402
from vsgate.profile import load_profile  # noqa: E402

PROFILE = "ur10"
NOT_ENABLED_OK = ("quick_stop_active", "fault", "fault_reaction_active", "switch_on_disabled")
CASES = ("stop", "following_error", "flood", "bad_inputs", "client_gone", "drives_killed", "sigkill", "sigstop",
         "bus_killed", "drives_restarted", "second_master")


@dataclass
class RunResult:
    """One run of a case: passed, its figures (name -> number), notes (why it missed), and details for tests."""

    passed: bool = True
    figures: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    details: dict[str, Any] = field(default_factory=dict)
    #: checks of the same run reported on their own row (row name -> result)
    sub: dict[str, "RunResult"] = field(default_factory=dict)

    #: the notes of checks against a time target (a figure measured on the bus), kept apart so that a test can
    #: assert the sequence of a case on a loaded host while the campaign still reports the miss
    timing_notes: list[str] = field(default_factory=list)

    def check(self, ok: bool, note: str, timing: bool = False) -> bool:
        if not ok:
            self.passed = False
            self.notes.append(note)
            if timing:
                self.timing_notes.append(note)
        return ok


@dataclass
class CaseResult:
    case: str
    runs: list[RunResult]

    @property
    def passed(self) -> bool:
        return bool(self.runs) and all(r.passed for r in self.runs)


def targets(profile_name: str = PROFILE) -> dict[str, float]:
    p = load_profile(profile_name)
    st = p.streaming
    return {"period": p.servo_period, "heartbeat_timeout": st.heartbeat_timeout,
            "feedback_timeout": st.feedback_timeout,
            "dead_gateway": min(st.heartbeat_timeout, st.feedback_timeout) + 2 * p.servo_period,
            "drives_killed": st.feedback_timeout + p.servo_period}


# --------------------------------------------------------------------------- shared steps
def syncs_between(rig: Rig, t0: float, t1: float) -> int:
    return sum(1 for f in rig.sniffer.frames if f.id == SYNC_ID and t0 < f.t <= t1)


def first_quick_stop(rig: Rig, after: float, timeout: float = 3.0):
    return rig.sniffer.wait_for(lambda f: f.t > after and controlword(f) == QUICK_STOP_CW, timeout)


def finish_rig(rig: Rig, res: RunResult) -> None:
    """Teardown: every process exits on SIGTERM, nothing of the rig outlives it."""
    td = rig.teardown()
    res.details["sigterm_exit"] = td.sigterm_exit
    res.details["orphans"] = td.orphans
    res.figures["orphans"] = len(td.orphans)
    res.check(not td.orphans, f"processes left behind: {td.orphans}")
    needed_kill = [n for n, rc in td.sigterm_exit.items() if rc is None]
    res.check(not needed_kill, f"did not exit on SIGTERM: {needed_kill}")


def run_case(fn: Callable[[Rig, RunResult], None], rig_kwargs: dict | None = None) -> RunResult:
    res = RunResult()
    rig = Rig(PROFILE, **(rig_kwargs or {}))
    try:
        rig.start()
        fn(rig, res)
    except Exception as exc:  # noqa: BLE001 - a case that breaks is a MISS with the reason
        res.check(False, f"{type(exc).__name__}: {exc}")
    finally:
        if rig.idle_faults:
            res.details["idle_faults"] = rig.idle_faults
            res.figures["idle faults"] = len(rig.idle_faults)
        finish_rig(rig, res)
    return res


def wait_end(rig: Rig, exec_id: str, timeout: float, mark: int = 0):
    return rig.watcher.wait_event(lambda e: e.get("execution_id") == exec_id
                                  and e.get("event") in ("finished", "stopped", "fault"), timeout, mark)


# --------------------------------------------------------------------------- stop during motion
def case_stop(rig: Rig, res: RunResult) -> None:
    exec_id, _ = rig.start_slow_motion()
    rig.wait_moving()
    t_query = time.time()
    reply = rig.watcher.query("stop")
    t_reply = time.time()
    qs = first_quick_stop(rig, t_query)
    end = wait_end(rig, exec_id, 10)
    res.check(reply.get("stopped") is True and reply.get("was_running") is True, f"stop reply {reply}")
    if res.check(qs is not None, "no quick-stop controlword on the bus"):
        res.figures["query→QS ms"] = (qs.t - t_query) * 1000
        res.figures["SYNCs"] = syncs_between(rig, t_query, qs.t)
        res.check(qs.t >= t_query, "a quick stop on the bus before the stop query")
        res.check(res.figures["SYNCs"] <= 2, f"{res.figures['SYNCs']} SYNCs before the first quick stop (target ≤ 2)",
                  timing=True)
    res.figures["reply ms"] = (t_reply - t_query) * 1000
    res.check(end is not None and end[1]["event"] == "stopped", f"end event {end and end[1].get('event')}")
    sw = last_statuswords(rig)
    res.details["states"] = {n: state_of(s) for n, s in sw.items()}
    res.check(all(state_of(s) == "quick_stop_active" or state_of(s) in NOT_ENABLED_OK for s in sw.values()),
              f"drive states after stop {res.details['states']}")


def last_statuswords(rig: Rig) -> dict[int, int]:
    out: dict[int, int] = {}
    for f in rig.sniffer.frames:
        sw = statusword(f)
        if sw is not None:
            out[f.id - TPDO1_BASE] = sw
    return out


# --------------------------------------------------------------------------- following error
def case_following_error(rig: Rig, res: RunResult) -> None:
    q0 = rig.current_q()
    mark = len(rig.watcher.events)
    accepted = rig.watcher.query("execute", {"request": slow_move(q0, scale=0.5)}, timeout=30)
    exec_id = accepted["execution_id"]
    emcy = rig.sniffer.wait_for(lambda f: emcy_code(f) == 0x8611, 10)
    fault = rig.watcher.wait_event(lambda e: e.get("event") == "fault" and e.get("execution_id") == exec_id, 10, mark)
    if not res.check(emcy is not None, "no EMCY 0x8611 on the bus"):
        return
    node = emcy.id - 0x80
    qs = first_quick_stop(rig, emcy.t)
    res.details.update(node=node, fault=fault and fault[1])
    if res.check(qs is not None, "no quick stop after the following error"):
        res.figures["EMCY→QS ms"] = (qs.t - emcy.t) * 1000
        res.figures["SYNCs"] = syncs_between(rig, emcy.t, qs.t)
        res.check(res.figures["SYNCs"] <= 1, f"quick stop {res.figures['SYNCs']} SYNCs after the EMCY (target ≤ 1)")
    if res.check(fault is not None, "no fault event"):
        res.check(fault[1].get("node") == node and fault[1].get("code") == 0x8611, f"fault event {fault[1]}")
        res.figures["EMCY→event ms"] = (fault[0] - emcy.t) * 1000


# --------------------------------------------------------------------------- query flood
def case_flood(rig: Rig, res: RunResult, n: int = 200) -> None:
    exec_id, _ = rig.start_slow_motion()
    rig.wait_moving()
    s, keys = rig.watcher.client.session, rig.watcher.client.keys
    q0 = rig.current_q()
    plan_body = json.dumps({"path": {"kind": "joint", "waypoints": [q0, [q0[0] + 0.1] + q0[1:]]}, "grid": 50})
    handlers = []
    for i in range(n):
        key, body = [(keys.plan, plan_body), (keys.execute, '{"plan_id": "nope"}'),
                     (keys.enable, "{}"), (keys.execute, "not json")][i % 4]
        handlers.append(s.get(key, payload=body.encode(), timeout=20.0))
    t_stop = time.time()
    stop_reply = rig.watcher.query("stop", timeout=20)
    qs = first_quick_stop(rig, t_stop)
    answered, codes = 0, {}
    for h in handlers:
        for reply in h:
            answered += 1
            code = "ok" if reply.ok is not None else json.loads(reply.err.payload.to_bytes()).get("code", "?")
            codes[code] = codes.get(code, 0) + 1
            break
    res.figures["answered"] = answered
    res.details["codes"] = codes
    res.check(answered == n, f"{answered}/{n} flood queries answered")
    res.check(stop_reply.get("stopped") is True and stop_reply.get("was_running") is True, f"stop reply {stop_reply}")
    if res.check(qs is not None, "no quick stop on the bus after the stop query"):
        res.figures["stop→QS ms"] = (qs.t - t_stop) * 1000
        res.figures["SYNCs"] = syncs_between(rig, t_stop, qs.t)
    res.check(wait_end(rig, exec_id, 10) is not None, "no end event")


# --------------------------------------------------------------------------- bad inputs during motion
def bad_inputs(q0: list[float]) -> list[tuple[str, bytes]]:
    """18 queries a gateway must refuse while a motion runs (none of them may touch it)."""
    j = lambda o: json.dumps(o).encode()  # noqa: E731
    wp = [q0, [q0[0] + 0.1] + q0[1:]]
    return [
        ("plan", b"not json"), ("plan", b"[1, 2]"), ("plan", j({"path": {"kind": "joint"}})),
        ("plan", j({"path": {"kind": "joint", "waypoints": [q0, q0]}})),
        ("plan", j({"path": {"kind": "joint", "waypoints": [[0] * 5, [1] * 5]}})),
        ("plan", b'{"path": {"kind": "joint", "waypoints": [[NaN, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]]}}'),
        ("plan", j({"path": {"kind": "joint", "waypoints": wp}, "grid": -3})),
        ("plan", j({"path": {"kind": "joint", "waypoints": wp}, "profile": "paper-arm"})),
        ("plan", j({"path": {"kind": "joint", "waypoints": wp}, "bogus": 1})),
        ("plan", b"x" * (2 << 20)),
        ("execute", b"{}"), ("execute", j({"plan_id": "plan-unknown"})), ("execute", b"\xff\xfe"),
        ("execute", j({"request": {"path": {"kind": "joint", "waypoints": wp}}})),  # another motion is running
        ("execute", j({"plan_id": 7})), ("execute", j({"request": {"path": {"kind": "joint", "waypoints": wp}},
                                                       "approach": "yes"})),
        ("enable", b"{}"), ("enable", b"not json"),
    ]


def case_bad_inputs(rig: Rig, res: RunResult) -> None:
    q0 = rig.current_q()
    exec_id, t_start = rig.start_slow_motion(scale=0.15)
    rig.wait_moving(10)
    s, keys = rig.watcher.client.session, rig.watcher.client.keys
    codes, answered = [], 0
    for what, payload in bad_inputs(q0):
        got = None
        for reply in s.get(getattr(keys, what), payload=payload, timeout=20.0):
            got = "ok" if reply.ok is not None else json.loads(reply.err.payload.to_bytes()).get("code", "?")
            break
        codes.append(f"{what}:{got}")
        answered += got is not None and got != "ok"
    res.details["codes"] = codes
    res.figures["refused"] = answered
    res.check(answered == 18, f"{answered}/18 bad inputs refused: {codes}")
    end = wait_end(rig, exec_id, 30)
    res.check(end is not None and end[1]["event"] == "finished", f"motion end {end and end[1].get('event')}")
    res.check(first_quick_stop(rig, t_start - 1, timeout=0.1) is None, "a quick-stop controlword during the motion")
    if end is not None:
        st = end[1].get("statistics", {})
        res.figures["samples"] = st.get("samples_sent", 0)
        res.check(st.get("samples_sent") == st.get("n_samples"), f"samples {st.get('samples_sent')}/{st.get('n_samples')}")


# --------------------------------------------------------------------------- client disappears
def case_client_gone(rig: Rig, res: RunResult) -> None:
    req = Path(rig.log_dir) / "move.json"
    req.write_text(json.dumps(slow_move(rig.current_q(), scale=0.2)))
    mark = len(rig.watcher.events)
    client = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "client", "--name", rig.robot, "--connect",
                               rig.endpoint, "execute", "--request", str(req)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=ENV, cwd=ROOT)
    started = rig.watcher.wait_event(lambda e: e.get("event") == "started", 30, mark)
    client.kill()  # gone without a word while its motion runs
    client.wait(10)
    if not res.check(started is not None, "the client's execution never started"):
        return
    exec_id = started[1]["execution_id"]
    end = wait_end(rig, exec_id, 30)
    res.check(end is not None and end[1]["event"] == "finished", f"end event {end and end[1].get('event')}")
    res.check(first_quick_stop(rig, started[0] - 1, timeout=0.1) is None, "a quick stop after the client died")
    if end is not None:
        st = end[1].get("statistics", {})
        res.figures["samples"] = st.get("samples_sent", 0)


# --------------------------------------------------------------------------- drives killed
def case_drives_killed(rig: Rig, res: RunResult) -> None:
    t = targets()
    exec_id, _ = rig.start_slow_motion()
    rig.wait_moving()
    mark = len(rig.watcher.events)
    rig.sim.kill()
    t_kill = time.time()
    fault = rig.watcher.wait_event(lambda e: e.get("event") == "fault", 5, mark)
    last_tpdo = max((f.t for f in rig.sniffer.frames if statusword(f) is not None), default=None)
    if not res.check(fault is not None and last_tpdo is not None, "no fault event after the drives died"):
        return
    qs = first_quick_stop(rig, last_tpdo)  # sent in the cycle the loop detects the fault
    res.figures["last TPDO1→event ms"] = (fault[0] - last_tpdo) * 1000
    res.figures["kill→event ms"] = (fault[0] - t_kill) * 1000
    if res.check(qs is not None, "no quick stop on the bus after the drives died"):
        res.figures["last TPDO1→QS ms"] = (qs.t - last_tpdo) * 1000
        res.check(qs.t - last_tpdo <= t["drives_killed"], f"fault detected (quick stop on the bus) "
                  f"{ms(qs.t - last_tpdo)} ms after the last TPDO1 (target ≤ {ms(t['drives_killed'])})")
    res.check(fault[1].get("execution_id") == exec_id, f"fault event {fault[1]}")
    time.sleep(0.3)
    state = rig.watcher.wait_state(lambda s: s.get("cause") is not None, 5)
    res.details.update(fault=fault[1], state=state)
    named = nodes_named(state)
    res.details["nodes_named"] = named
    res.check(named == list(range(1, 7)), f"the state names nodes {named} of the 6 lost ones: "
                                          f"cause {state and state.get('cause')}, fault {state and state.get('fault')}, "
                                          f"drives {state and [d['state'] for d in state['drives']]}")


def nodes_named(state: dict | None) -> list[int]:
    """Nodes the state shows as lost or faulted: in its cause, its fault text or its drive list."""
    if state is None:
        return []
    import re

    text = json.dumps(state.get("cause")) + " " + str(state.get("fault") or "")
    named = {int(n) for n in re.findall(r"node (\d+)", text)}
    for group in re.findall(r"nodes ((?:\d+(?:, | and )?)+)", text):
        named |= {int(n) for n in re.findall(r"\d+", group)}
    named |= {int(n) for n in state.get("silent_nodes") or []}
    named |= {d["node_id"] for d in state.get("drives", []) if d.get("state") not in ("operation_enabled",)
              and d.get("state") in ("unknown", "lost", "fault", "fault_reaction_active", "undefined")}
    return sorted(named)


# --------------------------------------------------------------------------- gateway SIGKILL / SIGSTOP
def dead_gateway_sequence(rig: Rig, res: RunResult, t_signal: float) -> dict[int, list[int]]:
    """After the gateway went silent: its last frames, each drive's EMCYs, the time to the first one."""
    t = targets()
    sn = rig.sniffer
    time.sleep(t["heartbeat_timeout"] + 0.4)  # long enough for the heartbeat consumer to fire too
    gw_frames = [f for f in sn.frames if is_gateway_frame(f)]
    last_gw = max(f.t for f in gw_frames if f.t <= t_signal + 0.05)
    late = [f for f in gw_frames if f.t > t_signal + 0.1]  # a stalled sender's queue may flush within ms
    res.check(not late, f"{len(late)} gateway frames after it was signalled")
    last_sync = max(f.t for f in gw_frames if f.id == SYNC_ID and f.t <= last_gw)
    last_hb = max((f.t for f in gw_frames if f.id == GATEWAY_HB_ID and f.t <= last_gw), default=None)
    emcys: dict[int, list[tuple[float, int]]] = {}
    for f in sn.frames:
        code = emcy_code(f)
        if code is not None and f.t > last_gw:
            emcys.setdefault(f.id - 0x80, []).append((f.t, code))
    nodes = list(range(1, 7))
    firsts = {n: emcys[n][0][0] - last_gw for n in nodes if n in emcys}
    res.details.update(last_gateway_frame=last_gw, last_sync=last_sync, last_heartbeat=last_hb,
                       emcys={n: [hex(c) for _, c in v] for n, v in emcys.items()})
    res.check(len(firsts) == 6, f"drives without an EMCY: {[n for n in nodes if n not in firsts]}")
    if firsts:
        worst = max(firsts.values())
        res.figures["last frame→EMCY ms (worst)"] = worst * 1000
        res.check(worst <= t["dead_gateway"], f"worst drive out of operation after {ms(worst)} ms "
                                               f"(target ≤ {ms(t['dead_gateway'])})")
    return {n: [c for _, c in v] for n, v in emcys.items()}


def sdo_states(rig: Rig, res: RunResult) -> None:
    states = {n: state_of(rig.sniffer.sdo_statusword(n)) for n in range(1, 7)}
    res.details["sdo_states"] = states
    res.check(all(s in NOT_ENABLED_OK for s in states.values()), f"drive states {states}")


def case_sigkill(rig: Rig, res: RunResult) -> None:
    rig.start_slow_motion()
    rig.wait_moving()
    rig.track()  # planner workers and resource tracker: they must die with the gateway
    t_signal = time.time()
    rig.gateway.kill()
    codes = dead_gateway_sequence(rig, res, t_signal)
    # a drive faults on whichever of its RPDO deadline (0x8250) and SYNC window (0x8700) runs out first (the
    # other is only watched in operation enabled), then its consumer heartbeat (0x8130) runs out too
    res.check(len(codes) == 6 and all(c[0] in (0x8250, 0x8700) and 0x8130 in c for c in codes.values()),
              f"EMCY codes {res.details.get('emcys')}")
    sdo_states(rig, res)


def case_sigstop(rig: Rig, res: RunResult) -> None:
    rig.start_slow_motion()
    rig.wait_moving()
    mark = len(rig.watcher.events)
    t_signal = time.time()
    rig.gateway.signal(signal.SIGSTOP)
    try:
        dead_gateway_sequence(rig, res, t_signal)
        sdo_states(rig, res)
    finally:
        rig.gateway.signal(signal.SIGCONT)
    t_cont = time.time()
    after = res.sub["sigstop_resume"] = RunResult()
    fault = rig.watcher.wait_event(lambda e: e.get("event") == "fault", 10, mark)
    after.details["fault_after_cont"] = fault and fault[1]
    if after.check(fault is not None, "no fault event after SIGCONT"):
        after.figures["SIGCONT→fault event ms"] = (fault[0] - t_cont) * 1000
    recover(rig, after)


def recover(rig: Rig, res: RunResult) -> None:
    """enable + a short execute to the end, without restarting anything."""
    rig.watcher.wait_state(lambda s: s.get("loop") not in ("stopping", "disabling", "moving"), 5)
    time.sleep(0.2)
    try:
        reply = rig.watcher.query("enable", timeout=20)
    except (GatewayError, GatewayUnavailable) as exc:
        res.check(False, f"enable failed: {exc}")
        return
    res.details["enable"] = reply
    q0 = rig.current_q()
    try:
        accepted = rig.watcher.query("execute", {"request": slow_move(q0, scale=0.5, span=0.2)}, timeout=30)
    except (GatewayError, GatewayUnavailable) as exc:
        res.check(False, f"execute after enable failed: {exc}")
        return
    end = wait_end(rig, accepted["execution_id"], 30)
    res.check(end is not None and end[1]["event"] == "finished", f"execute after enable: {end and end[1]}")


# --------------------------------------------------------------------------- bus server killed
def case_bus_killed(rig: Rig, res: RunResult) -> None:
    t = targets()
    exec_id, _ = rig.start_slow_motion()
    rig.wait_moving()
    mark = len(rig.watcher.events)
    last_frame = rig.sniffer.frames[-1].t
    rig.bus.process.kill()
    rig.bus.process.wait(5)
    t_kill = time.time()
    fault = rig.watcher.wait_event(lambda e: e.get("event") == "fault", 5, mark)
    res.details["events"] = [e for _, e in rig.watcher.events[mark:]]
    if res.check(fault is not None, "no fault event after the bus server died"):
        res.figures["kill→fault event ms"] = (fault[0] - t_kill) * 1000
        # the first send after the kill fails within a period; the event must follow within one more
        res.check(fault[0] - t_kill <= 2 * t["period"],
                  f"fault event {ms(fault[0] - t_kill)} ms after the kill (target ≤ {ms(2 * t['period'])})")
    res.details["last_frame_before_kill"] = last_frame
    answered = answers_while_bus_down(rig)
    res.details["answers_bus_down"] = answered
    res.check(all(v != "no answer" for v in answered.values()), f"not answered with the bus down: {answered}")
    rig.bus.process = None
    rig.sniffer.close()
    rig.start_bus()
    restored = rig.watcher.wait_event(lambda e: e.get("event") == "bus_restored", 15, mark)
    res.check(restored is not None, "no bus_restored event after the bus server came back")
    rig.start_sniffer()
    if rig.sim.popen.poll() is not None:
        res.check(False, f"sim-drives exited with {rig.sim.popen.returncode} when the bus server died "
                         "(no reconnect)")
    recover(rig, res)


def answers_while_bus_down(rig: Rig) -> dict[str, str]:
    out = {}
    after = time.time()
    out["state"] = "ok" if rig.watcher.wait_state(lambda s: rig.watcher.state_time > after, 3) else "no answer"
    for what in ("stop", "enable"):
        try:
            rig.watcher.query(what, timeout=10)
            out[what] = "ok"
        except GatewayError as exc:
            out[what] = f"error {exc.code}"
        except GatewayUnavailable:
            out[what] = "no answer"
    return out


# --------------------------------------------------------------------------- the campaign
RUNNERS: dict[str, tuple[Callable, dict]] = {
    "stop": (case_stop, {}),
    # the kinematic axis model (a 25 Hz tracking loop) lags a fast move by several mrad: a 2 mrad window trips
    "following_error": (case_following_error, {"sim_args": ("--model", "kinematic")}),
    "flood": (case_flood, {}),
    "bad_inputs": (case_bad_inputs, {}),
    "client_gone": (case_client_gone, {}),
    "drives_killed": (case_drives_killed, {}),
    # the drives' own supervision timers run in the simulator's Python tick thread; with the twin's physics in the
    # same process they fired up to ~25 ms late on this 2-core VM (issue #19: 5 of 20 runs over 208 ms); the
    # default kinematic axes here, the twin with --model twin / both (main), the same target for both
    "sigkill": (case_sigkill, {"sim_args": ("--model", "kinematic")}),
    "sigstop": (case_sigstop, {"sim_args": ("--model", "kinematic")}),
    "bus_killed": (case_bus_killed, {}),
    "drives_restarted": (case_drives_restarted, {"sim_args": ("--model", "kinematic")}),
    "second_master": (case_second_master, {"sim_args": ("--model", "kinematic")}),
}


#: the cases whose simulated drives ``--model`` chooses (the gateway SIGKILL / SIGSTOP rows)
MODEL_CASES = ("sigkill", "sigstop")
TWIN_SUFFIX = " (twin)"


def run(case: str, runs: int, log: Callable[[str], None] = lambda s: None,
        model: str | None = None) -> list[CaseResult]:
    """``runs`` runs of ``case`` on fresh rigs; ``model`` (``twin`` / ``kinematic``) overrides the case's
    simulated drives, and ``twin`` names its rows ``CASE (twin)``."""
    fn, kwargs = RUNNERS[case]
    suffix = ""
    if model is not None:
        kwargs = {**kwargs, "sim_args": ("--model", model)}
        suffix = TWIN_SUFFIX if model == "twin" else ""
    global PROFILE
    results = []
    for i in range(runs):
        saved = PROFILE
        tmp = None
        if case == "following_error":  # a tiny following error window (0x6065) so the drives' lag trips it
            tmp = tempfile.TemporaryDirectory(prefix="vsgate-fc-profile-")
            PROFILE = str(profile_copy("ur10", Path(tmp.name), following_error_window=0.002))
        try:
            r = run_case(fn, kwargs)
        finally:
            PROFILE = saved
            if tmp is not None:
                tmp.cleanup()
        results.append(r)
        log(f"  {case}{suffix} run {i + 1}/{runs}: {'PASS' if r.passed else 'MISS'} "
            + " ".join(f"{k}={v:.1f}" for k, v in r.figures.items()) + ("" if r.passed else f" ({'; '.join(r.notes)})"))
        for name, sub in r.sub.items():
            log(f"    {name}: {'PASS' if sub.passed else 'MISS'} " + " ".join(f"{k}={v:.1f}" for k, v in sub.figures.items())
                + ("" if sub.passed else f" ({'; '.join(sub.notes)})"))
    subs = list(dict.fromkeys(name for r in results for name in r.sub))
    return [CaseResult(case + suffix, results)] + [CaseResult(name + suffix, [r.sub[name] for r in results
                                                                        if name in r.sub]) for name in subs]


def summarize(figures: list[float]) -> str:
    if not figures:
        return "-"
    if len(figures) == 1:
        return f"{figures[0]:.1f}"
    s = sorted(figures)
    return f"{s[0]:.1f}/{s[len(s) // 2]:.1f}/{s[-1]:.1f}"


def table(results: list[CaseResult]) -> str:
    t = targets()
    target_text = {
        "stop": "QS ≤ 2 SYNCs after the query",
        "following_error": "EMCY 0x8611 → QS next cycle",
        "flood": "200/200 answered, stop works",
        "bad_inputs": "18 refused, motion unaffected",
        "client_gone": "motion runs to its end",
        "drives_killed": f"fault event ≤ {ms(t['drives_killed'])} ms after last TPDO1, nodes named",
        "sigkill": f"all drives out ≤ {ms(t['dead_gateway'])} ms after last frame",
        "sigstop": f"all drives out ≤ {ms(t['dead_gateway'])} ms after last frame",
        "sigstop_resume": "after SIGCONT: fault event, enable + execute",
        "bus_killed": f"fault ≤ {ms(2 * t['period'])} ms, answers, recovery",
        "drives_restarted": "drive_rebooted ≤ 5 s, enable + execute ≤ 10 s, same gateway",
        "second_master": "serve, replay refused ≤ 10 s; first gateway undisturbed",
    }
    rows = [("case", "runs", "result", "target", "figures (min/median/max)")]
    for c in results:
        names = []
        for r in c.runs:
            names += [k for k in r.figures if k not in names]
        figs = "; ".join(f"{k} {summarize([r.figures[k] for r in c.runs if k in r.figures])}" for k in names)
        passed = sum(r.passed for r in c.runs)
        rows.append((c.case, str(len(c.runs)), f"{'PASS' if c.passed else 'MISS'} {passed}/{len(c.runs)}",
                     target_text[c.case.removesuffix(TWIN_SUFFIX)], figs))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(r[i].ljust(widths[i]) for i in range(4)) + "  " + r[4] for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    misses = [f"  {c.case} run {i + 1}: {'; '.join(r.notes)}" for c in results for i, r in enumerate(c.runs)
              if not r.passed]
    return "\n".join(lines + (["", "misses:"] + misses if misses else []))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", action="append", choices=CASES, help="run only this case (repeatable)")
    ap.add_argument("--runs", type=int, default=None, help="runs of sigkill and sigstop (default 10, --quick 2)")
    ap.add_argument("--quick", action="store_true", help="2 runs of sigkill and sigstop")
    ap.add_argument("--model", choices=("kinematic", "twin", "both"), default="both",
                    help="simulated drives of the sigkill / sigstop cases (default both: a row for each)")
    ap.add_argument("--nice", type=int, default=0, metavar="N",
                    help="niceness added to every process of the cell (root: e.g. -10 on a shared host; default 0)")
    ap.add_argument("--json", metavar="FILE", help="write every run's figures and notes as JSON")
    ap.add_argument("-q", "--quiet", action="store_true", help="only the table")
    args = ap.parse_args(argv)
    import tools.fault_rig as fault_rig

    fault_rig.CELL_NICENESS = args.nice
    repeated = args.runs if args.runs is not None else (2 if args.quick else 10)
    if repeated < 1:
        ap.error("--runs must be ≥ 1")
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    results = []
    for case in args.case or CASES:
        if case not in MODEL_CASES:
            log(f"{case}:")
            results += run(case, 1, log)
            continue
        for model in (("kinematic", "twin") if args.model == "both" else (args.model,)):
            log(f"{case} ({model}):")
            results += run(case, repeated, log, model)
    print(table(results), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps([{"case": c.case, "passed": c.passed,
                                                "runs": [asdict(r) for r in c.runs]} for c in results],
                                              indent=1, default=str))
    return 0 if all(c.passed for c in results) else 1


if __name__ == "__main__":
    sys.exit(main())

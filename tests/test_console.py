"""The operator console at the server level: HTTP endpoints and WebSocket frames of a console that is a real
Zenoh client (loopback) of a real gateway over simulated CiA 402 drives (python-can virtual bus, canopen)."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from conftest import gateway_rig
from console_helpers import EXAMPLES, console_app, gateway_endpoint
from gateway_helpers import joint_request, wait_end, wait_progress, wait_state
from vsgate import cli
from vsgate.commands.console import console_settings
from vsgate.console.app import ConsoleOptions, build_app
from vsgate.console.bridge import Bridge
from vsgate.console.profiles import ProfileBook
from vsgate.console.server import announcement, is_loopback_host, required_token
from vsgate.console.validation import field_of
from vsgate.gateway.config import LOOPBACK_ENV, ZenohSettings, build_config, free_port, loopback_endpoint
from vsgate.gateway.service import Gateway, GatewayOptions
from vsgate.profile import load_profile
from vsgate.recording.writer import RecordingStore

BAD_PROGRAM = {"path": {"kind": "program", "start": [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0],
                        "moves": [{"kind": "linear", "target": [-0.49, -0.16]}]}}


@pytest.fixture(scope="module")
def profile():
    return load_profile("ur10")


@pytest.fixture(scope="module")
def cell(profile, tmp_path_factory):
    """(gateway, client, motion, recordings dir) of a ur10 gateway on simulated drives, drives enabled."""
    rec = tmp_path_factory.mktemp("recordings")
    with gateway_rig(profile, recordings=RecordingStore(rec)) as (gw, client, motion):
        yield gw, client, motion, rec


@pytest.fixture(scope="module")
def web(cell):
    gw, _client, _motion, rec = cell
    with console_app(gateway_endpoint(gw), record_dir=rec) as (app, bridge):
        with TestClient(app) as tc:
            yield tc, bridge


def test_the_page_and_the_vendored_plotting_library_are_served_and_the_robot_is_listed(web):
    tc, _ = web
    page = tc.get("/")
    assert page.status_code == 200 and "uPlot.iife.min.js" in page.text and "btn-stop" in page.text
    lib = tc.get("/static/vendor/uplot/uPlot.iife.min.js")
    assert lib.status_code == 200 and "uPlot" in lib.text
    assert "MIT" in tc.get("/static/vendor/uplot/LICENSE").text
    assert {"robot": "ur10", "alive": True, "has_state": True} in tc.get("/api/robots").json()["robots"]
    info = tc.get("/api/info").json()
    assert info == {"read_only": False, "token_required": False, "frame_period": 0.04}


def test_websocket_frames_carry_the_gateways_state_and_the_motion_as_it_runs(web, cell, profile):
    tc, _ = web
    gw, client, motion, _ = cell
    q0 = np.asarray(client.next_state(5.0)["q"])
    plan = client.plan(joint_request(q0, q0 + np.array([0.4, -0.2, 0.2, 0.3, -0.3, 0.4]), scale=0.5))
    with tc.websocket_connect("/ws?robot=ur10") as ws, client.subscribe("events") as events:
        first = json.loads(ws.receive_text())
        assert first["type"] == "frame" and first["robot"] == "ur10"
        accepted = client.execute(plan_id=plan["plan_id"])
        progress, during, frames = [], [], 0
        while frames < 400 and not (progress and progress[-1] > 0.5):
            frame = json.loads(ws.receive_text())
            frames += 1
            running = [s for s in frame["states"] if s.get("execution")]
            progress += [s["execution"]["progress"] for s in running]
            during += running
        end = wait_end(events, accepted["execution_id"])
        assert end["event"] == "finished", (end.get("kind"), end.get("message"))
        assert progress == sorted(progress) and progress[-1] > 0.5
        # what the page shows of the loop while the arm moves: lateness, overruns of cycles, the override
        streaming = [s for s in during if s["execution"]["progress"] > 0]
        assert streaming and all(s["servo"]["lateness"] is not None and s["override"] == 1.0 for s in streaming)
        cycles = [s["servo"]["cycles"] for s in during]
        assert cycles == sorted(cycles) and cycles[-1] > 0
        assert all(0 <= s["servo"]["overruns"] <= s["servo"]["cycles"] for s in during)
        time.sleep(0.3)
        at_rest = time.time()
        frame = json.loads(ws.receive_text())
        while not (frame["states"] and frame["states"][-1]["received"] > at_rest):  # frames queue up: read on
            frame = json.loads(ws.receive_text())
    last = frame["states"][-1]
    state = client.next_state(5.0)
    np.testing.assert_allclose(last["q"], state["q"], atol=1e-6)  # at rest: the console shows what the gateway does
    servo = last["servo"]
    np.testing.assert_allclose(servo["target"], state["servo"]["target"], atol=1e-9)
    assert servo["nmt"] == ["operational"] * 6 and 0 < servo["bus_load"] < servo["max_bus_load"]
    assert len(servo["following_error"]) == 6 and len(last["tool"]) == 3
    assert [d["state"] for d in last["drives"]] == ["operation_enabled"] * 6


def test_a_malformed_program_is_refused_with_the_validators_message_for_the_field(web, cell, profile):
    tc, bridge = web
    checked = tc.post("/api/robots/ur10/validate", json={"request": BAD_PROGRAM}).json()
    assert checked["ok"] is False
    [err] = checked["errors"]
    assert err["field"] == "path.moves[0].target" and "must have 3 numbers, got 2" in err["message"]
    planned = tc.post("/api/robots/ur10/plan", json={"text": json.dumps(BAD_PROGRAM)}).json()
    assert planned["ok"] is False and planned["errors"][0]["field"] == "path.moves[0].target"
    # the gateway's own answer names the same field in the same words
    answer = bridge.answer("ur10", "plan", BAD_PROGRAM)
    assert answer["ok"] is False and field_of(answer["error"]["message"]) == "path.moves[0].target"
    broken = tc.post("/api/robots/ur10/validate", json={"text": '{"path": {"kind": '}).json()
    assert broken["errors"][0]["field"] == "" and "malformed JSON" in broken["errors"][0]["message"]
    other = tc.post("/api/robots/ur10/validate", json={"request": {**BAD_PROGRAM, "profile": "paper-arm"}}).json()
    assert other["errors"][0]["field"] == "profile"


def test_a_program_is_planned_through_the_gateway_with_the_demos_figures(web):
    tc, _ = web
    examples = [e["name"] for e in tc.get("/api/robots/ur10/examples").json()["examples"]]
    assert examples[0] == "demo" and "ur10-pick-place.json" in examples and "paper-line.json" not in examples
    request = tc.get("/api/robots/ur10/examples/ur10-pick-place.json").json()["request"]
    reply = tc.post("/api/robots/ur10/plan", json={"request": request, "override": 0.5}).json()
    assert reply["ok"] is True, reply
    plan = reply["plan"]
    assert plan["override"] == 0.5 and plan["plan_id"].startswith("plan-")
    assert [m["move"] for m in plan["moves"]] == list(range(6))
    assert [b["after_move"] for b in plan["blends"]] == [1, 2, 3]
    sdot = plan["sdot"]
    assert len(sdot["boundaries"]) == 7 and len(sdot["blends"]) == 3
    assert sdot["s"] == sorted(sdot["s"]) and min(sdot["sd"]) == 0.0 and max(sdot["sd"]) > 0
    kinds = [p["kind"] for p in plan["path"]["pieces"]]
    assert kinds.count("blend") == 3 and kinds.count("move") == 6
    png = tc.get(plan["png"])
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_control_answers_are_the_gateways_refusals_included(web, cell):
    tc, _ = web
    assert tc.post("/api/robots/ur10/enable", json={}).json()["reply"]["enabled"] is True
    idle = tc.post("/api/robots/ur10/stop", json={"mode": "path"}).json()
    assert idle["ok"] is True and idle["reply"]["was_running"] is False
    refused = tc.post("/api/robots/ur10/execute", json={"plan_id": "plan-000000000000"}).json()
    assert refused["ok"] is False and refused["error"]["code"] == "unknown_plan"
    bad = tc.post("/api/robots/ur10/override", json={"factor": 3}).json()
    assert bad["ok"] is False and "factor" in bad["error"]["message"]
    assert tc.post("/api/robots/ur10/dance", json={}).status_code == 404


def test_recordings_are_listed_with_their_summary_downloadable_and_dry_run(web, cell):
    tc, _ = web
    _gw, client, _motion, rec = cell
    q0 = np.asarray(client.next_state(5.0)["q"])
    end = client.execute_and_wait(request=joint_request(q0, q0 + 0.1, scale=0.5))
    assert end["event"] == "finished"
    listing = tc.get("/api/recordings").json()
    assert listing["directory"] == str(rec)
    newest = listing["recordings"][0]
    assert newest["result"] == "finished" and newest["duration"] > 0 and newest["peak_following_error"] >= 0
    log = tc.get(f"/api/recordings/{newest['log']}")
    assert log.status_code == 200 and log.text.startswith("(") and " 080#" in log.text  # candump lines, SYNC
    side = tc.get(f"/api/recordings/{newest['sidecar']}").json()
    assert side["format"].startswith("vsgate-recording/") and side["result"]["outcome"] == "finished"
    assert tc.get("/api/recordings/..%2Fpyproject.toml").status_code == 404
    report = tc.post(f"/api/recordings/{newest['name']}/dry-run", json={}).json()
    assert report["ok"] is True and report["samples"] > 0 and len(report["joints"]) == 6
    assert "%" in report["bus_load"]


def test_the_demos_recordings_are_listed_beside_the_gateways_each_saying_where_it_comes_from(web, cell):
    tc, _ = web
    _gw, client, motion, rec = cell
    q0 = np.asarray(client.next_state(5.0)["q"])
    gateway_end = client.execute_and_wait(request=joint_request(q0, q0 + 0.05, scale=0.5))
    # the demo's store: the recordings directory's demo/ subdirectory, its own retention (vsgate demo's default)
    store, motion.recordings = motion.recordings, RecordingStore(rec / "demo", keep=3)
    try:
        demo_end = client.execute_and_wait(request=joint_request(q0 + 0.05, q0, scale=0.5))
    finally:
        motion.recordings = store
    assert gateway_end["event"] == demo_end["event"] == "finished"
    assert gateway_end["recording"].startswith(str(rec)) and demo_end["recording"].startswith(str(rec / "demo"))
    listing = tc.get("/api/recordings").json()
    assert listing["directories"] == {"gateway": str(rec), "demo": str(rec / "demo")}
    newest, before = listing["recordings"][:2]  # newest first, across both directories
    assert (newest["source"], newest["directory"]) == ("demo", str(rec / "demo"))
    assert newest["log"] == Path(demo_end["recording"]).name and newest["result"] == "finished"
    assert (before["source"], before["log"]) == ("gateway", Path(gateway_end["recording"]).name)
    assert all(r["source"] in ("gateway", "demo") for r in listing["recordings"])
    log = tc.get(f"/api/recordings/{newest['log']}")  # downloadable and replayable like the gateway's own
    assert log.status_code == 200 and log.text == Path(demo_end["recording"]).read_text()
    report = tc.post(f"/api/recordings/{newest['name']}/dry-run", json={}).json()
    assert report["ok"] is True and report["samples"] > 0


def ready(client) -> None:
    """Drives enabled (a stall of this shared host can fault the simulated drives between tests: SYNC lost;
    enable clears it, as an operator would)."""
    if client.next_state(5.0)["status"] != "enabled":
        assert client.enable()["enabled"]


def frames_until(ws, predicate, limit: int = 500) -> dict:
    """The first WebSocket frame (of at most ``limit``) with a state message for which ``predicate`` holds;
    that state."""
    for _ in range(limit):
        match = [s for s in json.loads(ws.receive_text())["states"] if predicate(s)]
        if match:
            return match[-1]
    raise AssertionError(f"no such state in {limit} frames")


def test_a_pasted_program_is_planned_and_executed_through_the_console_with_the_approach_move(web, cell):
    tc, _ = web
    _gw, client, _motion, _ = cell
    ready(client)
    q0 = np.asarray(client.next_state(5.0)["q"])
    start, end_q = q0 + 0.15, q0 + np.array([0.35, -0.05, 0.3, 0.25, 0.1, 0.3])  # the path starts away from the arm
    text = json.dumps(joint_request(start, end_q, scale=0.5), indent=2)  # as pasted into the page
    planned = tc.post("/api/robots/ur10/plan", json={"text": text, "override": 1.0}).json()
    assert planned["ok"] is True, planned
    plan_id = planned["plan"]["plan_id"]
    far = tc.post("/api/robots/ur10/execute", json={"plan_id": plan_id}).json()
    assert far["ok"] is False and far["error"]["code"] == "refused" and far["error"]["approach_available"] is True
    with client.subscribe("events") as events:
        accepted = tc.post("/api/robots/ur10/execute", json={"plan_id": plan_id, "approach": True}).json()
        assert accepted["ok"] is True, accepted
        reply = accepted["reply"]
        assert reply["plan_id"] == plan_id and reply["approach"]["duration"] > 0
        end = wait_end(events, reply["execution_id"])
    assert end["event"] == "finished", (end.get("kind"), end.get("message"))
    np.testing.assert_allclose(end["statistics"]["final_positions"], end_q, atol=2e-3)


def test_stop_along_the_path_resume_and_quick_stop_from_the_console(web, cell):
    tc, _ = web
    _gw, client, _motion, _ = cell
    ready(client)
    q0 = np.asarray(client.next_state(5.0)["q"])
    q1 = q0 + np.array([0.9, 0.4, -0.5, 0.6, 0.5, -0.7])
    plan = client.plan(joint_request(q0, q1, scale=0.3))
    with client.subscribe("events") as events:
        started = tc.post("/api/robots/ur10/execute", json={"plan_id": plan["plan_id"]}).json()
        assert started["ok"] is True, started
        accepted = started["reply"]
        wait_progress(client, 0.3)
        stopped = tc.post("/api/robots/ur10/stop", json={"mode": "path"}).json()
        assert stopped["ok"] is True and stopped["reply"]["mode"] == "path" and stopped["reply"]["resumable"], stopped
        assert wait_end(events, accepted["execution_id"])["event"] == "stopped"
        resumed = tc.post("/api/robots/ur10/resume", json={}).json()
        assert resumed["ok"] is True and resumed["reply"]["resumed"] == accepted["execution_id"], resumed
        wait_progress(client, 0.3)
        quick = tc.post("/api/robots/ur10/stop", json={"mode": "quick"}).json()
        assert quick["ok"] is True and quick["reply"]["mode"] == "quick", quick
        end = wait_end(events, resumed["reply"]["execution_id"])
    assert end["event"] == "stopped" and end.get("mode") != "path"
    wait_state(client, lambda st: st["execution"] is None)
    nothing = tc.post("/api/robots/ur10/resume", json={}).json()  # the refusal is the answer the page shows
    assert nothing["ok"] is False and nothing["error"]["code"] == "refused", nothing
    assert tc.post("/api/robots/ur10/enable", json={}).json()["reply"]["enabled"] is True


def test_a_drive_fault_shows_its_cause_and_the_event_history_in_the_live_view(web, cell):
    tc, _ = web
    _gw, client, motion, _ = cell
    ready(client)
    drive = motion.sim_arm.drives[4]
    with tc.websocket_connect("/ws?robot=ur10") as ws:  # its first frame holds the states of the last seconds
        injected = time.time()
        drive.inject_fault(0x7300)
        faulted = frames_until(ws, lambda st: st["received"] > injected and st.get("cause") is not None)
    cause = faulted["cause"]
    assert cause["node"] == drive.node_id and cause["kind"] and cause["message"], cause
    assert faulted["drives"][4]["state"] == "fault"
    with tc.websocket_connect("/ws?robot=ur10") as ws:  # a page opened later: the history comes in its first frame
        history = json.loads(ws.receive_text())["events"]
    assert any(e["event"] == "fault" and e["node"] == drive.node_id and e["code"] == 0x7300 for e in history)
    assert tc.post("/api/robots/ur10/enable", json={}).json()["reply"]["enabled"] is True
    enabled = time.time()
    with tc.websocket_connect("/ws?robot=ur10") as ws:
        cleared = frames_until(ws, lambda st: st["received"] > enabled)
    assert cleared["cause"] is None and cleared["status"] == "enabled", cleared
    assert {d["state"] for d in cleared["drives"]} == {"operation_enabled"}


def test_read_only_console_offers_no_control_but_watches_and_plans(cell):
    gw, client, _motion, _ = cell
    with console_app(gateway_endpoint(gw), read_only=True) as (app, _bridge), TestClient(app) as tc:
        assert tc.get("/api/info").json()["read_only"] is True
        for action in ("execute", "enable", "stop", "resume", "override"):
            r = tc.post(f"/api/robots/ur10/{action}", json={})
            assert r.status_code == 403 and r.json()["error"]["code"] == "read_only"
        q0 = client.next_state(5.0)["q"]
        assert tc.post("/api/robots/ur10/validate", json={"request": joint_request(q0, np.add(q0, 0.1))}).json()["ok"]


def test_behind_the_gateways_acl_a_viewer_console_cannot_execute_and_an_operator_console_can(profile):
    port = free_port()
    settings = ZenohSettings(config_file=str(EXAMPLES / "gateway-acl.json5"), listen=(loopback_endpoint(port),),
                             loopback_only=True)
    with Gateway(build_config(settings), profile, None, GatewayOptions(robot="ur10", plan_processes=0)):
        with console_app(loopback_endpoint(port), account="viewer") as (app, _), TestClient(app) as tc:
            refused = tc.post("/api/robots/ur10/execute", json={"plan_id": "plan-000000000000"}).json()
            assert refused["ok"] is False and refused["error"]["code"] == "unavailable"
            assert "access control" in refused["error"]["message"]
        with console_app(loopback_endpoint(port), account="operator") as (app, _), TestClient(app) as tc:
            reached = tc.post("/api/robots/ur10/execute", json={"plan_id": "plan-000000000000"}).json()
            assert reached["ok"] is False and reached["error"]["code"] == "unknown_plan"  # the gateway answered


def test_beyond_loopback_a_token_is_required(cell):
    assert is_loopback_host("127.0.0.1") and is_loopback_host("::1") and is_loopback_host("localhost")
    assert not is_loopback_host("0.0.0.0") and not is_loopback_host("192.168.1.5")
    assert required_token("127.0.0.1", None) is None and len(required_token("0.0.0.0", None)) >= 24
    assert required_token("0.0.0.0", "given") == "given"
    gw = cell[0]
    with console_app(gateway_endpoint(gw), token="s3cret") as (app, _), TestClient(app) as tc:
        assert tc.get("/api/robots").status_code == 401
        assert tc.get("/api/robots", headers={"X-Console-Token": "wrong"}).status_code == 401
        assert tc.get("/api/robots", headers={"X-Console-Token": "s3cret"}).status_code == 200
        with pytest.raises(WebSocketDisconnect) as closed, tc.websocket_connect("/ws?robot=ur10"):
            pass
        assert closed.value.code == 4401  # the live view too: nothing without the token
        with tc.websocket_connect("/ws?robot=ur10&token=s3cret") as ws:
            assert json.loads(ws.receive_text())["type"] == "frame"
        page = tc.get("/?token=s3cret")
        assert page.status_code == 200 and "vsgate_console_token=s3cret" in page.headers["set-cookie"]
        assert tc.get("/api/info").status_code == 200  # the cookie set above


def test_a_console_connected_to_several_gateways_lists_and_reaches_each_robot():
    """``vsgate console --connect A --connect B``: a Zenoh client would hold one session, to one of them; the
    console is then a peer that listens nowhere, connected to both."""
    profile = load_profile("ur10")
    ports = {"left": free_port(), "right": free_port()}
    gateways = [Gateway(build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True)), profile,
                        None, GatewayOptions(robot=robot, plan_processes=0)) for robot, port in ports.items()]
    args = Namespace(zenoh_config=None, mode=None, listen=None,
                     connect=[loopback_endpoint(port) for port in ports.values()])
    settings = console_settings(args)
    assert settings.mode == "peer" and settings.listen == () and settings.connect == tuple(args.connect)
    assert console_settings(Namespace(zenoh_config=None, mode=None, listen=None, connect=None)).mode == "client"
    try:
        for gw in gateways:
            gw.start()
        bridge = Bridge(build_config(settings), timeout=10.0)
        try:
            assert bridge.wait_robot("left", 15.0) and bridge.wait_robot("right", 15.0)
            with TestClient(build_app(bridge, ProfileBook({"left": "ur10", "right": "ur10"}), ConsoleOptions())) as tc:
                listed = tc.get("/api/robots").json()["robots"]
                assert [(r["robot"], r["alive"]) for r in listed] == [("left", True), ("right", True)]
                for robot in ports:  # each gateway answers for its own robot (no drives: refused, by name)
                    answer = tc.post(f"/api/robots/{robot}/stop", json={"mode": "path"}).json()
                    assert answer["error"]["code"] == "refused" and f"gateway {robot} " in answer["error"]["message"]
        finally:
            bridge.close()
    finally:
        for gw in gateways:
            gw.close()


def test_the_start_lines_say_when_a_token_is_required_and_the_url_carries_it():
    beyond = ConsoleOptions(token=required_token("0.0.0.0", None))
    lines = announcement("0.0.0.0", beyond, f"http://0.0.0.0:8470/?token={beyond.token}")
    assert "bound to 0.0.0.0, beyond loopback: every request needs the token" in lines[0]
    assert lines[1] == f"vsgate console: open http://0.0.0.0:8470/?token={beyond.token}"
    assert announcement("127.0.0.1", ConsoleOptions(read_only=True), "http://127.0.0.1:8470/") == \
        ["vsgate console: read-only, open http://127.0.0.1:8470/"]


def test_vsgate_console_with_a_simulated_cell_says_what_it_requires_and_serves_the_page(tmp_path):
    """The command as ``./dev.sh console`` runs it (``--sim-cell``: the gateway on simulated drives in a process of
    its own), on a free loopback port: its start lines, the page behind the token, the cell's robot listed."""
    proc = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "console", "--sim-cell", "ur10", "--sim-model",
                             "kinematic", "--record-dir", str(tmp_path), "--port", "0", "--token", "s3cret",
                             "--read-only", "--frame-rate", "20", "--nice", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, LOOPBACK_ENV: "1", "PYTHONUNBUFFERED": "1"})
    try:
        lines = []
        for line in proc.stdout:  # until the URL (or the process ends, which fails below)
            lines.append(line.rstrip())
            if " open http" in line:
                break
        assert lines[0].startswith("vsgate console: starting the simulated cell (ur10, drives on virtual:"), lines
        assert "vsgate console: every request needs the token given with --token" in lines, lines
        url = re.search(r"open (http://127\.0\.0\.1:\d+/)\?token=s3cret$", lines[-1])
        assert url, lines
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(url.group(1) + "api/info", timeout=30)
        assert refused.value.code == 401

        def get(route: str) -> dict:
            ask = urllib.request.Request(url.group(1) + route, headers={"X-Console-Token": "s3cret"})
            return json.loads(urllib.request.urlopen(ask, timeout=30).read())

        assert get("api/info") == {"read_only": True, "token_required": True, "frame_period": 0.05}
        deadline = time.monotonic() + 60  # an "eventually" bound: the cell's alive token comes after its ready line
        while not get("api/robots")["robots"] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [r["robot"] for r in get("api/robots")["robots"]] == ["ur10"]
        assert get("api/recordings")["directory"] == str(tmp_path)
    finally:
        proc.send_signal(signal.SIGINT)  # the console closes the cell it started
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    assert "vsgate console: simulated cell stopped" in proc.stdout.read()


@pytest.mark.parametrize("args, message", [(["--frame-rate", "200"], "--frame-rate: 200.0 must be in [1, 100]"),
                                           (["--profile", "ur10"], "--profile 'ur10': expected ROBOT=PROFILE")])
def test_vsgate_console_refuses_bad_options_naming_them(capsys, args, message):
    assert cli.main(["console", *args]) == 2
    assert message in capsys.readouterr().err


def test_without_the_console_extra_vsgate_console_says_what_to_install():
    code = ("import sys; sys.modules['uvicorn'] = None\n"  # as if not installed
            "from vsgate.cli import main; sys.exit(main(['console', '--port', '0']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "vsgate console: error: the console needs uvicorn (not installed here): pip install -e '.[console]'" \
        in proc.stderr

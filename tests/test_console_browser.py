"""The operator console in a real browser: Playwright driving the system's Chromium (installed by
tools/install_browser.sh, which ./dev.sh test runs; no browser download) against a console over a real gateway
on simulated drives. A machine without Chromium fails these tests, naming what to install."""
from __future__ import annotations

import os
import secrets
import shutil
import time

import numpy as np
import pytest

from console_helpers import TargetSniffer, console_app, recorded_targets, served
from gateway_helpers import joint_request, off_line, wait_end, wait_progress, wait_state
from test_console import BAD_PROGRAM
from drivers.bus import RemoteBusServer
from vsgate.console.cell import SimCell
from vsgate.gateway.client import Client
from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
from vsgate.gateway.service import Gateway, GatewayOptions
from vsgate.profile import load_profile

from console_helpers import EXAMPLES

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
#: an "eventually" bound for every page action (ms): the shared host's load reached 30 on 2 cores, where the
#: page took more than Playwright's default 30 s to load; a bound, not a timing
PAGE_TIMEOUT_MS = 120_000


def chromium_path() -> str:
    for name in (os.environ.get("VSGATE_CHROMIUM", ""),) + CHROMIUM_NAMES:
        path = shutil.which(name) if name else None
        if path:
            return path
    pytest.fail("no Chromium on this machine: the console's browser tests need one. Install it with "
                "tools/install_browser.sh (apt-get install chromium; ./dev.sh test does it as root or with CI=true), "
                "or point VSGATE_CHROMIUM at a Chromium binary", pytrace=False)


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("the playwright package is missing: pip install -e .[test] (./dev.sh does)", pytrace=False)
    path = chromium_path()
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=path, headless=True, args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture(scope="module")
def profile():
    return load_profile("ur10")


@pytest.fixture(scope="module")
def bus_server():
    """A python-can-remote bus (loopback) for the cell, so this process can listen to its CAN bus."""
    with RemoteBusServer(channel=f"console-{secrets.token_hex(4)}") as server:
        yield server


@pytest.fixture(scope="module")
def cell(tmp_path_factory, bus_server):
    """(sim cell, client, recordings dir): ``vsgate serve --sim-drives`` (kinematic drives) in its own process, as
    ``./dev.sh console`` runs it, so the console's process never shares the servo loop's GIL; its drives and
    master on the python-can-remote bus of :func:`bus_server`; drives enabled."""
    rec = tmp_path_factory.mktemp("recordings")
    with SimCell("ur10", sim_model="kinematic", record_dir=str(rec), extra_args=("--no-cpu-split",),
                 can=bus_server.spec).start(300) as sim, \
            Client("ur10", connect=[sim.endpoint], timeout=60) as client:
        client.wait_alive(30)
        assert client.enable()["enabled"]
        yield sim, client, rec


@pytest.fixture(scope="module")
def url(cell):
    with console_app(cell[0].endpoint, record_dir=cell[2]) as (app, _bridge), served(app) as u:  # the cell's
        yield u


def ready(client) -> None:
    """Drives enabled, at rest (a stall of this shared host can fault the simulated cell between tests: the
    feedback timeout is 200 ms; enable resets that, as an operator would)."""
    state = client.next_state(5.0)
    if state["status"] != "enabled":
        assert client.enable()["enabled"], state


@pytest.fixture
def page(browser, url, cell):
    ready(cell[1])
    p = browser.new_page(viewport={"width": 1500, "height": 1800})
    p.set_default_timeout(PAGE_TIMEOUT_MS)
    p.goto(url)
    p.wait_for_function("window.vsgateConsole && window.vsgateConsole.states > 0")
    yield p
    p.close()


def console(page) -> dict:
    return page.evaluate("({frames: vsgateConsole.frames, states: vsgateConsole.states, points: vsgateConsole.plotPoints,"
                         " last: vsgateConsole.last})")


def shown_q(page) -> np.ndarray:
    return np.array([float(page.inner_text(f"#q-{j}")) for j in range(6)])


def test_the_page_loads_and_lists_the_simulated_robot(page):
    assert page.inner_text("#robot-select") == "ur10"
    assert "live: ur10" in page.inner_text("#conn")
    assert page.inner_text("#drive-nmt-0") == "operational" and page.inner_text("#drive-state-0") != ""


def test_the_plots_update_while_the_arm_moves_and_show_the_gateways_values(page, cell):
    _sim, client, _rec = cell
    ready(client)
    q0 = np.asarray(client.next_state(5.0)["q"])
    plan = client.plan(joint_request(q0, q0 + np.array([0.8, -0.3, 0.4, 0.6, -0.5, 0.8]), scale=0.15))
    before = console(page)
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        page.wait_for_function("vsgateConsole.last.status === 'moving' && vsgateConsole.last.execution"
                               " && vsgateConsole.last.execution.progress > 0.1")
        # the positions shown, read in the page in one go with the status beside them (polled there each animation
        # frame): reading them one by one from here took seconds on a loaded host, the arm at its end by then
        moving = np.array(page.wait_for_function(
            "document.getElementById('status').textContent === 'moving'"
            " && document.getElementById('progress-text').textContent.includes(' % of ')"
            " && [0, 1, 2, 3, 4, 5].map(j => Number(document.getElementById('q-' + j).textContent))").json_value())
        end = wait_end(events, accepted["execution_id"])
    assert end["event"] == "finished", (end.get("kind"), end.get("message"))
    state = wait_state(client, lambda s: s["execution"] is None and s["status"] == "enabled")
    page.wait_for_function("vsgateConsole.last && vsgateConsole.last.status === 'enabled'")
    time.sleep(0.3)
    after = console(page)
    assert after["frames"] > before["frames"] and after["points"] > 50  # the scrolling plots hold the history
    np.testing.assert_allclose(shown_q(page), client.next_state(5.0)["q"], atol=2e-5)  # 5 decimals on the page
    assert np.max(np.abs(shown_q(page) - moving)) > 0.05
    target = [float(page.inner_text(f"#target-{j}")) for j in range(6)]
    np.testing.assert_allclose(target, state["servo"]["target"], atol=2e-5)


def path_fraction(points: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """How far along the joint line q0 -> q1 each point is (0 at q0, 1 at q1)."""
    return (np.atleast_2d(points) - q0) @ (q1 - q0) / np.dot(q1 - q0, q1 - q0)


def test_the_stop_button_stops_the_arm_along_the_path(page, cell, profile, bus_server):
    """No timing assumed: the motion is long (about 5 s at 10 % of the limits) and the button is pressed
    as soon as the gateway's state shows the arm under way, so the click's latency (seconds on a loaded host)
    is covered by the motion left; what is asserted is read from the bus and the gateway's answer, not timed."""
    _sim, client, _rec = cell
    ready(client)
    q0 = np.asarray(client.next_state(5.0)["q"])
    q1 = q0 + np.array([-1.0, 0.4, -0.5, -0.6, 0.6, -0.8])
    plan = client.plan(joint_request(q0, q1, scale=0.1))  # 2.6 s at 0.2 (seen): about 5 s here
    assert plan["duration"] > 3.0, plan["duration"]  # the precondition: time enough for the click to land
    sniffer = TargetSniffer(bus_server.spec, [d.node_id for d in profile.drives])  # the bus, heard from here
    try:
        heard, end, under_way = _stop_pressed(page, client, plan, sniffer, profile)
    finally:
        sniffer.close()
    _check_stopped_along_the_path(page, heard, end, under_way, profile, q0, q1)
    client.stop("quick")  # leave the cell as the next test expects it: enabled, at rest
    assert client.enable()["enabled"]


def _stop_pressed(page, client, plan, sniffer, profile):
    """Execute ``plan``, press stop once it is under way; (RPDO1 targets heard from then on, the end event, the
    state that showed it under way)."""
    with client.subscribe("events") as events:
        since = sniffer.mark()
        accepted = client.execute(plan_id=plan["plan_id"])
        under_way = wait_progress(client, 0.05)
        page.click("#btn-stop")
        page.wait_for_function("vsgateConsole.answers.length && vsgateConsole.answers.at(-1).action === 'stop'",
                               timeout=PAGE_TIMEOUT_MS)
        end = wait_end(events, accepted["execution_id"])
        # every RPDO1 target on the CAN bus from the request on, heard by this process's own bus client (the
        # gateway keeps sending the held target after the stop: wait until the sniffer has a few of those)
        n = len(recorded_targets(end["recording"], profile))
        deadline = time.monotonic() + 60
        while min(len(c) for c in sniffer.columns(profile, since)) <= n + 3 and time.monotonic() < deadline:
            time.sleep(0.05)
    return sniffer.columns(profile, since), end, under_way


def _check_stopped_along_the_path(page, heard, end, under_way, profile, q0, q1):
    answer = page.evaluate("vsgateConsole.answers.at(-1)")
    assert answer["ok"] is True, answer
    reply = answer["reply"]
    assert reply["mode"] == "path" and reply["was_running"] is True, reply
    assert reply["resumable"] is True, reply  # the gateway's own word: at rest on the path, not at its end
    assert reply["s_request"] <= reply["s_stop"], reply
    assert end["event"] == "stopped" and end["mode"] == "path", end
    assert '"mode": "path"' in page.inner_text("#answer")
    # the CAN bus as this process heard it, from the execution's first target on; the gateway's own recording
    # of the frames it sent must be a stretch of it
    recorded = recorded_targets(end["recording"], profile)
    cols = []
    for j, col in enumerate(heard):  # joint by joint: the sniffer's mark may fall between one cycle's frames
        first = next((k for k in range(len(col) - len(recorded) + 1)
                      if np.array_equal(col[k:k + len(recorded)], recorded[:, j])), None)
        assert first is not None, (j, len(col), len(recorded))
        cols.append(col[first:])
    n = min(len(c) for c in cols)
    sent = np.stack([c[:n] for c in cols], axis=1)
    assert len(sent) > 50
    assert off_line(sent, q0, q1) < 1e-5  # every target stayed on the path
    done = path_fraction(sent, q0, q1)
    assert np.all(np.diff(done) >= -1e-4)  # forward along it only (to within the drives' count resolution)
    assert path_fraction(np.asarray(under_way["q"]), q0, q1)[0] - 1e-3 <= done[-1] < 0.999, done[-1]
    np.testing.assert_array_equal(sent[-3:], np.repeat(sent[-1:], 3, axis=0))  # came to rest
    steps = np.max(np.abs(np.diff(sent, axis=0)), axis=1)
    moving = np.flatnonzero(steps > 0)
    assert steps[moving[-1]] < 0.3 * steps.max()  # slowed down to rest, not cut off from speed


def test_the_override_slider_changes_the_override_in_the_gateways_state(page, cell):
    _sim, client, _rec = cell
    ready(client)
    q0 = np.asarray(client.next_state(5.0)["q"])
    # slow enough (about 3.5 s) that the slider's answer lands while the arm moves on a loaded host (at 0.4 it had
    # finished first)
    plan = client.plan(joint_request(q0, q0 + np.array([0.9, -0.3, 0.4, 0.6, -0.5, 0.8]), scale=0.15))
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        wait_progress(client, 0.1, timeout=60)
        page.locator("#override-slider").fill("40")
        state = wait_state(client, lambda s: s["override"] is not None and abs(s["override"] - 0.4) < 1e-9, timeout=60)
        assert state["execution"] is not None
        page.wait_for_function("document.getElementById('override-now').textContent === '40 %'")
        # the page's own answer may come after the live view showed the override in force
        page.wait_for_function("vsgateConsole.answers.length && vsgateConsole.answers.at(-1).action === 'override'")
        answer = page.evaluate("vsgateConsole.answers.at(-1)")
        assert answer["action"] == "override" and answer["ok"] is True, answer
        page.locator("#override-slider").fill("100")
        wait_state(client, lambda s: s["override"] == 1.0, timeout=60)
        end = wait_end(events, accepted["execution_id"], timeout=120)
    assert end["event"] == "finished", (end.get("kind"), end.get("message"))


def test_a_malformed_program_shows_the_validators_message_at_the_field(page):
    import json

    page.fill("#request-text", json.dumps(BAD_PROGRAM, indent=2))
    page.click("#btn-validate")
    field = page.locator('.field.has-error[data-field="path.moves[0].target"] .field-error')
    field.wait_for()
    assert "must have 3 numbers, got 2" in field.inner_text()
    assert page.locator(".field.has-error").count() == 1
    page.click("#btn-plan")  # the plan button refuses it with the same message, at the same field
    page.wait_for_function("vsgateConsole.planAnswers > 0")
    assert page.evaluate("vsgateConsole.lastPlanAnswer.errors[0].field") == "path.moves[0].target"
    assert page.locator('.field.has-error[data-field="path.moves[0].target"]').count() == 1


def test_a_program_from_examples_or_a_file_is_planned_with_its_moves_blends_and_figures(page, tmp_path):
    """The programs part as an operator uses it: pick an example of examples/, or upload a file; plan it at a
    plan-time override; the page shows per-move durations adding up to the plan's, the blends, ṡ(s) and the
    3-D figure."""
    import json

    example = json.loads((EXAMPLES.parent / "ur10-pick-place.json").read_text())
    page.wait_for_function("document.getElementById('example-select').options.length > 1")  # loaded on connect
    names = page.eval_on_selector_all("#example-select option", "os => os.map(o => o.value)")
    assert names[0] == "demo" and "ur10-pick-place.json" in names and "paper-line.json" not in names
    page.select_option("#example-select", "ur10-pick-place.json")
    page.click("#btn-load-example")
    page.wait_for_function("document.getElementById('request-text').value.includes('pick and place')")
    assert json.loads(page.input_value("#request-text")) == example
    upload = tmp_path / "uploaded.json"
    upload.write_text(json.dumps({**example, "label": "uploaded pick and place"}))
    page.set_input_files("#request-file", str(upload))
    page.wait_for_function("document.getElementById('request-text').value.includes('uploaded pick and place')")
    page.fill("#plan-override", "50")
    page.click("#btn-plan")
    page.wait_for_function("vsgateConsole.planAnswers > 0 && vsgateConsole.plan !== null")
    plan = page.evaluate("vsgateConsole.plan")
    assert plan["override"] == 0.5 and plan["label"] == "uploaded pick and place"
    rows = page.locator("#moves tbody tr")
    assert rows.count() == 6 and page.locator("#blends tbody tr").count() == 3
    durations = [float(rows.nth(i).locator("td").nth(2).inner_text()) for i in range(6)]
    assert abs(sum(durations) - plan["duration"]) < 6 * 1e-4 + 0.004  # shown at 4 decimals; one servo period
    assert page.locator("#sdot-plot canvas").count() >= 1  # uPlot drew ṡ(s)
    page.wait_for_function("document.getElementById('path-png').complete && "
                           "document.getElementById('path-png').naturalWidth > 300")
    assert page.locator("#btn-execute").is_enabled()


def test_recordings_are_listed_downloadable_and_dry_run_in_the_page(page, cell):
    _sim, client, rec = cell
    ready(client)
    q0 = np.asarray(client.next_state(5.0)["q"])
    end = client.execute_and_wait(request=joint_request(q0, q0 + 0.05, scale=0.5))
    assert end["event"] == "finished", (end.get("kind"), end.get("message"))
    name = os.path.basename(end["recording"])
    page.click("#btn-refresh-recordings")
    row = page.locator(f'#recordings-table tbody tr[data-name="{name[:-len(".log")]}"]')
    row.wait_for()
    cells = row.locator("td")
    assert cells.nth(0).inner_text() == "gateway" and cells.nth(4).inner_text() == "finished"
    assert float(cells.nth(3).inner_text()) > 0 and float(cells.nth(5).inner_text()) >= 0
    href = row.locator("a", has_text="log").get_attribute("href")
    log = page.evaluate("href => fetch(href).then(r => r.text())", href)
    assert log == open(end["recording"]).read()
    row.locator("button.dry-run").click()
    page.wait_for_function("vsgateConsole.lastDryRun && !document.getElementById('dry-run-report')"
                           ".textContent.startsWith('checking')")
    assert page.evaluate("vsgateConsole.lastDryRun.ok") is True
    report = page.inner_text("#dry-run-report")
    assert "replayable: every check passed (dry run, nothing sent on the bus)" in report and "bus load:" in report


def test_without_chromium_the_browser_tests_fail_saying_what_to_install(monkeypatch):
    monkeypatch.setenv("PATH", "")
    monkeypatch.delenv("VSGATE_CHROMIUM", raising=False)
    with pytest.raises(pytest.fail.Exception, match="no Chromium on this machine.*tools/install_browser.sh"):
        chromium_path()


def test_read_only_offers_no_control_and_a_viewers_execute_is_refused_by_the_gateway(browser, profile):
    port = free_port()
    settings = ZenohSettings(config_file=str(EXAMPLES / "gateway-acl.json5"), listen=(loopback_endpoint(port),),
                             loopback_only=True)
    with Gateway(build_config(settings), profile, None, GatewayOptions(robot="ur10", plan_processes=0)):
        with console_app(loopback_endpoint(port), account="viewer", robot=None, read_only=True) as (app, bridge), \
                served(app) as u:
            p = browser.new_page()
            p.set_default_timeout(PAGE_TIMEOUT_MS)
            p.goto(u)
            p.wait_for_function("vsgateConsole.info && vsgateConsole.info.read_only === true")
            p.wait_for_function("document.getElementById('robot-select').options.length > 0")
            for control in ("#controls", "#btn-enable", "#btn-stop", "#btn-quick-stop", "#btn-resume",
                            "#override-slider", "#btn-execute"):
                assert p.locator(control).count() == 0, control
            assert p.inner_text("#mode") == "read-only"
            # an edited page asks anyway: the console refuses, and the gateway refuses the viewer itself
            asked = p.evaluate("fetch('/api/robots/ur10/execute', {method: 'POST', body: '{\"plan_id\": "
                               "\"plan-000000000000\"}'}).then(r => r.json())")
            assert asked["error"]["code"] == "read_only"
            p.close()
            direct = bridge.answer("ur10", "execute", {"plan_id": "plan-000000000000"})
            assert direct["ok"] is False and direct["error"]["code"] == "unavailable"

"""The command line a newcomer meets first (issue #21 item 6): what is imported at startup, --version,
a closed output pipe, the client's exit codes, the state wait, the plan summary, result warnings, replay's
verify tolerance, the demo's recordings, unknown profile keys, a profile given by path, the ACL example.

No test here measures time: startup is checked by what is imported (tools/bench_cli_startup.py prints the
times), the state wait by what the error says.
"""
from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
from argparse import Namespace
from importlib.metadata import version
from pathlib import Path

import pytest
import zenoh

from vsgate.gateway.client import GATEWAY_EXIT_CODES, Client, GatewayError, GatewayUnavailable
from vsgate.gateway.config import LOOPBACK_ENV, ZenohSettings, build_config, free_port, loopback_endpoint
from vsgate.gateway.protocol import Keys
from vsgate.gateway.service import Gateway, GatewayOptions
from vsgate.profile import load_profile

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples" / "zenoh"
ENV = {**os.environ, LOOPBACK_ENV: "1", "PYTHONUNBUFFERED": "1"}
HEAVY = "{'numpy', 'pinocchio', 'pin', 'can', 'canopen', 'scipy', 'matplotlib', 'yaml', 'tqdm'}"


def python(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=ENV,
                          cwd=ROOT)


def vsgate(*args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vsgate.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV, **kw)


def imported_after(code: str) -> dict:
    """Run ``code`` in a fresh interpreter; the heavy top-level packages and vsgate.commands modules it imported."""
    probe = (f"import sys\n{code}\n"
             "import json\n"
             f"print(json.dumps({{'heavy': sorted({{m.split('.')[0] for m in sys.modules}} & {HEAVY}), "
             "'commands': sorted(m for m in sys.modules if m.startswith('vsgate.commands.'))}))")
    proc = python(probe)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def gateway():
    """A drive-less gateway (plans in a planner process; execute/stop answered ``refused``) on a free port.
    One for the module: its tests only query it (nothing they do changes what the next one sees), and each
    start and close of its planner process cost seconds."""
    profile = load_profile("ur10")
    port = free_port()
    gw = Gateway(build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True)), profile, None,
                 GatewayOptions(robot="ur10", plan_processes=1))
    gw.start()
    try:
        yield gw, port
    finally:
        gw.close()


# ---------------------------------------------------------------- startup: only what the command needs

def test_help_and_client_parsing_import_no_subcommand_module_but_their_own():
    top = imported_after("from vsgate.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass")
    assert top == {"heavy": [], "commands": []}
    client = imported_after("from vsgate.cli import build_parser\n"
                            "args = build_parser(['client', 'state']).parse_args(['client', '--timeout', '1', 'state'])\n"
                            "assert args.action == 'state'")
    assert client["heavy"] == [] and "vsgate.commands.client" in client["commands"]
    assert not {"vsgate.commands.plan", "vsgate.commands.demo", "vsgate.commands.replay"} & set(client["commands"])
    # `vsgate plan --help` imports the plan command and nothing of the others
    plan = imported_after("from vsgate.cli import main\ntry:\n    main(['plan', '--help'])\nexcept SystemExit:\n    pass")
    assert plan["commands"] == ["vsgate.commands.plan"]


def test_help_lists_every_subcommand_with_its_help_string():
    from vsgate.cli import COMMANDS

    out = vsgate("--help").stdout
    for name, (_, help_text) in COMMANDS.items():
        assert re.search(rf"^\s+{re.escape(name)}\b", out, re.M), name
        assert " ".join(help_text.split()[:4]) in " ".join(out.split()), name


def test_a_client_run_against_no_gateway_imports_no_numpy_planner_or_can():
    port = free_port()
    result = imported_after("from vsgate.cli import main\n"
                            f"code = main(['client', '--connect', 'tcp/127.0.0.1:{port}', '--timeout', '0.5', 'state'])\n"
                            "assert code == 9, code")
    assert result["heavy"] == []


def test_vsgate_package_api_still_resolves_lazily():
    result = imported_after("import vsgate\nassert vsgate.__version__")
    assert result["heavy"] == []
    import vsgate

    assert callable(vsgate.plan) and callable(vsgate.load_profile) and vsgate.Profile.__name__ == "Profile"
    assert vsgate.Plan.__name__ == "Plan"


def test_version_prints_the_installed_version():
    result = vsgate("--version")
    assert result.returncode == 0
    assert result.stdout.strip() == f"vsgate {version('vsgate')}"


# ---------------------------------------------------------------- a closed output pipe

def run_into_closed_pipe(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    """``vsgate ARGS`` with stdout a pipe whose reader is already gone (as after ``| head -1``)."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run([sys.executable, "-m", "vsgate.cli", *args], stdout=w, stderr=subprocess.PIPE,
                              text=True, timeout=timeout, env=ENV)
    finally:
        os.close(w)


def test_schema_into_a_closed_pipe_ends_quietly_with_141():
    result = run_into_closed_pipe(["schema"])
    assert result.returncode == 141, result.stderr
    assert "Traceback" not in result.stderr and "BrokenPipe" not in result.stderr and "Exception" not in result.stderr


def test_schema_piped_into_head_gives_its_first_line_without_a_traceback():
    proc = subprocess.run(f"{sys.executable} -m vsgate.cli schema | head -1", shell=True, capture_output=True,
                          text=True, timeout=120, env=ENV)
    assert proc.stdout.strip() == "{"
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_state_follow_into_a_closed_pipe_ends_quietly(gateway):
    _, port = gateway
    result = run_into_closed_pipe(["client", "--connect", loopback_endpoint(port), "state", "--follow"])
    assert result.returncode == 141, result.stderr
    assert "Traceback" not in result.stderr and "BrokenPipe" not in result.stderr


# ---------------------------------------------------------------- client: exit codes, state wait, plan summary

def test_client_exit_codes_follow_the_gateways_error_code(gateway):
    _, port = gateway
    conn = ["--connect", loopback_endpoint(port)]
    unknown = vsgate("client", *conn, "execute", "--plan-id", "plan-000000000000")
    assert unknown.returncode == GATEWAY_EXIT_CODES["unknown_plan"] == 11, unknown.stderr
    refused = vsgate("client", *conn, "stop")  # a drive-less gateway: refused
    assert refused.returncode == GATEWAY_EXIT_CODES["refused"] == 7, refused.stderr
    assert "no drives attached" in refused.stderr and "Traceback" not in refused.stderr
    assert len(set(GATEWAY_EXIT_CODES.values()) - {2}) == len(GATEWAY_EXIT_CODES) - 2  # only the two request codes share


def test_client_help_documents_every_exit_code():
    out = vsgate("client", "--help").stdout
    assert "exit codes:" in out
    for code, value in GATEWAY_EXIT_CODES.items():
        assert re.search(rf"\b{value}\b[^\n]*\({code}", out) or f"({code})" in out or f", {code})" in out, code
    for value in (0, 1, 6, 7, 8, 9, 10, 130, 141):
        assert re.search(rf"^\s+{value}\s", out, re.M) or re.search(rf"\s{value}\s+\S", out), value


def test_state_waits_as_long_as_timeout_says(gateway):
    _, port = gateway
    result = vsgate("client", "--name", "nobody", "--connect", loopback_endpoint(port), "--timeout", "1.5", "state")
    assert result.returncode == 9, result.stderr
    assert "no state message on vsgate/nobody/state within 1.5 s" in result.stderr


def test_client_plan_prints_a_summary_and_json_on_request(gateway, tmp_path):
    _, port = gateway
    conn = ["--connect", loopback_endpoint(port)]
    program = ROOT / "examples" / "ur10-pick-place.json"
    text = vsgate("client", *conn, "plan", str(program))
    assert text.returncode == 0, text.stderr
    assert re.search(r"^plan plan-\w+: [0-9.]+ s \(\d+ samples at 4 ms", text.stdout, re.M)
    assert len(re.findall(r"^\s+move \d+ \w+\s+[0-9.]+ s", text.stdout, re.M)) == 6
    assert text.stdout.count("blend after move") == 3 and "{" not in text.stdout
    raw = vsgate("client", *conn, "plan", str(program), "--json")
    assert raw.returncode == 0 and json.loads(raw.stdout)["report"]["program"]["moves"]


def test_plan_command_prints_a_table_and_json_on_request():
    program = str(ROOT / "examples" / "ur10-pick-place.json")
    text = vsgate("plan", program)
    assert text.returncode == 0, text.stderr
    assert len(re.findall(r"^\s+move \d+ \w+\s+[0-9.]+ s", text.stdout, re.M)) == 6 and "{" not in text.stdout
    assert json.loads(vsgate("plan", program, "--json").stdout)["program"]["blends"]


# ---------------------------------------------------------------- warnings in the execution result

def end_event(**stats) -> dict:
    base = {"cycles": 1000, "overruns": 0, "peak_following_error": [0.004] * 6,
            "final_following_error": [1e-5] * 6, "peak_drive_following_error": [3e-4] * 6}
    return {"event": "finished", "execution_id": "exec-1", "duration": 4.0, "statistics": {**base, **stats},
            "windows": {"position": 0.001, "following_error": 0.1}}


def test_result_warns_about_overruns_and_following_error_only_beyond_the_windows():
    from vsgate.commands.output.progress import format_result

    assert "WARNING" not in format_result(end_event())
    assert "WARNING" not in format_result(end_event(overruns=5))  # 0.5 %: not more than
    text = format_result(end_event(overruns=6))
    assert "WARNING: 6 overruns in 1000 cycles (0.6%" in text
    text = format_result(end_event(final_following_error=[1e-5, 2.5e-3, 0, 0, 0, 0]))
    assert "WARNING: final following error beyond the position window 1.000e-03 rad: joint 2 2.500e-03 rad" in text
    text = format_result(end_event(peak_drive_following_error=[3e-4, 3e-4, 0.7, 3e-4, None, 3e-4]))
    assert "(0x60F4) beyond the position window" in text and "joint 3 7.000e-01 rad" in text
    text = format_result(end_event(peak_following_error=[0.004, 0.06, 0.004, 0.004, 0.004, 0.004]))
    assert "WARNING: peak target-to-feedback error above 50% of the following-error window" in text
    assert "joint 2 6.000e-02 rad" in text
    tight = {**end_event(), "windows": {"position": 1e-6, "following_error": 0.1}}
    assert "final following error beyond the position window 1.000e-06 rad" in format_result(tight)


# ---------------------------------------------------------------- replay --verify tolerance

def replay_with_verify(tmp_path, *extra: str) -> tuple[int, str, str]:
    import numpy as np

    from drivers.sim.clock import Lockstep
    from sim_helpers import quintic
    from vsgate.commands.replay import main
    from vsgate.recording.reader import write_plan_npz

    ur10 = load_profile("ur10")
    q = quintic(ur10.home, np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.5]), ur10.servo_period)
    npz = write_plan_npz(tmp_path / "move.npz", q, ur10.servo_period)
    out, err = io.StringIO(), io.StringIO()
    code = main([str(npz), "--profile", "ur10", "--can", f"virtual:edges-{tmp_path.name}", "--sim-drives",
                 "--no-record", "--verify", *extra], timebase=Lockstep(), out=out, err=err)
    return code, out.getvalue(), err.getvalue()


def test_replay_verify_fails_beyond_its_tolerance(tmp_path):
    code, out, err = replay_with_verify(tmp_path)  # default: the following-error window, 0.1 rad
    assert code == 0, err
    assert "verify: every peak deviation within 1.000e-01 rad" in out
    code, out, err = replay_with_verify(tmp_path, "--verify-tolerance", "1e-4")  # the drives lag by ~1e-2 rad
    assert code == 16, err
    assert "verify: peak deviation beyond the tolerance 1.000e-04 rad (--verify-tolerance): feedback vs setpoints:" in err


# ---------------------------------------------------------------- the demo's recordings

def test_gateway_retention_leaves_the_demos_recordings_alone(tmp_path, monkeypatch):
    from vsgate.commands.demo import demo_recordings
    from vsgate.recording.writer import RecordingStore

    monkeypatch.setenv("VSGATE_RECORDINGS", str(tmp_path / "recordings"))
    profile = load_profile("ur10")
    clock = iter(range(1_000_000, 1_000_100))
    demo = demo_recordings(Namespace(no_record=False, record_dir=None))
    demo.wall_clock = lambda: float(next(clock))
    assert demo.directory == tmp_path / "recordings" / "demo"
    demo.new(profile, n_samples=1, settle_cycles=0, label="demo").finish({"outcome": "finished"})
    gateway = RecordingStore(None, keep=2, wall_clock=lambda: float(next(clock)))  # what `vsgate serve` makes
    for _ in range(4):
        gateway.new(profile, n_samples=1, settle_cycles=0).finish({"outcome": "finished"})
    assert len(gateway.recordings()) == 2  # the gateway's retention ran ...
    assert len(demo.recordings()) == 1  # ... and the demo's recording is still there
    assert demo_recordings(Namespace(no_record=True, record_dir=None)) is None


# ---------------------------------------------------------------- profiles

def profile_copy(tmp_path: Path, name: str, edit=lambda text: text) -> Path:
    text = (ROOT / "profiles" / "ur10.yaml").read_text()
    text = re.sub(r"^name: .*$", f"name: {name}", text, count=1, flags=re.M)
    text = re.sub(r"^urdf: (.*)$", lambda m: f"urdf: {ROOT / 'profiles' / m.group(1).strip()}", text, count=1,
                  flags=re.M)
    path = tmp_path / "some" / "dir" / f"{name}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(edit(text))
    return path


@pytest.mark.parametrize("key, value", [("jerk_limit", "100"), ("coulomb_fricton", "3.0")])
def test_an_unknown_key_in_a_joint_is_refused_naming_it_and_the_known_ones(tmp_path, monkeypatch, key, value):
    from vsgate.errors import ProfileError
    from vsgate.profile_files import ENV as PROFILE_FILES

    monkeypatch.setenv(PROFILE_FILES, "")
    path = profile_copy(tmp_path, "typo-arm", lambda t: t.replace("    velocity:", f"    {key}: {value}\n    velocity:", 1))
    assert f"{key}: {value}" in path.read_text()
    with pytest.raises(ProfileError) as info:
        load_profile(path)
    msg = str(info.value)
    assert re.search(rf"joints\[0\]\.{key}: unknown key \(known: .*coulomb_friction.*jerk.*velocity", msg), msg
    for shipped in (ROOT / "profiles").glob("*.yaml"):
        load_profile(shipped.stem)


def test_a_profile_given_by_path_is_planned_by_the_gateways_planner_processes(tmp_path, monkeypatch):
    from vsgate.commands.demo import demo_requests
    from vsgate.profile_files import ENV as PROFILE_FILES

    monkeypatch.setenv(PROFILE_FILES, "")  # restored afterwards: the name stays this test's
    profile = load_profile(profile_copy(tmp_path, "ur5e"))
    assert profile.name == "ur5e"
    port = free_port()
    gw = Gateway(build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True)), profile, None,
                 GatewayOptions(robot="ur5e", plan_processes=1))
    gw.start()
    try:
        with Client("ur5e", connect=[loopback_endpoint(port)], timeout=120) as client:
            home = list(profile.home)
            reply = client.plan({"path": {"kind": "joint", "waypoints": [home, [home[0] + 0.4] + home[1:]]},
                                 "grid": 100})
            assert reply["report"]["profile"] == "ur5e" and reply["duration"] > 0
            (_label, program), = demo_requests(profile, 100)  # what `vsgate demo --profile some/dir/ur5e.yaml` plans
            assert program["profile"] == "ur5e"
            planned = client.plan(program)
            assert planned["report"]["profile"] == "ur5e" and len(planned["report"]["program"]["moves"]) >= 3
    finally:
        gw.close()


# ---------------------------------------------------------------- the ACL example

def operator_rules() -> set[str]:
    config = zenoh.Config.from_file(str(EXAMPLES / "gateway-acl.json5"))
    acl = json.loads(config.get_json("access_control"))
    rules = {r["id"]: r for r in acl["rules"]}
    (policy,) = [p for p in acl["policies"] if "operators" in p["subjects"]]
    return {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]}


def test_the_acl_example_lets_the_operator_use_every_queryable():
    keys = Keys("ROBOT")
    allowed = {k.replace("*", "ROBOT") for k in operator_rules()}
    for action in ("plan", "execute", "stop", "resume", "override", "enable"):
        assert getattr(keys, action) in allowed, action
    listed = (EXAMPLES / "README.md").read_text()
    for action in ("plan", "execute", "stop", "resume", "override", "enable", "state", "events", "alive"):
        assert f"`vsgate/ROBOT/{action}`" in listed, action


def test_behind_the_acl_the_operators_resume_and_override_reach_the_gateway():
    profile = load_profile("ur10")
    port = free_port()
    settings = ZenohSettings(config_file=str(EXAMPLES / "gateway-acl.json5"), listen=(loopback_endpoint(port),),
                             loopback_only=True)
    gw = Gateway(build_config(settings), profile, None, GatewayOptions(robot="ur10", plan_processes=0))
    gw.start()
    client_settings = ZenohSettings(config_file=str(EXAMPLES / "client-operator.json5"),
                                    connect=(loopback_endpoint(port),), loopback_only=True)
    try:
        with Client("ur10", config=build_config(client_settings), timeout=10) as operator:
            operator.wait_alive()
            for call in (operator.resume, lambda: operator.override(0.5), operator.enable):
                with pytest.raises(GatewayError) as info:  # answered by the gateway (no drives), not unreachable
                    call()
                assert not isinstance(info.value, GatewayUnavailable)
                assert info.value.code == "refused", info.value.body
        assert gw.counters["queries"] == 3
    finally:
        gw.close()


# ---------------------------------------------------------------- README

def test_readme_cites_the_paper_instead_of_a_path_a_clone_lacks():
    readme = (ROOT / "README.md").read_text()
    assert "../shared" not in readme and "shared/seed" not in readme
    assert "Velocity Sinking" in readme or "velocity sinking" in readme.lower()

"""`vsgate demo`'s robot programs (issue 10, item 6): they plan, the printed per-move durations add up to
the program's duration, the figures' data split the tool path into move and blend pieces (blends within
their radius of the corner), the PNGs are written; and the demo end to end (a real gateway, Zenoh on
loopback, the kinematic simulated drives) on both profiles."""
from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import vsgate
from vsgate.commands import demo
from vsgate.commands.output.program_figures import blend_excursion, figure_data, stem_of, write_figures
from vsgate.gateway.config import LOOPBACK_ENV
from vsgate.profile import load_profile

ROOT = Path(__file__).resolve().parent.parent
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MOVE_LINE = re.compile(r"^\s+move (\d+) (\w+)\s+([0-9.]+) s\s", re.M)


@pytest.fixture(scope="module", params=["paper-arm", "ur10"])
def planned(request):
    """(profile, label, request, plan, gateway-like reply with samples) of the demo's program."""
    profile = load_profile(request.param)
    (label, req), = demo.demo_requests(profile, 300)
    plan = vsgate.plan(req)
    smp = plan.sample()
    reply = {"plan_id": "local", "duration": plan.duration, "summary": plan.summary(), "report": plan.report,
             "samples": smp.to_dict()}
    return profile, label, req, plan, reply


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


def test_the_ur10_program_is_the_pick_and_place_example():
    example = json.loads((ROOT / "examples" / "ur10-pick-place.json").read_text())
    assert demo.PICK_AND_PLACE == example["path"]


def test_programs_plan_with_blends_and_the_durations_add_up(planned):
    profile, _, req, plan, _ = planned
    program = plan.report["program"]
    assert len(program["moves"]) == len(req["path"]["moves"]) and program["blends"]
    assert {b["after_move"] for b in program["blends"]} == \
        {k for k, m in enumerate(req["path"]["moves"]) if m.get("blend")}
    total = sum(m["duration"] for m in program["moves"])
    assert total == pytest.approx(plan.duration, abs=profile.servo_period)
    lines = demo.program_lines(program)
    printed = [float(d) for _, _, d in MOVE_LINE.findall("\n".join(lines))]
    assert len(printed) == len(program["moves"])
    assert sum(printed) == pytest.approx(plan.duration, abs=profile.servo_period)
    assert sum(1 for line in lines if "blend after move" in line) == len(program["blends"])


def test_figure_data_splits_the_tool_path_into_moves_and_blends(planned):
    profile, label, req, plan, reply = planned
    data = figure_data(reply, req, profile, label)
    kinds = [p.span.kind for p in data.pieces]
    assert kinds.count("blend") == len(plan.report["program"]["blends"])
    assert kinds.count("move") == len(req["path"]["moves"])
    for a, b in zip(data.pieces, data.pieces[1:]):  # the pieces join up, in order
        assert b.span.t_start == pytest.approx(a.span.t_end, abs=1e-9)
        assert np.linalg.norm(b.points[0] - a.points[-1]) < 1e-6
    corners = {c.move: c for c in data.corners}
    for piece in data.pieces:
        if piece.span.kind == "blend":
            c = corners[piece.span.move]
            dist = np.linalg.norm(piece.points - c.point, axis=1)
            assert np.all(dist[1:-1] < c.blend)  # the servo samples inside the blend: within its radius
            assert dist[[0, -1]] == pytest.approx(c.blend, rel=3e-3)  # it starts and ends at the radius
            assert len(piece.points) > 4
    assert max(blend_excursion(data)) < 1.003
    for c in data.corners:  # exact stops: the path passes through the programmed corner
        if c.blend == 0 and c.move < len(data.corners) - 1:
            assert np.min(np.linalg.norm(data.points - c.point, axis=1)) < 2e-4
    assert np.linalg.norm(data.points[-1] - data.corners[-1].point) < 1e-6


def test_rebuilt_path_coordinate_matches_the_planner(planned):
    """s and ṡ from the reply's samples: exact on the moves, the blend's average on blends."""
    profile, label, req, plan, reply = planned
    data = figure_data(reply, req, profile, label)
    smp = plan.sample()
    assert np.all(np.diff(data.s) >= -1e-9)
    top = float(smp.sd.max())
    for span in data.spans:
        sel = (data.t >= span.t_start) & (data.t <= span.t_end)
        err_s, err_sd = np.abs(data.s[sel] - smp.s[sel]).max(), np.abs(data.sd[sel] - smp.sd[sel]).max()
        if span.kind == "move":
            assert err_s < 2e-4 and err_sd < 1e-3 * top, span
        else:
            assert err_s < 5e-3 and err_sd < 0.15 * top, span


def test_figures_are_png_files(planned, tmp_path):
    profile, label, req, _, reply = planned
    data = figure_data(reply, req, profile, label)
    paths = write_figures(data, tmp_path / "figs", stem_of(label))
    assert [p.name for p in paths] == [f"{stem_of(label)}-path.png", f"{stem_of(label)}-sdot.png"]
    for p in paths:
        width, height = png_size(p)
        assert width >= 400 and height >= 300
        assert p.stat().st_size > 20_000  # drawn, not blank


@pytest.mark.parametrize("profile", ["paper-arm", "some/dir/ur5e.yaml"])
def test_demo_end_to_end(profile, tmp_path):
    """The demo as a process: gateway, kinematic sim drives, Zenoh client on loopback; it prints per-move
    durations adding up to the program's duration and the figure paths, and the execution finishes. The UR10
    case is a copy of its profile named ur5e, given by a path (issue 21: ``--profile some/dir/ur5e.yaml`` once
    failed with "unknown profile 'ur5e'")."""
    if profile.endswith(".yaml"):
        from test_cli_edges import profile_copy

        profile = str(profile_copy(tmp_path, "ur5e"))
    figures = tmp_path / "figures"
    env = {**os.environ, LOOPBACK_ENV: "1", "PYTHONUNBUFFERED": "1"}
    result = subprocess.run([sys.executable, "-m", "vsgate.cli", "demo", "--profile", profile, "--grid", "200",
                             "--sim-model", "kinematic", "--no-record", "--figures", str(figures)],
                            capture_output=True, text=True, timeout=180, env=env, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    out = result.stdout
    head = re.search(r"^plan \S+: ([0-9.]+) s \((\d+) samples at ([0-9.]+) ms", out, re.M)  # the summary as text
    duration, servo_period = float(head.group(1)), float(head.group(3)) * 1e-3
    durations = [float(d) for _, _, d in MOVE_LINE.findall(out)]
    assert len(durations) >= 3
    assert sum(durations) == pytest.approx(duration, abs=servo_period)
    assert "blend after move" in out
    assert out.count(": finished") == 1
    paths = [Path(p) for p in re.findall(r"^figure: (.+)$", out, re.M)]
    assert len(paths) == 2 and all(p.parent == figures.resolve() for p in paths)
    for p in paths:
        png_size(p)
        assert p.stat().st_size > 20_000

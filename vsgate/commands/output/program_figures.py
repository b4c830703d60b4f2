"""Figures of a planned robot program: its tool path in 3-D (blends marked) and ṡ(s) (moves marked).

The input is what a gateway's plan reply carries (``Client.plan(request, return_samples=True)``): the
servo samples (``t`` s, ``q`` rad, ``qd`` rad/s) and the report's ``program`` entry (per move and per
blend: path coordinate s and time t at start and end), plus the program request itself (for the corners)
and the profile (its Pinocchio model, for forward kinematics of the tool frame). Positions are the tool
point in the robot's base frame (m).

The path coordinate s of a program is m of tool arc length on Cartesian moves and rad of joint-space
chord on joint moves (``vsgate.planner.programs.program``). The plan reply's samples carry no s, so it is
rebuilt per span (a move's stretch between its blends, or a blend): the span's progress measure, the
tool point's arc length (Cartesian spans) or the joint vector's arc length (joint spans), integrated
from the servo samples' q̇ and scaled so that the span runs exactly from the report's s at its start to
its s at its end. On lines, arcs and straight joint moves that measure is s itself (the scale is 1); on
blends (a quintic in their own parameter) and joint splines it is s to within the span's average. Samples
that do carry ``s`` and ``sd`` are used as they are.

Plotting uses matplotlib's Agg canvas (no display, no global pyplot state).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: colours of the two kinds of span (moves, blends) and of exact-stop corners
MOVE_COLOUR, BLEND_COLOUR, STOP_COLOUR = "tab:blue", "tab:orange", "black"
#: boundary tolerance when assigning servo samples to spans (s)
T_EPS = 1e-9


@dataclass(frozen=True)
class Span:
    """One stretch of a program: ``kind`` "move" (a move between its blends) or "blend" (the blend that
    rounds the end of move ``move``). s_start/s_end: path coordinate (m if ``cartesian`` else rad);
    t_start/t_end: s on the plan's time axis."""

    kind: str
    move: int
    cartesian: bool
    s_start: float
    s_end: float
    t_start: float
    t_end: float


@dataclass(frozen=True)
class Corner:
    """Where move ``move`` ends as programmed (tool point, m, base frame); ``blend`` its radius (m for a
    Cartesian corner, rad for a joint one; 0 for an exact stop or the program's end)."""

    move: int
    point: np.ndarray
    blend: float


@dataclass
class PathPiece:
    """The tool path (m, base frame) over one span: (M, 3) points from its start to its end."""

    span: Span
    points: np.ndarray


@dataclass
class ProgramFigureData:
    """Everything both figures draw: servo samples' t (s), s (m or rad), ṡ (m/s or rad/s) and tool points
    (N, 3; m, base frame); the spans, the path split into pieces, the corners and the plan's duration (s)."""

    label: str
    t: np.ndarray
    s: np.ndarray
    sd: np.ndarray
    points: np.ndarray
    spans: list[Span]
    pieces: list[PathPiece]
    corners: list[Corner]
    duration: float
    moves: list[dict] = field(default_factory=list)


def program_spans(program: dict) -> list[Span]:
    """The spans of a plan report's ``program`` entry, in order: each move's stretch between the blends
    at its ends, and after it the blend that rounds its end (if any)."""
    blends = {b["after_move"]: b for b in program["blends"]}
    spans = []
    for m in program["moves"]:
        k, cart = m["move"], m["kind"] != "joint"
        before, after = blends.get(k - 1), blends.get(k)
        s0, t0 = (before["s_end"], before["t_end"]) if before else (m["s_start"], m["t_start"])
        s1, t1 = (after["s_start"], after["t_start"]) if after else (m["s_end"], m["t_end"])
        spans.append(Span("move", k, cart, float(s0), float(s1), float(t0), float(t1)))
        if after:
            spans.append(Span("blend", k, cart, float(after["s_start"]), float(after["s_end"]),
                              float(after["t_start"]), float(after["t_end"])))
    return spans


class ToolPoints:
    """Forward kinematics of a profile's tool frame: tool points (m) and speeds (m/s), base frame."""

    def __init__(self, profile):
        from vsgate.planner.geometry.ik import ToolKinematics

        self.kin = ToolKinematics(profile.model, profile.tool_frame)

    def points(self, q) -> np.ndarray:
        """(N, 3) tool points (m) at the rows of q (N, dof; rad)."""
        return np.array([self.kin.pose(row).translation for row in np.atleast_2d(np.asarray(q, float))])

    def speeds(self, q, qd) -> np.ndarray:
        """(N,) tool point speed ‖J_v(q) q̇‖ (m/s) at the rows of q (rad) and qd (rad/s)."""
        q, qd = np.atleast_2d(np.asarray(q, float)), np.atleast_2d(np.asarray(qd, float))
        return np.array([np.linalg.norm(self.kin.jacobian(a)[:3] @ b) for a, b in zip(q, qd)])


def path_coordinate(t, tool_speed, joint_speed, spans: list[Span]) -> tuple[np.ndarray, np.ndarray]:
    """(s, ṡ) at the sample times t (s): per span, the tool speed (m/s, Cartesian spans) or the joint
    speed ‖q̇‖ (rad/s, joint spans) integrated over time (trapezoids) and scaled to the span's s range."""
    t = np.asarray(t, float)
    s, sd = np.zeros(len(t)), np.zeros(len(t))
    for span in spans:
        v = np.asarray(tool_speed if span.cartesian else joint_speed, float)
        sel = (t >= span.t_start - T_EPS) & (t <= span.t_end + T_EPS)
        tt = np.concatenate([[span.t_start], t[sel], [span.t_end]])
        vv = np.interp(tt, t, v)
        length = np.concatenate([[0.0], np.cumsum(0.5 * (vv[1:] + vv[:-1]) * np.diff(tt))])
        scale = (span.s_end - span.s_start) / length[-1] if length[-1] > 0 else 0.0
        s[sel] = span.s_start + scale * length[1:-1]
        sd[sel] = scale * v[sel]
    return s, sd


def split_path(t, q, tool: ToolPoints, spans: list[Span]) -> list[PathPiece]:
    """The tool path per span: the tool points of the samples inside it and of q interpolated linearly
    in time at its two ends (t in s, q (N, dof) in rad)."""
    t, q = np.asarray(t, float), np.asarray(q, float)
    pieces = []
    for span in spans:
        inner = (t > span.t_start + T_EPS) & (t < span.t_end - T_EPS)
        ends = np.array([[np.interp(x, t, q[:, j]) for j in range(q.shape[1])] for x in (span.t_start, span.t_end)])
        qs = np.vstack([ends[:1], q[inner], ends[1:]])
        pieces.append(PathPiece(span, tool.points(qs)))
    return pieces


def move_corners(path: dict, tool: ToolPoints) -> list[Corner]:
    """Where each move of a program request's ``path`` ends as programmed (no blend), tool point in m,
    base frame: a linear move's target, an arc's end, the tool point at a joint move's last configuration."""
    from vsgate.planner.geometry.curves import arc_about, arc_through

    p = tool.points(path["start"])[0]
    corners = []
    for k, m in enumerate(path["moves"]):
        if m["kind"] == "joint":
            p = tool.points(m["waypoints"][-1] if "waypoints" in m else m["target"])[0]
        elif m["kind"] == "linear":
            p = np.asarray(m["target"], float)
        else:
            arc = arc_through(p, m["via"], m["end"]) if "via" in m else \
                arc_about(p, m["center"], m.get("normal", [0.0, 0.0, 1.0]), m["sweep"])
            p = arc.points([arc.length])[0][0]
        corners.append(Corner(k, np.array(p, float), float(m.get("blend", 0.0) or 0.0)))
    return corners


def figure_data(reply: dict, request: dict, profile, label: str = "") -> ProgramFigureData:
    """The figures' data from a gateway plan reply (with ``samples``) of the program ``request``."""
    samples, program = reply["samples"], reply["report"]["program"]
    tool = ToolPoints(profile)
    t, q, qd = (np.asarray(samples[k], float) for k in ("t", "q", "qd"))
    spans = program_spans(program)
    if "s" in samples and "sd" in samples:
        s, sd = np.asarray(samples["s"], float), np.asarray(samples["sd"], float)
    else:
        s, sd = path_coordinate(t, tool.speeds(q, qd), np.linalg.norm(qd, axis=1), spans)
    return ProgramFigureData(label=label, t=t, s=s, sd=sd, points=tool.points(q), spans=spans,
                             pieces=split_path(t, q, tool, spans), corners=move_corners(request["path"], tool),
                             duration=float(reply["duration"]), moves=list(program["moves"]))


def _canvas(figsize):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=110)
    FigureCanvasAgg(fig)
    return fig


def path_figure(data: ProgramFigureData, file: str | Path) -> Path:
    """Write the 3-D tool path (m, base frame) as a PNG: moves in blue, blends in orange, blended
    corners as orange crosses, exact stops and the end as black dots, the start as a green triangle."""
    fig = _canvas((7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    for kind, colour, width in (("move", MOVE_COLOUR, 1.6), ("blend", BLEND_COLOUR, 3.2)):
        first = True
        for piece in data.pieces:
            if piece.span.kind == kind:
                x, y, z = piece.points.T
                ax.plot(x, y, z, color=colour, linewidth=width, label=(f"{kind}s" if first else None))
                first = False
    labels: dict[tuple, list[str]] = {}
    for c in data.corners:
        blended = c.blend > 0
        ax.scatter(*c.point, color=BLEND_COLOUR if blended else STOP_COLOUR, marker="x" if blended else "o",
                   s=40, depthshade=False)
        labels.setdefault(tuple(np.round(c.point, 3)), []).append(str(c.move))
    for point, moves in labels.items():  # corners at the same place share one label
        ax.text(*point, " " + ",".join(moves), fontsize=8)
    ax.scatter(*data.points[0], color="tab:green", marker="^", s=50, depthshade=False, label="start")
    lo, hi = data.points.min(axis=0), data.points.max(axis=0)
    ax.set_box_aspect(np.maximum(hi - lo, 0.05 * max(float(np.max(hi - lo)), 1e-3)))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"{data.label}\ntool path, base frame; corners numbered by move (x: blended)", fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.savefig(file)
    return Path(file)


def speed_figure(data: ProgramFigureData, file: str | Path) -> Path:
    """Write ṡ(s) over the program as a PNG: blends shaded orange, move boundaries as dashed lines with
    the move numbers, exact stops as black dots (s in m on Cartesian moves, rad on joint moves)."""
    fig = _canvas((9.0, 4.2))
    ax = fig.add_subplot()
    rest = [m["s_start"] for m in data.moves[:1]] + [m["s_end"] for m in data.moves if m["end"] != "blend"]
    s_all = np.concatenate([data.s, rest])  # the plan is at rest (ṡ = 0) at its start, stops and end
    order = np.argsort(s_all, kind="stable")
    ax.plot(s_all[order], np.concatenate([data.sd, np.zeros(len(rest))])[order], color=MOVE_COLOUR,
            linewidth=1.4, label="ṡ (servo samples)")
    for i, span in enumerate(sp for sp in data.spans if sp.kind == "blend"):
        ax.axvspan(span.s_start, span.s_end, color=BLEND_COLOUR, alpha=0.3, label="blends" if i == 0 else None)
    top = float(np.max(data.sd)) if len(data.sd) else 1.0
    for m in data.moves:
        ax.axvline(m["s_start"], color="grey", linestyle="--", linewidth=0.8)
        ax.text(0.5 * (m["s_start"] + m["s_end"]), 1.04 * top, f"{m['move']} {m['kind']}\n{m['duration']:.3f} s",
                ha="center", va="bottom", fontsize=7)
        if m["end"] != "blend":
            ax.plot([m["s_end"]], [0.0], "o", color=STOP_COLOUR, markersize=4)
    if data.moves:
        ax.axvline(data.moves[-1]["s_end"], color="grey", linestyle="--", linewidth=0.8)
    ax.set_ylim(0.0, 1.3 * top if top > 0 else 1.0)
    ax.set_xlabel("s (m of tool arc on Cartesian moves, rad on joint moves)")
    ax.set_ylabel("ṡ (m/s or rad/s)")
    ax.set_title(f"{data.label}: ṡ(s), {data.duration:.3f} s", fontsize=9)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(file)
    return Path(file)


def write_figures(data: ProgramFigureData, directory: str | Path, stem: str) -> tuple[Path, Path]:
    """Both figures into ``directory`` (made if missing): ``STEM-path.png`` and ``STEM-sdot.png``."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    return path_figure(data, out / f"{stem}-path.png"), speed_figure(data, out / f"{stem}-sdot.png")


def blend_excursion(data: ProgramFigureData) -> list[float]:
    """Per Cartesian blend piece: the farthest tool point from its corner (m), over the corner's radius (m)."""
    corners = {c.move: c for c in data.corners}
    out = []
    for piece in data.pieces:
        if piece.span.kind == "blend" and piece.span.cartesian:
            c = corners[piece.span.move]
            out.append(float(np.max(np.linalg.norm(piece.points - c.point, axis=1)) / c.blend))
    return out


def stem_of(label: str) -> str:
    """A file-name stem from a label (letters, digits and '-')."""
    out = "".join(ch if ch.isalnum() else "-" for ch in label.lower())
    while "--" in out:
        out = out.replace("--", "-")
    return out.strip("-") or "program"


__all__ = ["Span", "Corner", "PathPiece", "ProgramFigureData", "ToolPoints", "program_spans", "path_coordinate",
           "split_path", "move_corners", "figure_data", "path_figure", "speed_figure", "write_figures",
           "blend_excursion", "stem_of"]

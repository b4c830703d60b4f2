"""A gateway plan reply as the console's page draws it: the demo's two figures, as data (and the 3-D one as a PNG).

From a plan reply with samples (``return_samples``) and its request: per-move durations and how each move
ends, the blends, ṡ(s) with the move boundaries and blends (s in m of tool arc on Cartesian moves, rad on
joint moves; rebuilt from the servo samples by :func:`vsgate.commands.output.program_figures.figure_data`, as the
demo does), and the tool path in 3-D (m, base frame), split into moves and blends, with the programmed corners.
A request that is not a program (one joint, line or circle path) is drawn as a single move without ṡ(s).
Point lists are thinned to at most :data:`MAX_POINTS` per series for the page.
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np


#: most points of one series sent to the page
MAX_POINTS = 1500


def _thin(a: np.ndarray, n: int = MAX_POINTS) -> np.ndarray:
    """Every k-th row of ``a`` (its last row kept), at most about ``n`` rows."""
    if len(a) <= n:
        return a
    idx = np.unique(np.concatenate([np.linspace(0, len(a) - 1, n).round().astype(int), [len(a) - 1]]))
    return a[idx]


def _rounded(a, digits: int = 5) -> list:
    return np.round(np.asarray(a, float), digits).tolist()


def plan_view(reply: dict, request: dict, profile, label: str = "") -> tuple[dict[str, Any], Any]:
    """(the page's view of the plan, the figure data or None) for a plan reply carrying ``samples``."""
    from vsgate.commands.output.program_figures import ToolPoints, figure_data  # matplotlib: not at start

    view: dict[str, Any] = {"plan_id": reply.get("plan_id"), "duration": reply.get("duration"),
                            "summary": {k: v for k, v in (reply.get("summary") or {}).items() if k != "samples"},
                            "override": request.get("override", 1.0), "label": label,
                            "moves": [], "blends": [], "sdot": None, "path": None}
    program = (reply.get("report") or {}).get("program")
    samples = reply.get("samples")
    if samples is None or profile is None:
        return view, None
    if program is None or (request.get("path") or {}).get("kind") != "program":
        points = ToolPoints(profile).points(np.asarray(samples["q"], float))
        view["path"] = {"pieces": [{"kind": "move", "move": 0, "points": _rounded(_thin(points))}],
                        "corners": [], "start": _rounded(points[0])}
        return view, None
    data = figure_data(reply, request, profile, label=label)
    view["moves"] = list(program["moves"])
    view["blends"] = list(program["blends"])
    rest = [m["s_start"] for m in data.moves[:1]] + [m["s_end"] for m in data.moves if m["end"] != "blend"]
    s_all = np.concatenate([data.s, rest])  # at rest (ṡ = 0) at the start, the exact stops and the end
    sd_all = np.concatenate([data.sd, np.zeros(len(rest))])
    order = np.argsort(s_all, kind="stable")
    curve = _thin(np.column_stack([s_all[order], sd_all[order]]))
    view["sdot"] = {"s": _rounded(curve[:, 0], 6), "sd": _rounded(curve[:, 1], 6),
                    "boundaries": [m["s_start"] for m in data.moves] + ([data.moves[-1]["s_end"]] if data.moves else []),
                    "blends": [[sp.s_start, sp.s_end] for sp in data.spans if sp.kind == "blend"]}
    view["path"] = {"pieces": [{"kind": p.span.kind, "move": p.span.move, "points": _rounded(_thin(p.points))}
                               for p in data.pieces],
                    "corners": [{"move": c.move, "point": _rounded(c.point), "blend": c.blend} for c in data.corners],
                    "start": _rounded(data.points[0])}
    return view, data


def path_png(data) -> bytes:
    """The demo's 3-D tool-path figure (:func:`vsgate.commands.output.program_figures.path_figure`) as PNG bytes."""
    from vsgate.commands.output.program_figures import path_figure

    with tempfile.TemporaryDirectory(prefix="vsgate-console-") as tmp:
        file = Path(tmp) / "path.png"
        path_figure(data, file)
        return file.read_bytes()

"""A plan's summary as text for people: ``vsgate plan``, ``vsgate client plan`` and ``vsgate demo`` print it
(``--json`` gives the raw JSON instead).

Works on the plan report (:attr:`vsgate.planner.planning.Plan.report`, also the gateway's plan reply's
``report``): no numpy, no planner import. Units: s, ms for compute time, m or rad for s (Cartesian or joint
moves).
"""
from __future__ import annotations

from typing import Any

#: how many peak-utilization entries to name (the most utilized limits)
TOP_LIMITS = 3


def _unit(kind: str) -> str:
    return "rad" if kind == "joint" else "m"


def peak_lines(report: dict[str, Any]) -> list[str]:
    """The peak utilization per limit kind: its largest value and the joint (1-based) where it is."""
    util = report.get("peak_utilization") or {}
    parts = []
    for limit, values in util.items():
        if isinstance(values, (list, tuple)) and values:
            j = max(range(len(values)), key=lambda i: values[i])
            parts.append(f"{limit} {float(values[j]):.4f} (joint {j + 1})")
    return [f"  peak utilization: {', '.join(parts)}"] if parts else []


def program_lines(program: dict[str, Any]) -> list[str]:
    """A program's moves as a table, one line each (kind, duration s, t and s range, how it ends), one line per
    blend (s and t where it starts and ends), the sum of the move durations."""
    lines = []
    moves, blends = program.get("moves") or [], program.get("blends") or []
    for m in moves:
        lines.append(f"  move {m['move']} {m['kind']:<9} {m['duration']:8.4f} s   t {m['t_start']:7.4f} .. "
                     f"{m['t_end']:7.4f} s   s {m['s_start']:7.4f} .. {m['s_end']:7.4f} {_unit(m['kind'])}   "
                     f"ends: {m['end']}")
    kinds = {m["move"]: m["kind"] for m in moves}
    for b in blends:
        unit = _unit(kinds.get(b["after_move"], "linear"))
        lines.append(f"  blend after move {b['after_move']} (r = {b['radius']:g} {unit}): t {b['t_start']:.4f} .. "
                     f"{b['t_end']:.4f} s, s {b['s_start']:.4f} .. {b['s_end']:.4f}")
    total = sum(m["duration"] for m in moves)
    lines.append(f"  sum of move durations: {total:.4f} s ({len(moves)} moves, {len(blends)} blends)")
    return lines


def report_lines(report: dict[str, Any], *, plan_id: str | None = None, duration: float | None = None) -> list[str]:
    """The summary of one plan: duration, samples, grid, compute time, peaks, and a program's move table."""
    duration = float(report["duration"] if duration is None else duration)
    head = f"plan {plan_id}: " if plan_id else "plan: "
    lines = [f"{head}{duration:.4f} s ({report['samples']} samples at {report['servo_period'] * 1e3:g} ms; "
             f"grid optimum {report['grid_duration']:.6f} s)"]
    lines.append(f"  profile {report['profile']}, {report['path_kind']} path, length {report['path_length']:.4g}, "
                 f"grid {report['grid']}" + (f", override {report['override']:g}" if report.get("override", 1) != 1
                                             else ""))
    ct = report.get("compute_time") or {}
    if ct:
        lines.append(f"  compute time {ct['total'] * 1e3:.2f} ms, sinking iterations {report.get('iterations')}, "
                     f"repair rounds {report.get('repair_rounds')}")
    lines += peak_lines(report)
    if report.get("third_order"):
        lines.append(f"  jerk-limited (third order, method {report['third_order'].get('method')})")
    if report.get("program"):
        lines += program_lines(report["program"])
    return lines


def reply_lines(reply: dict[str, Any]) -> list[str]:
    """The summary of a gateway plan reply ``{plan_id, duration, summary, report}``."""
    return report_lines(reply["report"], plan_id=reply.get("plan_id"), duration=reply.get("duration"))

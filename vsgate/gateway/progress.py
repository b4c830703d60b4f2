"""Text rendering for the client side: progress bar and execution result."""
from __future__ import annotations

import sys
from typing import Any, TextIO


class ProgressBar:
    """A one-line progress bar redrawn in place (``\\r``) on ``stream`` from gateway state messages."""

    def __init__(self, stream: TextIO = sys.stderr, width: int = 30):
        self.stream = stream
        self.width = width
        self.drawn = False

    def update(self, state: dict[str, Any]) -> None:
        execution = state.get("execution")
        if not execution:
            return
        fraction = min(1.0, max(0.0, float(execution.get("progress") or 0.0)))
        filled = int(round(fraction * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {fraction * 100:5.1f}%  {float(execution.get('elapsed', 0.0)):6.2f} / "
                          f"{float(execution.get('duration', 0.0)):.2f} s")
        self.stream.flush()
        self.drawn = True

    def finish(self) -> None:
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False


def format_result(event: dict[str, Any]) -> str:
    """One paragraph describing an execution's end event (``finished``/``stopped``/``fault``)."""
    kind = event.get("event")
    exec_id = event.get("execution_id", "?")
    lines = [f"execution {exec_id}: {kind}"]
    if kind == "fault":
        lines.append(f"  fault: node {event.get('node')} code {event.get('code')} {event.get('message', '')}".rstrip())
    stats = event.get("statistics") or {}
    for key, label, unit in (("duration", "duration", "s"), ("peak_following_error", "peak following error", "rad"),
                             ("cycles", "cycles", ""), ("overruns", "overruns", ""),
                             ("max_lateness", "max lateness", "s")):
        if key in stats and stats[key] is not None:
            value = stats[key]
            text = f"{value:.6g}" if isinstance(value, float) else str(value)
            lines.append(f"  {label}: {text} {unit}".rstrip())
    for key, value in stats.items():
        if key not in ("duration", "peak_following_error", "cycles", "overruns", "max_lateness") \
                and not isinstance(value, (list, dict)):
            lines.append(f"  {key.replace('_', ' ')}: {value}")
    return "\n".join(lines)

"""Text rendering for the client side: progress bar and execution result."""
from __future__ import annotations

import sys
from typing import Any, TextIO


class ProgressBar:
    """A one-line progress bar redrawn in place (``\\r``) on ``stream`` from gateway state messages."""

    def __init__(self, stream: TextIO = sys.stderr, width: int = 30, step: float = 0.02):
        self.stream = stream
        self.width = width
        self.step = step
        self.drawn = False
        self._last = 0.0
        self._duration = 0.0

    def update(self, state: dict[str, Any]) -> None:
        execution = state.get("execution")
        if not execution:
            return
        fraction = min(1.0, max(0.0, float(execution.get("progress") or 0.0)))
        if self.drawn and fraction < 1.0 and abs(fraction - self._last) < self.step:
            return  # redraw only every ``step`` of progress
        self._last = fraction
        self._duration = float(execution.get("duration", 0.0))
        filled = int(round(fraction * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {fraction * 100:5.1f}%  {float(execution.get('elapsed', 0.0)):6.2f} / "
                          f"{float(execution.get('duration', 0.0)):.2f} s")
        self.stream.flush()
        self.drawn = True

    def finish(self, completed: bool = False, duration: float | None = None) -> None:
        """End the bar's line; with ``completed`` first draw it full (the last state messages may
        arrive after the end event)."""
        if completed and self.drawn:
            d = self._duration if self._duration else float(duration or 0.0)
            self.stream.write(f"\r[{'#' * self.width}] 100.0%  {d:6.2f} / {d:.2f} s")
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False
            self._last = 0.0


def format_result(event: dict[str, Any]) -> str:
    """One paragraph describing an execution's end event (``finished``/``stopped``/``fault``)."""
    kind = event.get("event")
    exec_id = event.get("execution_id", "?")
    lines = [f"execution {exec_id}: {kind}"]
    if kind == "fault":
        lines.append(f"  fault: node {event.get('node')} code {event.get('code')} {event.get('message', '')}".rstrip())
    stats = event.get("statistics") or {}
    if "duration" in event:
        lines.append(f"  duration: {float(event['duration']):.4f} s")
    peak = stats.get("peak_following_error")
    if isinstance(peak, (list, tuple)) and peak:
        finite = [float(x) for x in peak if x is not None]
        if finite:
            worst = max(range(len(finite)), key=lambda j: finite[j])
            lines.append(f"  peak following error: {finite[worst]:.3e} rad (joint {worst + 1})")
    for key, label, unit, scale in (("cycles", "cycles", "", None), ("samples_sent", "samples sent", "", None),
                                    ("overruns", "overruns", "", None),
                                    ("lateness_p99", "cycle lateness p99", "ms", 1e3),
                                    ("lateness_max", "cycle lateness max", "ms", 1e3),
                                    ("send_errors", "send errors", "", None)):
        value = stats.get(key)
        if value is None:
            continue
        text = f"{float(value) * scale:.3f}" if scale else str(value)
        lines.append(f"  {label}: {text} {unit}".rstrip())
    if event.get("recording"):
        lines.append(f"  recorded: {event['recording']}")
    if stats.get("realtime") is False and stats.get("realtime_note"):
        lines.append(f"  note: {stats['realtime_note']}")
    return "\n".join(lines)

"""Text rendering for the command line: the progress display of a running motion and an execution's result.

One progress display (:class:`ProgressDisplay`, on tqdm) for ``vsgate client execute``, ``vsgate demo``
and ``vsgate-replay``. On a terminal it is a bar redrawn in place; on anything else (a pipe, a log file, a
test's captured stream) it writes nothing while the motion runs and one line when it ends, so logs are
not filled with redraws.
"""
from __future__ import annotations

import sys
from typing import Any, TextIO

from tqdm import tqdm

#: characters of the bar
BAR_WIDTH = 30
#: s between redraws on a terminal (tqdm's mininterval)
REDRAW_INTERVAL = 0.1


class ProgressDisplay:
    """Progress of one motion at a time on ``stream`` (default stderr). ``update(elapsed, duration, label)``
    in s; a new label ends the previous motion's line; :meth:`finish` ends the current one."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label = ""
        self.elapsed = 0.0
        self.duration = 0.0
        self.active = False
        self._bar: tqdm | None = None

    def update(self, elapsed: float, duration: float, label: str = "") -> None:
        """The running motion is at ``elapsed`` of ``duration`` s."""
        if self.active and label != self.label:
            self.finish()
        self.label, self.active = label, True
        self.duration = max(0.0, float(duration))
        self.elapsed = min(max(0.0, float(elapsed)), self.duration)
        if not self.tty or self.duration <= 0:  # a bar needs a total
            return
        if self._bar is None:
            prefix = f"{label} " if label else ""
            self._bar = tqdm(total=self.duration, file=self.stream, mininterval=REDRAW_INTERVAL, ascii=".#",
                             bar_format=prefix + "[{bar:%d}] {percentage:5.1f}%%  {n:6.2f} / {total:.2f} s" % BAR_WIDTH)
        if self._bar.total != self.duration:
            self._bar.total = self.duration
        self._bar.update(self.elapsed - self._bar.n)

    def on_state(self, state: dict[str, Any]) -> None:
        """A gateway state message (``vsgate/ROBOT/state``): its ``execution`` part, if any."""
        execution = state.get("execution")
        if execution:
            self.update(float(execution.get("elapsed") or 0.0), float(execution.get("duration") or 0.0))

    def finish(self, completed: bool = False, duration: float | None = None) -> None:
        """End the motion's line; with ``completed`` it ends full (the last state messages may arrive after
        the end event; ``duration`` (s) is used if no update said it). Nothing if no update came."""
        if not self.active:
            return
        if completed:
            self.duration = self.duration or float(duration or 0.0)
            self.elapsed = self.duration
        fraction = 1.0 if completed else (self.elapsed / self.duration if self.duration > 0 else 0.0)
        if self._bar is not None:
            self._bar.n = self.elapsed
            self._bar.refresh()
            self._bar.close()
            self._bar = None
        else:
            prefix = f"{self.label}: " if self.label else ""
            self.stream.write(f"{prefix}{fraction * 100:5.1f}%  {self.elapsed:6.2f} / {self.duration:.2f} s\n")
            self.stream.flush()
        self.active = False


def following_lines(stats: dict[str, Any]) -> list[str]:
    """Peak and final following error per joint (rad; the servo loop's supervised figure)."""
    peak, final = stats.get("peak_following_error"), stats.get("final_following_error")
    if not isinstance(peak, (list, tuple)) or not peak:
        return []
    final = final if isinstance(final, (list, tuple)) and len(final) == len(peak) else [None] * len(peak)
    out = ["  following error per joint (rad): peak / final"]
    for j, (p, f) in enumerate(zip(peak, final)):
        out.append(f"    joint {j + 1}: {float(p):.3e} / " + ("-" if f is None else f"{float(f):.3e}"))
    return out


#: overruns above this fraction of the cycles are warned about
OVERRUN_WARNING_FRACTION = 0.005
#: a target-to-feedback error (one period of lag included) above this fraction of the following-error
#: window, at which the servo loop faults, is warned about
LAG_WARNING_FRACTION = 0.5
#: the profile defaults (rad; ``streaming.position_window``, ``following_error_window``) for an end event
#: that does not carry the gateway's ``windows``
DEFAULT_WINDOWS = {"position": 0.001, "following_error": 0.1}


def _per_joint(stats: dict[str, Any], key: str) -> list[float]:
    values = stats.get(key)
    if not isinstance(values, (list, tuple)):
        return []
    return [float("nan") if v is None else float(v) for v in values]


def _beyond(values: list[float], limit: float) -> list[str]:
    return [f"joint {j + 1} {v:.3e} rad" for j, v in enumerate(values) if v == v and v > limit]


def result_warnings(event: dict[str, Any]) -> list[str]:
    """``WARNING: ...`` lines for an end event's statistics: overruns above 0.5 % of the cycles; a final or a
    drive-reported (0x60F4) peak following error beyond the position window; a peak target-to-feedback
    error above half the following-error window. Windows in rad, from the event's ``windows``."""
    stats = event.get("statistics") or {}
    windows = {**DEFAULT_WINDOWS, **(event.get("windows") or {})}
    out = []
    cycles, overruns = int(stats.get("cycles") or 0), int(stats.get("overruns") or 0)
    if cycles > 0 and overruns > OVERRUN_WARNING_FRACTION * cycles:
        out.append(f"WARNING: {overruns} overruns in {cycles} cycles ({overruns / cycles:.1%}, more than "
                   f"{OVERRUN_WARNING_FRACTION:.1%}): the host did not keep the servo period, the motion ran slower "
                   "and its feedback is less trustworthy (a loaded machine? no SCHED_FIFO?)")
    pos = float(windows["position"])
    for key, what in (("final_following_error", "final following error"),
                      ("peak_drive_following_error", "peak following error reported by the drives (0x60F4)")):
        beyond = _beyond(_per_joint(stats, key), pos)
        if beyond:
            out.append(f"WARNING: {what} beyond the position window {pos:.3e} rad: {', '.join(beyond)}")
    lag_limit = LAG_WARNING_FRACTION * float(windows["following_error"])
    beyond = _beyond(_per_joint(stats, "peak_following_error"), lag_limit)
    if beyond:
        out.append(f"WARNING: peak target-to-feedback error above {LAG_WARNING_FRACTION:.0%} of the following-error "
                   f"window ({lag_limit:.3e} rad; the loop faults at {float(windows['following_error']):.3e}): "
                   f"{', '.join(beyond)}")
    return out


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
    for key, label in (("peak_drive_following_error", "peak following error (drives' 0x60F4)"),
                       ("peak_following_error", "peak target-to-feedback error (incl. one period of lag)"
                        if stats.get("peak_drive_following_error") else "peak following error")):
        peak = stats.get(key)
        if isinstance(peak, (list, tuple)) and peak:
            values = [float(x) if x is not None else float("nan") for x in peak]
            finite = [j for j, x in enumerate(values) if x == x]
            if finite:
                worst = max(finite, key=lambda j: values[j])
                lines.append(f"  {label}: {values[worst]:.3e} rad (joint {worst + 1})")
    lines += following_lines(stats)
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
    lines += result_warnings(event)
    return "\n".join(lines)

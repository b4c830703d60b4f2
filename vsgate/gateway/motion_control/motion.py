"""What the gateway needs from the drive side, as one small interface.

:class:`MotionController` is implemented by :class:`vsgate.gateway.motion_control.loop_motion.LoopMotion`
on top of the servo loop (``vsgate.streaming.servo_loop``); the gateway itself never
touches CANopen. All positions are joint angles in rad (URDF joint order).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from vsgate.planner.samples import SampledTrajectory


@dataclass
class DriveStatus:
    """One drive as last reported: CiA 402 state name (e.g. ``operation_enabled``, ``fault``)."""

    node_id: int
    state: str
    fault_code: int | None = None


@dataclass
class ExecutionProgress:
    """The running execution: elapsed and total trajectory time (s), cycles sent so far."""

    execution_id: str
    elapsed: float
    duration: float
    cycles: int = 0

    @property
    def fraction(self) -> float:
        return 0.0 if self.duration <= 0 else min(1.0, max(0.0, self.elapsed / self.duration))


@dataclass
class MotionSnapshot:
    """Drive feedback at one instant. q: joint positions from 0x6064 (rad); None before the first feedback."""

    q: np.ndarray | None
    drives: list[DriveStatus]
    enabled: bool
    fault: str | None = None
    execution: ExecutionProgress | None = None
    extra: dict[str, Any] = field(default_factory=dict)


#: event callback: receives a JSON-ready dict with an ``"event"`` key
#: (``started``, ``finished`` + ``statistics``, ``stopped``, ``fault`` + ``node``/``code``/``kind``, ``result``,
#: ``bus_lost``, ``bus_restored``)
EventSink = Callable[[dict[str, Any]], None]


class MotionController(Protocol):
    def snapshot(self) -> MotionSnapshot:
        """Current feedback; must not block on the bus."""

    def start(self, execution_id: str, samples: SampledTrajectory) -> None:
        """Begin streaming ``samples`` (at the drives' servo period). Raises SafetyError/DriveError when refused;
        on return the motion runs in the background and reports through the event sink."""

    def stop(self, timeout: float) -> bool:
        """Quick stop now; True once every drive reports it within ``timeout`` seconds."""

    def enable(self) -> None:
        """Fault reset where needed, then enable every drive holding its actual position (idle only)."""

    def set_event_sink(self, sink: EventSink) -> None:
        ...

    def close(self) -> None:
        """Bring the arm to a safe stop and release the bus."""

"""What the state message shows of the servo loop itself (the ``servo`` entry, for the operator console).

Read without blocking and without touching the bus, from the loop's own bookkeeping, in joint order:

- ``target``: the 0x607A targets last sent (rad at the joint; None before the loop sent any),
- ``following_error``: |position actual − matched target| of each drive's latest answer (rad; the loop's
  master-side supervision, :mod:`vsgate.streaming.following`; None before an answer was matched),
- ``nmt``: each drive's NMT state from its heartbeat (``operational``, ``pre_operational``, ``stopped``,
  ``initialising``; None before a heartbeat),
- ``lateness``: how late the running motion's latest cycle started (s; None while no motion runs),
  ``overruns`` and ``cycles``: the running motion's overruns and cycles so far (0 while idle),
- ``syncs``: SYNCs sent over the loop's life, ``bus_load``: the worst-case cyclic bus load of streaming
  (a fraction, :func:`vsgate.streaming.busload.profile_bus_load`), ``max_bus_load``: its limit.
"""
from __future__ import annotations

import math
from typing import Any

from drivers.cia402_objects import NmtState
from vsgate.streaming.busload import profile_bus_load


def _nmt_name(state: int | None) -> str | None:
    if state is None:
        return None
    try:
        return NmtState(state).label.lower().replace("-", "_")
    except ValueError:  # a state byte outside CiA 301's four
        return f"0x{state:02X}"


def servo_state(session) -> dict[str, Any]:
    """The ``servo`` entry of ``session``'s state (a :class:`vsgate.streaming.session.DriveSession`; see the
    module docstring). Costs some tens of µs: called by the state publisher, never by the servo loop."""
    loop, profile = session.loop, session.profile
    drives = list(profile.drives)
    held = list(loop.held)
    target = [float(d.to_rad(c)) for d, c in zip(drives, held)] if len(held) == len(drives) else None
    watch = getattr(loop, "_following", None)  # the loop's own supervision: read, never written
    errors = list(watch.error) if watch is not None else []
    following = [None if math.isnan(e) else float(e) for e in errors] or None
    heartbeats = session.master.monitor.heartbeats
    nmt = [_nmt_name(heartbeats[d.node_id].state) if d.node_id in heartbeats else None for d in drives]
    run = loop.motion
    lateness = float(run.lateness[-1]) if run is not None and run.lateness else None
    return {"target": target, "following_error": following, "nmt": nmt, "lateness": lateness,
            "overruns": int(run.overruns) if run is not None else 0,
            "cycles": int(run.cycles) if run is not None else 0, "syncs": int(loop.syncs_sent),
            "bus_load": float(profile_bus_load(profile).load), "max_bus_load": float(profile.streaming.max_bus_load)}

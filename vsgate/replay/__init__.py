"""Replaying a recorded execution or a plan file cyclically on the drives (the library behind
``vsgate-replay`` / ``vsgate replay``, whose command line is :mod:`vsgate.commands.replay`).

``options``: :class:`ReplayOptions`; ``prepare``: read, crop, re-time, check, plan the loops (no bus);
``execute``: boot, check the start, stream, record; ``verify``: drive feedback against the recording.

    from vsgate.replay import ReplayOptions, execute, prepare
    options = ReplayOptions(file=Path("plan.npz"), profile="ur10").check()
    plan = prepare(options, load_profile("ur10"))
    outcome = execute(plan, options, RealTime())
"""
from vsgate.replay.execute import ReplayHooks, ReplayOutcome, execute
from vsgate.replay.options import ReplayOptions
from vsgate.replay.prepare import ReplayPlan, crop, prepare, retime

__all__ = ["ReplayHooks", "ReplayOptions", "ReplayOutcome", "ReplayPlan", "crop", "execute", "prepare", "retime"]

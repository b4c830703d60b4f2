"""vsgate: velocity-sinking time-optimal planning streamed to CiA 402 drives over CANopen.

Public API::

    vsgate.load_profile("ur10") -> Profile
    vsgate.plan(request: dict) -> Plan      # request: the JSON schema in README.md
"""
from __future__ import annotations

from vsgate.errors import (DriveError, InfeasibleError, PathError, ProfileError, RequestError, SafetyError,
                           VsgateError)
from vsgate.profile import Profile, load_profile

__all__ = ["plan", "Plan", "load_profile", "Profile", "VsgateError", "RequestError", "ProfileError", "PathError",
           "InfeasibleError", "DriveError", "SafetyError"]


def __getattr__(name: str):
    if name in ("plan", "Plan"):
        from vsgate.planner import planning

        return getattr(planning, name)
    raise AttributeError(name)

"""Exceptions a user can act on. Each message names what is wrong (field, waypoint, joint, s)."""
from __future__ import annotations


class VsgateError(Exception):
    """Base class: a clear, user-facing error. ``code`` is a stable machine-readable tag."""

    code = "error"
    exit_code = 1

    def to_dict(self) -> dict:
        return {"code": self.code, "message": str(self)}


class RequestError(VsgateError):
    """A plan request is malformed: bad JSON, wrong shape, NaN, unknown field value."""

    code = "bad_request"
    exit_code = 2


class ProfileError(VsgateError):
    """A robot profile is missing or invalid; the message names the file and key."""

    code = "bad_profile"
    exit_code = 3


class PathError(VsgateError):
    """A path cannot be built: unreachable or singular pose, duplicate waypoint, outside limits."""

    code = "bad_path"
    exit_code = 4


class InfeasibleError(VsgateError):
    """No trajectory satisfies the limits (e.g. gravity alone exceeds a torque limit at some s)."""

    code = "infeasible"
    exit_code = 5


class DriveError(VsgateError):
    """A drive or bus problem: boot timeout, state machine stuck, fault, EMCY, heartbeat loss."""

    code = "drive_fault"
    exit_code = 6


class SafetyError(VsgateError):
    """A trajectory was refused before motion: limit violation, far from actual, bus overload."""

    code = "refused"
    exit_code = 7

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


class SolverError(VsgateError):
    """A numerical solver gave no answer (e.g. HiGHS ended with status Unknown or an iteration limit): the
    request may well be feasible; the message names the solver, its status and what to change. Not
    an ``InfeasibleError``: nothing was shown to be impossible."""

    code = "solver_failed"
    exit_code = 17


class StuckError(InfeasibleError):
    """A violated segment inequality that lowering either end cannot fix (segment index, point-row index);
    the sinking algorithm turns it into a message naming s, the joint and the limit."""

    def __init__(self, segment: int, row: int):
        super().__init__(f"velocity sinking cannot satisfy segment {segment} (row {row}); the grid may be too coarse")
        self.segment, self.row = segment, row


class DriveError(VsgateError):
    """A drive or bus problem: boot timeout, state machine stuck, fault, EMCY, heartbeat loss.
    ``node_id`` is the CANopen node concerned, or None for the bus or the drives as a whole."""

    code = "drive_fault"
    exit_code = 6

    def __init__(self, message: str, node_id: int | None = None):
        super().__init__(message)
        self.node_id = node_id


class SafetyError(VsgateError):
    """A trajectory was refused before motion: limit violation, far from actual, bus overload."""

    code = "refused"
    exit_code = 7

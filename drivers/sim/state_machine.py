"""CiA 402 power drive system state machine, as a drive implements it.

Pure logic, no I/O: :class:`Controlword` decodes 0x6040 into a device control
command, :class:`DriveState` names the states of CiA 402 (IEC 61800-7-201)
with their 0x6041 statusword patterns, and :func:`next_state` gives the
transition a command causes. Used by :mod:`drivers.sim.drive`.

State / statusword (value under mask, bits 0-3, 5, 6):

=========================  ======  ======
state                      value   mask
=========================  ======  ======
not ready to switch on     0x0000  0x004F
switch on disabled         0x0040  0x004F
ready to switch on         0x0021  0x006F
switched on                0x0023  0x006F
operation enabled          0x0027  0x006F
quick stop active          0x0007  0x006F
fault reaction active      0x000F  0x004F
fault                      0x0008  0x004F
=========================  ======  ======
"""
from __future__ import annotations

import enum
from dataclasses import dataclass


class DriveState(enum.Enum):
    """CiA 402 states; ``value`` is the statusword pattern (bits 0-3, 5, 6)."""

    NOT_READY_TO_SWITCH_ON = 0x0000
    SWITCH_ON_DISABLED = 0x0040
    READY_TO_SWITCH_ON = 0x0021
    SWITCHED_ON = 0x0023
    OPERATION_ENABLED = 0x0027
    QUICK_STOP_ACTIVE = 0x0007
    FAULT_REACTION_ACTIVE = 0x000F
    FAULT = 0x0008

    @property
    def mask(self) -> int:
        """Statusword bits that identify this state (0x004F or 0x006F)."""
        return 0x004F if self in _MASK_4F else 0x006F

    @classmethod
    def from_statusword(cls, statusword: int) -> "DriveState":
        """The state a statusword reports (checks the 0x004F states first)."""
        for state in (*_MASK_4F, *(s for s in cls if s not in _MASK_4F)):
            if statusword & state.mask == state.value:
                return state
        raise ValueError(f"statusword 0x{statusword:04X} matches no CiA 402 state")


_MASK_4F = (DriveState.NOT_READY_TO_SWITCH_ON, DriveState.SWITCH_ON_DISABLED,
            DriveState.FAULT_REACTION_ACTIVE, DriveState.FAULT)


class Command(enum.Enum):
    """Device control commands encoded in controlword bits 0-3 and 7."""

    SHUTDOWN = "shutdown"                   # 0xxx x110
    SWITCH_ON = "switch on"                 # 0xxx 0111 (also "disable operation")
    ENABLE_OPERATION = "enable operation"   # 0xxx 1111 (also "switch on + enable operation")
    DISABLE_VOLTAGE = "disable voltage"     # 0xxx xx0x
    QUICK_STOP = "quick stop"               # 0xxx x01x
    FAULT_RESET = "fault reset"             # bit 7 rising edge


class Controlword:
    """0x6040 controlword: bit 0 switch on, 1 enable voltage, 2 quick stop (active low),
    3 enable operation, 7 fault reset (rising edge), 8 halt."""

    SWITCH_ON = 1 << 0
    ENABLE_VOLTAGE = 1 << 1
    QUICK_STOP = 1 << 2
    ENABLE_OPERATION = 1 << 3
    FAULT_RESET = 1 << 7
    HALT = 1 << 8

    #: convenience values a master writes
    VALUE_SHUTDOWN = 0x0006
    VALUE_SWITCH_ON = 0x0007
    VALUE_ENABLE_OPERATION = 0x000F
    VALUE_DISABLE_VOLTAGE = 0x0000
    VALUE_QUICK_STOP = 0x0002
    VALUE_FAULT_RESET = 0x0080

    @staticmethod
    def command(value: int, previous: int) -> Command:
        """Decode a controlword. ``previous`` is the last value, for the bit 7 edge."""
        if value & Controlword.FAULT_RESET and not previous & Controlword.FAULT_RESET:
            return Command.FAULT_RESET
        if not value & Controlword.ENABLE_VOLTAGE:
            return Command.DISABLE_VOLTAGE
        if not value & Controlword.QUICK_STOP:
            return Command.QUICK_STOP
        if not value & Controlword.SWITCH_ON:
            return Command.SHUTDOWN
        if value & Controlword.ENABLE_OPERATION:
            return Command.ENABLE_OPERATION
        return Command.SWITCH_ON


class Statusword:
    """0x6041 statusword bits (besides the state pattern of :class:`DriveState`)."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5          # 1 = quick stop NOT active
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    CSP_FOLLOWING_TARGET = 1 << 12  # CSP: drive follows the command value
    CSP_FOLLOWING_ERROR = 1 << 13   # CSP: following error

    @staticmethod
    def compose(state: DriveState, *, voltage_enabled: bool = True, remote: bool = True,
                target_reached: bool = False, internal_limit: bool = False,
                following_target: bool = False, following_error: bool = False) -> int:
        """Statusword for a state plus the given flag bits."""
        word = state.value
        if voltage_enabled and state is not DriveState.NOT_READY_TO_SWITCH_ON:
            word |= Statusword.VOLTAGE_ENABLED
        if remote:
            word |= Statusword.REMOTE
        if target_reached:
            word |= Statusword.TARGET_REACHED
        if internal_limit:
            word |= Statusword.INTERNAL_LIMIT_ACTIVE
        if following_target:
            word |= Statusword.CSP_FOLLOWING_TARGET
        if following_error:
            word |= Statusword.CSP_FOLLOWING_ERROR
        return word


@dataclass(frozen=True)
class Transition:
    """One state machine transition; ``number`` as in CiA 402 (e.g. 2 = shutdown)."""

    number: int
    source: DriveState
    target: DriveState


S = DriveState
#: (state, command) -> transitions taken, in order (3+4 for "switch on + enable operation")
_TABLE: dict[tuple[DriveState, Command], tuple[tuple[int, DriveState], ...]] = {
    (S.SWITCH_ON_DISABLED, Command.SHUTDOWN): ((2, S.READY_TO_SWITCH_ON),),
    (S.READY_TO_SWITCH_ON, Command.SWITCH_ON): ((3, S.SWITCHED_ON),),
    (S.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): ((3, S.SWITCHED_ON), (4, S.OPERATION_ENABLED)),
    (S.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): ((7, S.SWITCH_ON_DISABLED),),
    (S.READY_TO_SWITCH_ON, Command.QUICK_STOP): ((7, S.SWITCH_ON_DISABLED),),
    (S.SWITCHED_ON, Command.ENABLE_OPERATION): ((4, S.OPERATION_ENABLED),),
    (S.SWITCHED_ON, Command.SHUTDOWN): ((6, S.READY_TO_SWITCH_ON),),
    (S.SWITCHED_ON, Command.DISABLE_VOLTAGE): ((10, S.SWITCH_ON_DISABLED),),
    (S.SWITCHED_ON, Command.QUICK_STOP): ((10, S.SWITCH_ON_DISABLED),),
    (S.OPERATION_ENABLED, Command.SWITCH_ON): ((5, S.SWITCHED_ON),),
    (S.OPERATION_ENABLED, Command.SHUTDOWN): ((8, S.READY_TO_SWITCH_ON),),
    (S.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): ((9, S.SWITCH_ON_DISABLED),),
    (S.OPERATION_ENABLED, Command.QUICK_STOP): ((11, S.QUICK_STOP_ACTIVE),),
    (S.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): ((12, S.SWITCH_ON_DISABLED),),
    (S.FAULT, Command.FAULT_RESET): ((15, S.SWITCH_ON_DISABLED),),
}
del S


def next_state(state: DriveState, command: Command, quick_stop_option: int) -> list[Transition]:
    """Transitions a command causes from ``state`` (empty list: command has no effect).

    ``quick_stop_option`` is 0x605A; only with 5..8 does "enable operation" return
    from quick stop active to operation enabled (transition 16). Automatic
    transitions (0, 1, 12 after the stop, 13, 14) are the drive's business.
    """
    if state is DriveState.QUICK_STOP_ACTIVE and command is Command.ENABLE_OPERATION and 5 <= quick_stop_option <= 8:
        return [Transition(16, state, DriveState.OPERATION_ENABLED)]
    steps = _TABLE.get((state, command), ())
    out, src = [], state
    for number, dst in steps:
        out.append(Transition(number, src, dst))
        src = dst
    return out

"""CiA 402 power drive system state machine, as a drive implements it.

Pure logic, no I/O, on the vocabulary of :mod:`drivers.cia402_objects`: a drive decodes 0x6040 with
:meth:`~drivers.cia402_objects.Controlword.decode` into a
:class:`~drivers.cia402_objects.DeviceControlCommand`, and :func:`next_state` gives the
transitions that command causes from a :class:`~drivers.cia402_objects.Cia402State`.
Used by :mod:`drivers.sim.drive`.
"""
from __future__ import annotations

from dataclasses import dataclass

from drivers.cia402_objects import Cia402State, DeviceControlCommand, QuickStopOptionCode


@dataclass(frozen=True)
class Transition:
    """One state machine transition; ``number`` as in CiA 402 (e.g. 2 = shutdown)."""

    number: int
    source: Cia402State
    target: Cia402State


S, C = Cia402State, DeviceControlCommand
#: (state, command) -> transitions taken, in order (3+4 for "switch on + enable operation")
_TABLE: dict[tuple[Cia402State, DeviceControlCommand], tuple[tuple[int, Cia402State], ...]] = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): ((2, S.READY_TO_SWITCH_ON),),
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): ((3, S.SWITCHED_ON),),
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): ((3, S.SWITCHED_ON), (4, S.OPERATION_ENABLED)),
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): ((7, S.SWITCH_ON_DISABLED),),
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): ((7, S.SWITCH_ON_DISABLED),),
    (S.SWITCHED_ON, C.ENABLE_OPERATION): ((4, S.OPERATION_ENABLED),),
    (S.SWITCHED_ON, C.SHUTDOWN): ((6, S.READY_TO_SWITCH_ON),),
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): ((10, S.SWITCH_ON_DISABLED),),
    (S.SWITCHED_ON, C.QUICK_STOP): ((10, S.SWITCH_ON_DISABLED),),
    (S.OPERATION_ENABLED, C.SWITCH_ON): ((5, S.SWITCHED_ON),),
    (S.OPERATION_ENABLED, C.SHUTDOWN): ((8, S.READY_TO_SWITCH_ON),),
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): ((9, S.SWITCH_ON_DISABLED),),
    (S.OPERATION_ENABLED, C.QUICK_STOP): ((11, S.QUICK_STOP_ACTIVE),),
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): ((12, S.SWITCH_ON_DISABLED),),
    (S.FAULT, C.FAULT_RESET): ((15, S.SWITCH_ON_DISABLED),),
}
del S, C


def next_state(state: Cia402State, command: DeviceControlCommand, quick_stop_option: int) -> list[Transition]:
    """Transitions a command causes from ``state`` (empty list: command has no effect).

    ``quick_stop_option`` is 0x605A; only with 5..8 does "enable operation" return
    from quick stop active to operation enabled (transition 16). Automatic
    transitions (0, 1, 12 after the stop, 13, 14) are the drive's business.
    """
    if (state is Cia402State.QUICK_STOP_ACTIVE and command is DeviceControlCommand.ENABLE_OPERATION
            and QuickStopOptionCode.holds(quick_stop_option)):
        return [Transition(16, state, Cia402State.OPERATION_ENABLED)]
    out, src = [], state
    for number, dst in _TABLE.get((state, command), ()):
        out.append(Transition(number, src, dst))
        src = dst
    return out

"""CiA 402 device control of a simulated drive: what the state machine's transitions do, faults and
the reaction to a lost master.

* 0x6040 written by SDO or RPDO (a synchronous RPDO at the next SYNC, as CiA 301 says) is decoded
  (:meth:`~drivers.cia402_objects.Controlword.decode`) and walked through
  :func:`drivers.sim.state_machine.next_state`. On entering operation enabled the drive sets 0x607A
  and the demand to the actual position, so a stale target never moves the axis. Halt (bit 8) is
  ignored.
* A fault (EMCY via canopen's ``EmcyProducer``, 0x603F and 0x1001 set) enters fault reaction active:
  the axis ramps to standstill with 0x6085 (0x605E = 1 or 2; 0 stops at once), then fault. Fault
  reset (rising edge of controlword bit 7) clears 0x603F/0x1001, sends the EMCY error reset and
  re-arms the supervision of the master.
* Quick stop: ramp to standstill with 0x6085 (0x605A = 0 stops at once), then switch on disabled
  for 0x605A 0-4, or stay in quick stop active (holding) for 5-8, from where "enable operation"
  returns to operation enabled.
* Losing the master (:meth:`DeviceControl._connection_lost`): the 0x6007 abort connection option
  (0 none, 1 fault, 2 disable voltage, 3 quick stop) with the EMCY of the cause.
"""
from __future__ import annotations

from drivers.cia402_objects import (
    AbortConnectionOptionCode,
    Cia402State,
    Controlword,
    ControlwordBit,
    DeviceControlCommand,
    EmcyCode,
    ErrorRegister,
    TargetPosition,
)
from drivers.sim.state_machine import Transition, next_state


class DeviceControl:
    """The state machine side of :class:`~drivers.sim.drive.SimDrive` (a mixin sharing the drive's
    lock, object dictionary and axis). Every method runs with the drive's lock held."""

    def _init_device_control(self) -> None:
        self._state = Cia402State.NOT_READY_TO_SWITCH_ON
        self._controlword_prev = 0
        self._fault_code = 0
        self._transitions: list[Transition] = []

    @property
    def state(self) -> Cia402State:
        with self._lock:
            return self._state

    @property
    def statusword(self) -> int:
        with self._lock:
            return self._statusword()

    @property
    def fault_code(self) -> int:
        """0x603F error code (0 = none)."""
        with self._lock:
            return self._fault_code

    @property
    def transitions(self) -> list[Transition]:
        """Every CiA 402 transition taken, in order."""
        with self._lock:
            return list(self._transitions)

    def _on_controlword(self, value: int) -> None:
        command = Controlword.decode(value, self._controlword_prev)
        if command is DeviceControlCommand.FAULT_RESET and self._state is not Cia402State.FAULT:
            # no fault to reset: the other bits still form a command (e.g. 0x008F = enable operation)
            command = Controlword.decode(value & ~ControlwordBit.FAULT_RESET, 0)
        self._controlword_prev = value
        for transition in next_state(self._state, command, self._read(0x605A)):
            if transition.number == 15:
                self._clear_fault()
            self._enter_state(transition.target, transition)

    def _enter_state(self, state: Cia402State, transition: Transition | None) -> None:
        if transition is not None:
            self._transitions.append(transition)
        self._state = state
        self._last_motion_time = self.clock()
        if state is Cia402State.OPERATION_ENABLED:
            actual = TargetPosition.clamp(self.axis.state.position)
            self._demand = float(actual)
            self._store(0x607A, 0, actual)
            self._target_fresh = False
            self._previous_target = None
            self._following_error_time = 0.0
            self._on_operation_enabled()
        elif state is Cia402State.QUICK_STOP_ACTIVE:
            if self._read(0x605A) == 0:
                self.axis.hold()
                self._enter_state(Cia402State.SWITCH_ON_DISABLED, Transition(12, state, Cia402State.SWITCH_ON_DISABLED))
        elif state is Cia402State.FAULT_REACTION_ACTIVE:
            if self._read(0x605E) == 0 or self.axis.state.velocity == 0.0:
                self.axis.hold()
                self._enter_state(Cia402State.FAULT, Transition(14, state, Cia402State.FAULT))
        elif state in (Cia402State.SWITCH_ON_DISABLED, Cia402State.READY_TO_SWITCH_ON,
                       Cia402State.SWITCHED_ON, Cia402State.FAULT):
            self.axis.hold()
            self._demand = self.axis.state.position

    def _reset_state_machine(self) -> None:
        self._state = Cia402State.NOT_READY_TO_SWITCH_ON
        self._clear_fault(send_reset=False)
        self._controlword_prev = 0
        self._enter_state(Cia402State.SWITCH_ON_DISABLED,
                          Transition(1, Cia402State.NOT_READY_TO_SWITCH_ON, Cia402State.SWITCH_ON_DISABLED))

    def _fault(self, code: int) -> None:
        if self._state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
            if code != self._fault_code:
                self._send_emcy(code, ErrorRegister.for_code(code) | self._read(0x1001))
            return
        self._fault_code = code
        register = ErrorRegister.for_code(code)
        self._store(0x603F, 0, code)
        self._store(0x1001, 0, register)
        self._send_emcy(code, register)
        self._enter_state(Cia402State.FAULT_REACTION_ACTIVE,
                          Transition(13, self._state, Cia402State.FAULT_REACTION_ACTIVE))

    def _clear_fault(self, send_reset: bool = True) -> None:
        had_fault = self._fault_code != 0
        self._fault_code = 0
        self._following_error = False
        self._following_error_time = 0.0
        self._internal_limit = False
        self._store(0x603F, 0, 0)
        self._store(0x1001, 0, 0)
        self._rearm_supervision()
        if send_reset and had_fault:
            self._send_emcy(EmcyCode.ERROR_RESET, 0)

    def _connection_lost(self, code: int) -> None:
        """0x6007 abort connection option: 0 none, 1 fault, 2 disable voltage, 3 quick stop."""
        option = self._read(0x6007)
        if option == AbortConnectionOptionCode.FAULT:
            self._fault(code)
            return
        register = ErrorRegister.for_code(code)
        self._store(0x1001, 0, register)
        self._send_emcy(code, register)
        if option == AbortConnectionOptionCode.DISABLE_VOLTAGE:
            if self._state not in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE,
                                   Cia402State.SWITCH_ON_DISABLED):
                self._enter_state(Cia402State.SWITCH_ON_DISABLED,
                                  Transition(9, self._state, Cia402State.SWITCH_ON_DISABLED))
        elif option == AbortConnectionOptionCode.QUICK_STOP and self._state is Cia402State.OPERATION_ENABLED:
            self._enter_state(Cia402State.QUICK_STOP_ACTIVE,
                              Transition(11, self._state, Cia402State.QUICK_STOP_ACTIVE))

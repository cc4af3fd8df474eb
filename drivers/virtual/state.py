"""The CiA 402 power state machine of the virtual drive (controlword -> statusword)."""

from __future__ import annotations

import enum

from drivers.cia402.states import (
    CW_FAULT_RESET,
    SW_FOLLOWING,
    SW_INTERNAL_LIMIT,
    SW_REMOTE,
    SW_VOLTAGE_ENABLED,
)


class State(enum.Enum):
    """CiA 402 states with their statusword bits (bits 0-3, 5, 6)."""

    NOT_READY_TO_SWITCH_ON = 0x0000
    SWITCH_ON_DISABLED = 0x0040
    READY_TO_SWITCH_ON = 0x0021
    SWITCHED_ON = 0x0023
    OPERATION_ENABLED = 0x0027
    QUICK_STOP_ACTIVE = 0x0007
    FAULT_REACTION_ACTIVE = 0x000F
    FAULT = 0x0008


_POWERED = (
    State.READY_TO_SWITCH_ON,
    State.SWITCHED_ON,
    State.OPERATION_ENABLED,
    State.QUICK_STOP_ACTIVE,
)


class Cia402StateMachine:
    """Transitions of CiA 402 on controlword writes and faults.

    The quick stop option is 2: the speed loop brakes to zero, then the drive
    goes to *switch on disabled* (see :meth:`quick_stop_done`).
    """

    def __init__(self) -> None:
        self.state = State.SWITCH_ON_DISABLED
        self._controlword = 0

    @property
    def controlword(self) -> int:
        """The last controlword written."""
        return self._controlword

    def statusword(self, limit_active: bool = False) -> int:
        """The statusword of the present state."""
        word = self.state.value | SW_REMOTE
        if self.state in _POWERED:
            word |= SW_VOLTAGE_ENABLED
        if self.state is State.OPERATION_ENABLED:
            word |= SW_FOLLOWING
            if limit_active:
                word |= SW_INTERNAL_LIMIT
        return word

    def on_controlword(self, word: int) -> State:
        """Apply a controlword; return the new state."""
        previous, self._controlword = self._controlword, word
        s = self.state
        if s is State.FAULT:
            if word & CW_FAULT_RESET and not previous & CW_FAULT_RESET:
                self.state = State.SWITCH_ON_DISABLED
            return self.state
        if s is State.FAULT_REACTION_ACTIVE or word & CW_FAULT_RESET:
            return s
        if word & 0x02 == 0:  # disable voltage
            if s in _POWERED:
                self.state = State.SWITCH_ON_DISABLED
        elif word & 0x06 == 0x02:  # quick stop
            if s is State.OPERATION_ENABLED:
                self.state = State.QUICK_STOP_ACTIVE
            elif s in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON):
                self.state = State.SWITCH_ON_DISABLED
        elif word & 0x07 == 0x06:  # shutdown
            if s in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON, State.OPERATION_ENABLED):
                self.state = State.READY_TO_SWITCH_ON
        elif word & 0x0F == 0x07:  # switch on / disable operation
            if s in (State.READY_TO_SWITCH_ON, State.OPERATION_ENABLED):
                self.state = State.SWITCHED_ON
        elif word & 0x0F == 0x0F and s in (  # enable operation
            State.SWITCHED_ON,
            State.READY_TO_SWITCH_ON,
        ):
            self.state = State.OPERATION_ENABLED
        return self.state

    def fault(self) -> None:
        """Enter the fault state (the fault reaction, torque off, is immediate)."""
        self.state = State.FAULT

    def quick_stop_done(self) -> None:
        """The quick stop has brought the axis to rest."""
        if self.state is State.QUICK_STOP_ACTIVE:
            self.state = State.SWITCH_ON_DISABLED

"""The TCU's clutch modes as a pure state machine: explicit states, explicit events, time passed in.

No bus, clock, controller or logging here (as in can-isotp's ``isotp/protocol.py``): :class:`ModeMachine`
takes what the TCU judged this tick and says which action the output stage takes; the caller carries the
action out and reports the events it sees (hand-over, controller fault, output gap).

State machine::

    OPEN --(enabled, no fail-safe cause for recovery_time)--> ENGAGING --(hand_over)--> SLIP
    ENGAGING/SLIP --(disabled | output_gap)--> OPEN
    ENGAGING/SLIP --(fail-safe cause)--> FAIL_SAFE;  SLIP --(controller_fault)--> FAIL_SAFE
    FAIL_SAFE --(no fail-safe cause for recovery_time)--> OPEN     (the only way out, besides stop/reset)

In OPEN the clutch is already released, so a fail-safe cause there only blocks engagement (start-up,
before the first valid sensor frames, is not a fail-safe entry).  ``LOCKED`` is a value of the DBC's table
that this TCU never enters.
"""

from __future__ import annotations

import enum


class TccState(enum.IntEnum):
    """Values of ``TCU_STATUS.TccState`` and ``TCC_COMMAND.TccMode`` (the DBC's VAL_ table)."""

    OPEN = 0
    ENGAGING = 1
    SLIP = 2
    LOCKED = 3
    FAIL_SAFE = 4


class Action(enum.IntEnum):
    """What the output stage does in a tick (:meth:`ModeMachine.step`)."""

    RELEASE = 0
    """Ramp the pressure to zero (OPEN, FAIL_SAFE, and the tick that leaves for OPEN)."""
    TRIP = 1
    """FAIL_SAFE entered in this tick: count the entry, ramp the pressure to zero."""
    START = 2
    """ENGAGING entered in this tick: ramp to the stroke pressure, start the hand-over prediction."""
    ENGAGE = 3
    """ENGAGING: ramp the pressure up, then report :meth:`ModeMachine.hand_over` when due."""
    CONTROL = 4
    """SLIP: step the slip controller, then report :meth:`ModeMachine.controller_fault` on a fault."""


OPEN, ENGAGING, SLIP, FAIL_SAFE = TccState.OPEN, TccState.ENGAGING, TccState.SLIP, TccState.FAIL_SAFE
RELEASE, TRIP, START, ENGAGE, CONTROL = Action.RELEASE, Action.TRIP, Action.START, Action.ENGAGE, Action.CONTROL


class ModeMachine:
    """The mode of one TCU.

    Parameters
    ----------
    recovery_time : float
        s without a fail-safe cause before OPEN may engage and before FAIL_SAFE returns to OPEN.
    """

    __slots__ = ("_healthy_since", "recovery_time", "state")

    def __init__(self, recovery_time: float) -> None:
        self.recovery_time = recovery_time
        self.reset()

    def reset(self) -> None:
        self.state = OPEN
        self._healthy_since: float | None = None

    def healthy(self, now: float) -> bool:
        """Whether the inputs have had no fail-safe cause for ``recovery_time`` at ``now`` (s)."""
        since = self._healthy_since
        return since is not None and now - since >= self.recovery_time - 1e-9

    def step(self, now: float, failsafe_cause: bool, enabled: bool) -> Action:
        """One tick at ``now`` (s): ``failsafe_cause`` -- a fault that calls for the safe state is active;
        ``enabled`` -- slip control is requested.  Returns the action for this tick."""
        if failsafe_cause:
            self._healthy_since = None
        elif self._healthy_since is None:
            self._healthy_since = now
        s = self.state
        if failsafe_cause and (s is ENGAGING or s is SLIP):
            self.state = FAIL_SAFE
            return TRIP
        if s is FAIL_SAFE:
            if self.healthy(now):
                self.state = OPEN
            return RELEASE
        if s is OPEN:
            if enabled and self.healthy(now):
                self.state = ENGAGING
                return START
            return RELEASE
        if not enabled:
            self.state = OPEN
            return RELEASE
        return ENGAGE if s is ENGAGING else CONTROL

    def hand_over(self) -> None:
        """ENGAGING -> SLIP: the slip has come close enough to its target (ignored in any other state)."""
        if self.state is ENGAGING:
            self.state = SLIP

    def controller_fault(self) -> bool:
        """SLIP -> FAIL_SAFE: the controller reported a non-finite value.  True if this entered FAIL_SAFE.

        The recovery timer is the inputs' and goes on: the fault belongs to the tick that reported it."""
        if self.state is SLIP:
            self.state = FAIL_SAFE
            return True
        return False

    def output_gap(self) -> None:
        """No command reached the actuator for longer than its timeout, so it released the clutch on its
        own: ENGAGING/SLIP -> OPEN, and the inputs must prove healthy for ``recovery_time`` again."""
        if self.state is ENGAGING or self.state is SLIP:
            self.state = OPEN
        self._healthy_since = None

    def stop(self) -> None:
        """An orderly stop: OPEN from any state."""
        self.state = OPEN

"""Fault flags of the TCU status frame (bit values of ``TCU_STATUS.FaultFlags``)."""

import enum


class Fault(enum.IntFlag):
    """Active faults.  Any of ``FAILSAFE_CAUSES`` drives the clutch to its safe state (released)."""

    NONE = 0
    SENSOR_INVALID = 1
    """Speed frames missing (timeout), or failing E2E checks beyond the hysteresis."""
    ENGINE_TORQUE_INVALID = 2
    """Engine torque frame invalid: feedforward drops to zero, control continues."""
    CONTROLLER_NONFINITE = 4
    """NaN/inf in a controller input or output."""
    BUS_ERROR = 8
    """Error frames or a send failure (bus-off is inferred from them)."""
    IMPLAUSIBLE_SENSOR = 16
    """Speeds outside the plausibility rules (turbine faster than pump, physically impossible steps)."""
    FOREIGN_COMMAND = 32
    """A frame with the TCU's own command ID came from another node."""
    TESTER_TIMEOUT = 64
    """No valid tester request: slip control is not enabled."""
    OUTPUT_SATURATED = 128
    """The output stage clamped the last command."""


FAILSAFE_CAUSES = Fault.SENSOR_INVALID | Fault.CONTROLLER_NONFINITE | Fault.BUS_ERROR | Fault.IMPLAUSIBLE_SENSOR

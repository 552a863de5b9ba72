"""Fault flags of the TCU status frame: flag ``1 << i`` is the 1-bit signal ``TCU_STATUS.Fault<Name>``, at bit
24 + i for the first eight and at bit 20 for ``CLUTCH_OVERLOAD`` (:data:`FAULT_SIGNALS` names them; the DBC
gives the positions)."""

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
    CLUTCH_OVERLOAD = 256
    """The clutch's estimated temperature rise is above its limit: slip control is off (clutch open) until
    it has cooled (:mod:`tcu.thermal`)."""

    # ``|`` and ``&`` of two flags, the 1 ms loop's commonest operations: the same members enum.Flag returns,
    # from the table of every combination instead of its per-call class lookup
    def __or__(self, other: object) -> "Fault":
        if type(other) is Fault:
            return _COMBINATIONS[self._value_ | other._value_]
        return enum.IntFlag.__or__(self, other)  # type: ignore[operator]

    def __and__(self, other: object) -> "Fault":
        if type(other) is Fault:
            return _COMBINATIONS[self._value_ & other._value_]
        return enum.IntFlag.__and__(self, other)  # type: ignore[operator]

    __ror__ = __or__
    __rand__ = __and__


_COMBINATIONS: tuple[Fault, ...] = tuple(Fault(v) for v in range(1 << len(Fault)))
"""Every combination of the flags, by value (``Fault(v)``: the members enum.Flag itself returns)."""


FAILSAFE_CAUSES = Fault.SENSOR_INVALID | Fault.CONTROLLER_NONFINITE | Fault.BUS_ERROR | Fault.IMPLAUSIBLE_SENSOR


def _signal_name(flag: Fault) -> str:
    return "Fault" + "".join(part.capitalize() for part in (flag.name or "").split("_"))


FAULT_SIGNALS: dict[Fault, str] = {f: _signal_name(f) for f in Fault if f}
"""Each flag's 1-bit signal in ``TCU_STATUS`` (``SENSOR_INVALID`` -> ``FaultSensorInvalid``)."""


def fault_signals(faults: Fault) -> dict[str, float]:
    """The ``TCU_STATUS`` signal values (0/1) of the active ``faults``."""
    return {name: float(bool(faults & flag)) for flag, name in FAULT_SIGNALS.items()}


def faults_from_signals(values: dict[str, float]) -> Fault:
    """The flags a decoded ``TCU_STATUS`` frame reports (the inverse of :func:`fault_signals`)."""
    out = Fault.NONE
    for flag, name in FAULT_SIGNALS.items():
        if values.get(name, 0) > 0.5:
            out |= flag
    return out

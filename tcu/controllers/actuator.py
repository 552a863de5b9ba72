"""The TCU's prediction of its apply circuit: commanded pressure -> dead time -> first-order lag.

The observers of the thesis' designs assume the commanded clutch torque acts at once; with a 20 ms lag
and a few ms of dead time it does not, and an observer fed the command attributes the difference to the
disturbance.  Fed the *predicted* applied pressure instead, its estimate is the disturbance the plant
really sees.  Pure object; the nominal values are the TCU's calibration
(:class:`~tcc_shared.physics.params.ActuatorParams`).
"""

from __future__ import annotations

import math
from collections import deque

from tcc_shared.physics.params import ActuatorParams


class ActuatorModel:
    """``p_pred = lag(delay(p_cmd))``, discretised exactly for a held command; ``step`` takes dt (s)."""

    __slots__ = ("_a", "_dt", "_line", "params", "pressure", "tick")

    def __init__(self, params: ActuatorParams, tick: float = 1e-3) -> None:
        self.params = params
        self.tick = tick
        self.pressure = 0.0
        self._line: deque[float] = deque()
        self._dt = math.nan
        self._a = 0.0

    def reset(self, pressure: float) -> None:
        """Start in steady state at ``pressure`` Pa."""
        self.pressure = pressure
        self._line = deque([pressure] * max(0, round(self.params.delay / self.tick)))

    def step(self, command: float, dt: float) -> float:
        """Predicted apply pressure (Pa) after ``dt`` s with ``command`` Pa held."""
        line = self._line
        if line:
            line.append(command)
            command = line.popleft()
        if dt != self._dt:  # the lag's coefficient, computed again only when dt changes
            self._a = math.exp(-dt / self.params.time_constant)
            self._dt = dt
        a = self._a
        self.pressure = a * self.pressure + (1.0 - a) * command
        return self.pressure


class ActuatorLead:
    """Lead ``(tau s + 1) / (alpha tau s + 1)`` = ``1/alpha - (1/alpha - 1) / (alpha tau s + 1)`` on the
    torque request: cancels the apply circuit's lag pole ``tau`` up to ``1/(alpha tau)``, where the gain
    levels off at ``1/alpha`` so speed noise is not amplified without bound.  Unity at steady state."""

    __slots__ = ("_a", "_dt", "alpha", "tau", "y")

    def __init__(self, tau: float, alpha: float) -> None:
        self.tau = tau
        self.alpha = alpha
        self.y = 0.0
        self._dt = math.nan
        self._a = 0.0

    def reset(self, u: float) -> None:
        """Steady state for a constant request ``u``."""
        self.y = u

    def step(self, u: float, dt: float) -> float:
        if dt != self._dt:
            self._a = math.exp(-dt / (self.alpha * self.tau))
            self._dt = dt
        a = self._a
        self.y = a * self.y + (1.0 - a) * u  # the low-pass part, exact for a held input
        return u / self.alpha - (1.0 / self.alpha - 1.0) * self.y

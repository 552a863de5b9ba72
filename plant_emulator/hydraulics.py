"""Clutch apply hydraulics: command -> transport delay -> first-order lag -> [0, p_max].

Values (chosen, see README): a variable-force solenoid feeding the lock-up piston responds with a
dominant time constant of the order of 20 ms and a dead time of a few ms (solenoid armature + valve
spool + line fill).  Defaults: ``tau = 20 ms``, ``delay = 5 ms``.  Both are deliberately *not* in the
TCU's design model -- the thesis' controllers assume the clutch torque acts at once.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from tcc_shared.physics.params import _param, _Validated


@dataclass(frozen=True)
class HydraulicParams(_Validated):
    time_constant: float = _param(0.020, "s", "VFS + apply chamber, order of 20 ms")
    delay: float = _param(0.005, "s", "solenoid + spool dead time", positive=False)
    p_max: float = _param(15.0e5, "Pa", "722.6 system maximum")


class Hydraulics:
    """Pure object; :meth:`step` advances by ``dt`` with the command held."""

    def __init__(self, params: HydraulicParams, tick: float) -> None:
        self.params = params
        self.tick = tick
        self._n_delay = max(0, round(params.delay / tick))
        self._dt = math.nan
        self._a = 0.0
        self.reset()

    def reset(self, pressure: float = 0.0) -> None:
        self.pressure = pressure
        self._line: deque[float] = deque([pressure] * self._n_delay)

    def step(self, command: float, dt: float) -> float:
        """Advance by ``dt`` s with ``command`` Pa; return the clutch apply pressure, Pa."""
        if not math.isfinite(command):
            command = 0.0
        command = min(max(command, 0.0), self.params.p_max)
        if self._n_delay:
            self._line.append(command)
            command = self._line.popleft()
        if dt != self._dt:  # the lag's coefficient, computed again only when dt changes
            self._a = math.exp(-dt / self.params.time_constant)
            self._dt = dt
        a = self._a
        self.pressure = a * self.pressure + (1.0 - a) * command
        return self.pressure

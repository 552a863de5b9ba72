"""One output stage for every controller: clutch torque -> apply pressure by inverting (2.5),
saturation to [0, p_max], a rate limit, and the saturation sign fed back for anti-windup.

(2.5) ``T = mu n r (A p - F_s) tanh(slip/alpha)``.  The TCU inverts the *capacity*
``mu n r (A p - F_s)`` and does not divide by ``tanh``: near zero slip that division would command
full pressure and lock the clutch -- exactly what slip control must avoid.

Below the stroke pressure.  The nominal stroke (kiss) pressure ``F_s / A`` is a calibration, and a
return spring's preload and a piston's area vary from part to part.  If the real kiss point is lower,
the nominal stroke pressure already carries torque, and a stage floored there cannot take it away: the
clutch on that floor drags the slip through zero (lock-up) while the controllers ask for less torque (a
30 %-mismatched plant of the thesis scenario has its kiss point at 40 kPa against 50 kPa nominal).  So a
negative torque request extends the inverse linearly below ``F_s / A``, down to
``(1 - stroke_tolerance) F_s / A``: on the nominal clutch that band carries no torque (the capacity fed
back to the controller is 0 there, so the observers see what the nominal clutch does), on a clutch with
a lower kiss point it is the authority the controller needs.  The floor keeps the piston stroked, so
the next apply has no fill dead time.

Only in drive (slip >= 0).  With negative slip (coast: the turbine drives the engine) the clutch torque
of (2.5) changes sign with ``tanh``, and less capacity no longer raises the slip, it deepens the coast.
There the floor stays at the nominal kiss point: the band would take away the clutch's drag that pulls
an engine running below the turbine back up, and the slip error would grow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tcc_shared.errors import ConfigError
from tcc_shared.physics.params import ClutchParams


@dataclass(frozen=True)
class StageOutput:
    pressure: float
    """Commanded apply pressure, Pa, always finite and within [0, p_max]."""
    applied_torque: float
    """Clutch torque capacity the commanded pressure gives, N·m."""
    saturation: int
    """+1 clamped from above (p_max or rising rate), -1 from below (floor or falling rate), 0 none."""
    limit: int
    """+1 at p_max, -1 at the floor, 0 otherwise: the position limits alone (rate limiting excluded)."""
    nonfinite: bool
    """The request was NaN/inf: the output went to 0 Pa."""


def line_torque(pressure: float, torque_per_pa: float, kiss_pa: float, nominal_kiss_pa: float) -> float:
    """The clutch line's torque (2.5) ``T = k (p - p_kiss)`` at ``pressure`` Pa, N·m (tanh = 1).

    Zero below the kiss point ``kiss_pa``; when a learned apparent kiss point lies above the nominal one
    ``nominal_kiss_pa``, linear down to the nominal one and constant (negative) below it.  Such a kiss
    point carries the torque balance's additive errors (:mod:`tcu.controllers.adaptation`): at a light
    load the clutch runs below it with its piston stroked and its torque still following the pressure, and
    a line flat there would hide the pressure's effect from the disturbance observers and the residual."""
    floor = nominal_kiss_pa if kiss_pa > nominal_kiss_pa else kiss_pa
    return ((pressure if pressure > floor else floor) - kiss_pa) * torque_per_pa


class OutputStage:
    """Pure object; ``step(torque_request, dt)``."""

    def __init__(
        self,
        clutch: ClutchParams,
        rate_limit: float = 100e5,
        p_max: float | None = None,
        stroke_tolerance: float = 0.25,
    ) -> None:
        if not (math.isfinite(rate_limit) and rate_limit > 0):
            raise ConfigError(f"output stage rate limit must be > 0 Pa/s, got {rate_limit!r}")
        if not (math.isfinite(stroke_tolerance) and 0.0 <= stroke_tolerance < 1.0):
            raise ConfigError(f"output stage stroke tolerance must be in [0, 1), got {stroke_tolerance!r}")
        self.clutch = clutch
        self.rate_limit = rate_limit
        self.p_max = clutch.p_max if p_max is None else p_max
        self.stroke_tolerance = stroke_tolerance
        self.nominal_gain = clutch.torque_per_newton * clutch.piston_area
        """N·m per Pa above the kiss point, from the nominal clutch."""
        self.nominal_stroke = clutch.spring_force / clutch.piston_area
        """Nominal stroke (kiss) pressure ``F_s / A``, Pa."""
        self.p_floor = (1.0 - self.stroke_tolerance) * self.nominal_stroke
        """Lowest pressure in slip control, Pa: the nominal kiss point less its part-to-part tolerance."""
        self.calibrate(self.nominal_gain, self.nominal_stroke)
        self.pressure = 0.0

    @property
    def torque_per_pa(self) -> float:
        """Clutch torque per Pa above the kiss point in use, N·m/Pa."""
        return self._k

    def calibrate(self, torque_per_pa: float, kiss_pa: float) -> None:
        """Use a (learned) clutch calibration: ``T = torque_per_pa (p - kiss_pa)``.

        The floors stay the nominal design's: a learned kiss pressure is an apparent one that also carries
        the additive torque errors at the operating point (:mod:`tcu.controllers.adaptation`), not where
        the piston strokes."""
        self._k = torque_per_pa
        self.p_stroke = kiss_pa
        """Stroke (kiss) pressure of the torque-pressure line in use, Pa."""

    def reset(self, pressure: float = 0.0) -> None:
        self.pressure = min(max(pressure, 0.0), self.p_max) if math.isfinite(pressure) else 0.0

    def torque_to_pressure(self, torque: float) -> float:
        """Inverse capacity of (2.5), Pa, extended linearly below ``p_stroke`` for torque < 0 (the caller
        floors it at ``p_floor``)."""
        return self.p_stroke + torque / self._k

    def capacity(self, pressure: float) -> float:
        """The line's torque of (2.5) at ``pressure`` Pa, N·m (tanh = 1): the inverse of
        :meth:`torque_to_pressure`, what the controller's model is told the clutch applies
        (:func:`line_torque`)."""
        return line_torque(pressure, self._k, self.p_stroke, self.nominal_stroke)

    def step(self, torque_request: float, dt: float, drive: bool = True) -> StageOutput:
        """Pressure for ``torque_request`` N·m after ``dt`` s; ``drive`` (slip >= 0) opens the band below
        the nominal kiss point."""
        if not math.isfinite(torque_request) or not math.isfinite(dt):
            self.pressure = 0.0
            return StageOutput(0.0, 0.0, -1, -1, True)
        target = self.torque_to_pressure(torque_request)
        return self.ramp_to(target, self.rate_limit, dt, floor=self.p_floor if drive else self.nominal_stroke)

    def ramp_to(self, target: float, rate: float, dt: float, floor: float = 0.0) -> StageOutput:
        """Move the pressure towards ``target`` Pa at most ``rate`` Pa/s, within [0, p_max]."""
        if not (math.isfinite(target) and math.isfinite(rate) and math.isfinite(dt)):
            self.pressure = 0.0
            return StageOutput(0.0, 0.0, -1, -1, True)
        sat = 0
        lo = min(max(floor, 0.0), self.p_max)
        if target > self.p_max:
            target, sat = self.p_max, 1
        elif target < lo:
            target, sat = lo, -1
        limit = sat
        step = max(rate, 0.0) * max(dt, 0.0)
        if target > self.pressure + step:
            target, sat, limit = self.pressure + step, 1, 0
        elif target < self.pressure - step:
            target, sat, limit = self.pressure - step, -1, 0
        self.pressure = min(max(target, 0.0), self.p_max)
        return StageOutput(self.pressure, self.capacity(self.pressure), sat, limit, False)

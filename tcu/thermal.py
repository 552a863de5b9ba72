"""Clutch thermal protection: the heat a slipping lock-up clutch takes, and when the TCU must stop.

A slipping clutch turns ``P = T_c |omega_p - omega_t|`` into heat at its friction faces: 40 RPM of slip
at 100 N·m is 420 W, which the oil flow through the converter carries away; a clutch that cannot hold
the engine (its capacity exceeded at full pressure, a weak or worn clutch, a wrong calibration) slips at
hundreds of RPM and takes tens of kW -- it glazes or burns in seconds.  No controller fault or sensor
fault explains that, so the TCU estimates it from what it knows (the torque its clutch line gives at the
commanded pressure, the measured slip) with a one-node thermal model of the friction interface,

    C d(theta)/dt = P - theta / R,

``theta`` the temperature rise over the oil (K), ``C`` the heat capacity taking the heat (J/K), ``R`` the
thermal resistance to the oil (K/W); and opens the clutch while ``theta`` is above ``limit_k``, until it
has cooled below ``reset_k`` (hysteresis), as production TCUs protect the lock-up clutch.

The defaults are a bench calibration of the kind a clutch supplier gives, not the emulator's (it models
no temperature): 600 J/K (about 1.3 kg of steel plate and piston), 0.05 K/W (2 kW continuous for a
100 K rise, a 30 s time constant), open at 120 K, allow again below 80 K.  Continuous slip control
(hundreds of W) stays far below the limit; 10 kW reaches it in about 8 s, 30 kW in under 5 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tcc_shared.errors import ConfigError


@dataclass(frozen=True)
class ThermalConfig:
    """Thermal model and protection thresholds (see the module doc); SI units."""

    heat_capacity: float = 600.0
    """J/K."""
    resistance: float = 0.05
    """K/W, friction interface to oil."""
    limit_k: float = 120.0
    """K above the oil: the clutch opens."""
    reset_k: float = 80.0
    """K above the oil: slip control may start again."""

    def __post_init__(self) -> None:
        for name in ("heat_capacity", "resistance", "limit_k", "reset_k"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"clutch thermal model: {name} must be a finite positive number, got {v!r}")
        if self.reset_k >= self.limit_k:
            raise ConfigError("clutch thermal model: reset_k must be below limit_k")


class ClutchThermalModel:
    """Pure object: ``step(torque, slip, dt)`` once per tick, ``reset()`` at power-up.

    ``torque`` N·m the clutch carries (the TCU's estimate), ``slip`` rad/s, ``dt`` s.  Non-finite inputs
    count as no power (the sensor checks deal with them); the state never becomes non-finite."""

    def __init__(self, config: ThermalConfig | None = None) -> None:
        self.config = config or ThermalConfig()
        cfg = self.config
        self._tau = cfg.heat_capacity * cfg.resistance
        self._r, self._limit, self._reset = cfg.resistance, cfg.limit_k, cfg.reset_k
        self._dt = math.nan
        self._a = 1.0
        self.reset()

    def reset(self) -> None:
        self.temperature_rise = 0.0
        """theta, K above the oil."""
        self.energy = 0.0
        """Heat taken since the reset, J."""
        self.overloaded = False
        """Above ``limit_k`` and not yet cooled below ``reset_k``."""
        self.overloads = 0
        """Entries into the overloaded state since the reset."""

    def step(self, torque: float, slip: float, dt: float) -> bool:
        """Advance by ``dt``; returns :attr:`overloaded`."""
        p = abs(torque * slip)
        if dt != self._dt:  # exact for P held over the step: theta -> P R with time constant R C
            if not (math.isfinite(dt) and dt > 0):
                return self.overloaded
            self._dt, self._a = dt, math.exp(-dt / self._tau)
        if not math.isfinite(p):
            p = 0.0
        steady = p * self._r
        theta = self.temperature_rise = steady + (self.temperature_rise - steady) * self._a
        self.energy += p * dt
        if self.overloaded:
            if theta < self._reset:
                self.overloaded = False
        elif theta > self._limit:
            self.overloaded = True
            self.overloads += 1
        return self.overloaded

"""Engine-order notch on the measured speeds: keep the slip loop from answering the engine's firing.

The firing pulses put a line into both measured speeds at the firing frequency
``f = n omega_p / (2 pi)`` (``n`` firings per crank revolution: cylinders / 2 for a four-stroke).  No
clutch pressure can cancel it -- cancelling it would hand the pulses to the driveline, the opposite of
isolation -- so the loop's answer to it only adds to it where the loop's sensitivity ``|S| = 1/|1 + L|``
exceeds 1.  Every design has its phase crossover just above the driveline's torsional mode, so ``|S|``
peaks near 22 Hz (:func:`tcc_tools.margins.sensitivity`), where a four-cylinder engine fires at ~650 RPM.

A notch lags below its centre: centred on that peak it lowers it, centred higher it pushes the peak down
in frequency and raises it.  So it acts at full depth up to ``full_depth_hz`` of firing frequency and
fades out to ``max_hz``; above, the speeds pass bit for bit and the loop is the one designed.  Below
``min_hz`` (an engine stalling or cranking) it is off too: a notch near the crossover would take its
phase.  The measured case for the band is in the README ("The engine's firing, at low engine speed").
"""

from __future__ import annotations

import math

from tcc_shared.errors import ConfigError


class _Biquad:
    """Notch ``(s^2 + w0^2) / (s^2 + (w0/Q) s + w0^2)``, bilinear with pre-warping at ``w0``; direct form
    I, so a constant input passes exactly whatever the coefficients were (unit DC gain at every
    ``w0``) and a moving ``w0`` needs no state conversion."""

    __slots__ = ("q", "x1", "x2", "y1", "y2")

    def __init__(self, q: float) -> None:
        self.q = q
        self.x1 = self.x2 = self.y1 = self.y2 = 0.0

    def reset(self, x: float) -> None:
        self.x1 = self.x2 = self.y1 = self.y2 = x

    def step(self, x: float, k: float) -> float:
        """One sample with ``k = tan(w0 dt / 2)``."""
        kk = k * k
        n = 1.0 / (1.0 + k / self.q + kk)
        b0 = (1.0 + kk) * n
        a1 = 2.0 * (kk - 1.0) * n  # = b1
        a2 = (1.0 - k / self.q + kk) * n
        y = b0 * (x + self.x2) + a1 * (self.x1 - self.y1) - a2 * self.y2
        self.x2, self.x1, self.y2, self.y1 = self.x1, x, self.y1, y
        return y


class FiringNotch:
    """Notch at the firing frequency on the pump and turbine speeds, its depth scheduled by that frequency.

    Parameters
    ----------
    firings_per_rev
        Firings per crank revolution of the engine the TCU is calibrated for (4 cylinders: 2), -.
    q
        Quality factor of the notch: its -3 dB width is ``f / q``, wide enough for the firing
        frequency's spread within a cycle and for the speed estimate's lag.
    full_depth_hz, max_hz
        Full depth up to ``full_depth_hz``, none from ``max_hz`` on (Hz of firing frequency).
    min_hz
        Off below this firing frequency, Hz.
    speed_tau
        s, low-pass of the measured pump speed the notch frequency is taken from (the speed itself
        carries the firing ripple).

    Pure object: ``reset(omega_p, omega_t)``, ``step(omega_p, omega_t, dt)`` with speeds in rad/s.
    """

    def __init__(
        self,
        firings_per_rev: float = 2.0,
        q: float = 1.0,
        full_depth_hz: float = 24.0,
        max_hz: float = 28.0,
        min_hz: float = 10.0,
        speed_tau: float = 0.02,
    ) -> None:
        values = (firings_per_rev, q, full_depth_hz, max_hz, min_hz, speed_tau)
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ConfigError(f"firing notch: every parameter must be a finite positive number, got {values}")
        if not min_hz < full_depth_hz <= max_hz:
            raise ConfigError("firing notch: need min_hz < full_depth_hz <= max_hz")
        self.firings_per_rev = firings_per_rev
        self.full_depth_hz = full_depth_hz
        self.max_hz = max_hz
        self.min_hz = min_hz
        self.speed_tau = speed_tau
        to_speed = 2.0 * math.pi / firings_per_rev  # rad/s of engine speed per Hz of firing frequency
        self._band = (min_hz * to_speed, max_hz * to_speed)
        """The engine speeds (rad/s) between which the notch acts: one comparison per tick outside it."""
        self._active = False
        self._pump = _Biquad(q)
        self._turbine = _Biquad(q)
        self.engine_speed = 0.0
        """Low-passed measured pump speed, rad/s."""
        self.depth = 0.0
        """Depth of the last step: 0 (speeds passed unchanged) .. 1 (full notch)."""

    def reset(self, omega_p: float, omega_t: float) -> None:
        self.engine_speed = omega_p
        self._pump.reset(omega_p)
        self._turbine.reset(omega_t)
        self.depth = 0.0
        self._active = False

    def step(self, omega_p: float, omega_t: float, dt: float) -> tuple[float, float]:
        """Filtered ``(omega_p, omega_t)``, rad/s; the inputs themselves where the depth is 0."""
        speed = self.engine_speed = self.engine_speed + (omega_p - self.engine_speed) * min(dt / self.speed_tau, 1.0)
        lo, hi = self._band
        if not lo <= speed < hi:
            self._active = False
            self.depth = 0.0
            return omega_p, omega_t
        f = self.firings_per_rev * speed / (2.0 * math.pi)  # Hz
        w0dt = 2.0 * math.pi * f * dt
        if w0dt >= 0.9 * math.pi:  # beyond what the sampled speeds carry
            self._active = False
            self.depth = 0.0
            return omega_p, omega_t
        if not self._active:  # entering the band: start from steady state at this sample (depth ~0 here)
            self._pump.reset(omega_p)
            self._turbine.reset(omega_t)
            self._active = True
        k = math.tan(0.5 * w0dt)
        yp = self._pump.step(omega_p, k)
        yt = self._turbine.step(omega_t, k)
        g = 1.0 if f <= self.full_depth_hz else (self.max_hz - f) / (self.max_hz - self.full_depth_hz)
        self.depth = g
        return omega_p + g * (yp - omega_p), omega_t + g * (yt - omega_t)

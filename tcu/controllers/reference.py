"""Signals broadcast as staircases, and the tester's slip target led by the loop's lag.

A signal sent once per cycle reaches the TCU as a staircase.  :class:`StaircaseSlope` gives its slope
from its last two values: ENGINE_TORQUE's latency lead (:class:`tcu.controllers.slip.SlipController`)
and the reference lead below both extrapolate with it.

The thesis' designs follow a constant reference without error and a ramp with a constant lag: a loop
whose slip responds like ``1 / (tau s + 1)`` trails a ramp ``r' t`` by ``tau r'``.  Ahead of the 40 ->
25 RPM ramp of the thesis profile every controller trails by 1-2 RPM.  A two-degree-of-freedom
reference feed-forward, ``r_ff = r + tau r'`` (the reference model of (4.9)-(4.11) sees the led
target), takes that lag out where ``tau`` is right.  The lag the nominal model predicts
(:func:`tcu.controllers.slip.nominal_ramp_lag`) is a prior only: the converter's real slope against
slip (1.1-6.5 N·m per rad/s in the TCU's K-factor map at 1000-3200 RPM, against the fixed-flow design
model's 0.33 on the pump speed) and the plant's actuator
set the lag the loop shows, so :class:`ReferenceLead` learns it from the error the loop leaves while a
ramp is held, bounded, and the learned value is stored with the clutch calibration.

Pure objects: ``step`` takes dt.
"""

from __future__ import annotations

import math

from tcc_shared.units import RAD_S_PER_RPM
from tcu.controllers.adaptation import MAX_REFERENCE_LAG


class StaircaseSlope:
    """Slope of a signal that arrives one value per ``cycle`` s: the difference of its last two values
    over the time between them, held for at most 1.5 cycles (then the signal is steady: slope 0).

    With ``consecutive`` a change counts as part of a ramp only if the value before it was itself no
    older than 1.5 cycles: a single step after a hold gives slope 0 instead of its height over the hold.
    Without it (ENGINE_TORQUE's lead) any change gives a slope.
    """

    __slots__ = ("_dt", "age", "consecutive", "cycle", "sample", "slope")

    def __init__(self, cycle: float, consecutive: bool = False) -> None:
        self.cycle = cycle
        """s, the signal's cycle time (the DBC's)."""
        self.consecutive = consecutive
        self.reset()

    def reset(self) -> None:
        self.sample = math.nan
        """The value in force."""
        self.slope = 0.0
        """Units of the signal per s."""
        self.age = 0.0
        """s since the value in force arrived, at this tick (what an extrapolation adds)."""
        self._dt = 0.0

    def step(self, value: float, dt: float) -> float:
        """Take this tick's value (finite) and return the slope in force; :attr:`age` is then the value's
        age at this tick (the ``dt`` counts from the next tick on)."""
        self.age += self._dt
        self._dt = dt
        hold = 1.5 * self.cycle
        if value != self.sample:
            if self.sample == self.sample and self.age > 0.0 and (self.age <= hold or not self.consecutive):
                self.slope = (value - self.sample) / self.age
            else:
                self.slope = 0.0
            self.sample, self.age = value, 0.0
        if self.age > hold:
            self.slope = 0.0  # no new value for 1.5 cycles: the signal is steady
        return self.slope


class ReferenceLead:
    """``r_ff = r + lag r'``: the tester's target ``r`` (a staircase, one value per ``cycle``) led by the
    slip loop's lag, learned online.

    While a ramp is held (two or more consecutive changes, at least :attr:`MIN_RATE`) for
    :attr:`SETTLE` s and the shell allows learning, the lag follows the error the loop leaves,

        lag' = -(e_f / r') / learning_time,       e_f = LP(slip - r) at :attr:`ERROR_POLE`,

    since at a held ramp ``e = -(tau - lag) r'``: the update is the lag still missing, integrated over
    ``learning_time`` (a few loop lags, so the learning loop stays slower than the slip loop it
    measures), bounded to ``0 .. MAX_LAG``.  A single step of the target (no ramp) gets no lead.  The
    learned lag survives :meth:`reset` (the next engagement) and is stored with the clutch calibration.
    """

    MIN_RATE = 3.0 * RAD_S_PER_RPM
    """rad/s^2 (3 RPM/s): slower ramps leave an error too small against the firing ripple to learn from."""
    SETTLE = 0.15
    """s of a held ramp before learning: the loop's own transient into the ramp (about two lags) first."""
    ERROR_POLE = 2.0 * math.pi * 2.0
    """rad/s: the slip error is low-passed at 2 Hz, well below the 40-50 Hz firing ripple."""
    MAX_LAG = MAX_REFERENCE_LAG
    """s (0.3): four times the nominal loop's lag; a fit beyond it is a disturbance, not the loop."""

    __slots__ = ("_error", "_ramp_time", "lag", "learning_time", "prior", "staircase")

    def __init__(self, prior: float, cycle: float = 0.1, learning_time: float = 0.2, lag: float | None = None) -> None:
        self.prior = min(max(prior, 0.0), self.MAX_LAG)
        """s, the nominal closed loop's lag (the design's prediction)."""
        self.learning_time = learning_time
        """s (0: no learning: the lag stays where it started)."""
        self.lag = self.prior if lag is None else min(max(lag, 0.0), self.MAX_LAG)
        """s, the lag in use: the prior, a stored one, or what was learned since."""
        self.staircase = StaircaseSlope(cycle, consecutive=True)
        self._error = 0.0
        self._ramp_time = 0.0

    def reset(self) -> None:
        """A new engagement: the target's history and the error filter restart; the learned lag stays."""
        self.staircase.reset()
        self._error = 0.0
        self._ramp_time = 0.0

    def step(self, target: float, slip: float, dt: float, learn: bool) -> float:
        """The lead ``lag r'`` to add to the target (rad/s) at this tick: ``target`` is the tester's
        (rad/s, finite), ``slip`` the measured one (rad/s), ``learn`` whether the shell allows learning
        (SLIP after its entry ramp, no fault, not saturated)."""
        rate = self.staircase.step(target, dt)
        a = self.ERROR_POLE * dt
        self._error += a / (1.0 + a) * ((slip - target) - self._error)
        if rate == 0.0:
            self._ramp_time = 0.0
            return 0.0
        self._ramp_time += dt
        if (
            learn
            and self.learning_time > 0.0
            and self._ramp_time > self.SETTLE
            and abs(rate) >= self.MIN_RATE
            and math.isfinite(self._error)
        ):
            lag = self.lag - dt / self.learning_time * self._error / rate
            self.lag = min(max(lag, 0.0), self.MAX_LAG)
        return rate * self.lag

"""The clutch pressure in each mode and the controller hand-over from ENGAGING to SLIP: when to hand
over, the controller's reference after it, and when the clutch adaptation may learn.  Pure -- speeds,
times and dt come in (rad/s, s); the pressure is the output stage's (Pa).

No state change makes a pressure step: OPEN and FAIL_SAFE ramp down, ENGAGING ramps up from the present
pressure and hands over before the slip reaches its target, and SLIP starts its controller bumplessly
from the pressure in force with a reference that ramps from the slip at hand-over to the tester's target.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from tcc_shared.units import RPM_PER_RAD_S
from tcu.controllers.estimators import FirstOrderFilter
from tcu.faults import Fault

if TYPE_CHECKING:
    from tcu.config import TcuConfig
    from tcu.controllers.slip import SlipController

_NOT_TORQUE = ~Fault.ENGINE_TORQUE_INVALID


class Handover:
    """The actions of :class:`tcu.modes.Action` on one ``controller`` and its output stage, with the
    ``entry_*``, ``learn_*`` and ramp-rate fields of ``config``."""

    FILTER_POLE = 2 * math.pi * 10.0
    """rad/s: the slip and its rate are low-passed at 10 Hz while engaging, below the 40-50 Hz firing ripple."""

    def __init__(self, config: TcuConfig, controller: SlipController) -> None:
        self.config = config
        self.controller = controller
        self.reset()

    def reset(self) -> None:
        self._slip = FirstOrderFilter(self.FILTER_POLE)
        self._rate = FirstOrderFilter(self.FILTER_POLE)
        self._primed = False
        self.target: float | None = None
        """The entry reference while it ramps (rad/s); None once it has reached the tester's target."""
        self.since = math.inf
        """When SLIP was entered, s."""

    def release(self, dt: float) -> None:
        """RELEASE / TRIP: ramp the pressure to zero at ``release_rate``."""
        self.controller.stage.ramp_to(0.0, self.config.release_rate, dt)

    def start(self, dt: float) -> None:
        """START: ramp to the stroke pressure; the hand-over prediction starts from the next slip."""
        self._primed = False
        stage = self.controller.stage
        stage.ramp_to(max(stage.pressure, stage.p_stroke), self.config.release_rate, dt)

    def engage(self, now: float, dt: float, omega_p: float, omega_t: float, target: float, torque: float) -> bool:
        """ENGAGE: ramp the pressure up at ``engage_rate``; True when it hands over to SLIP (the predicted
        slip below ``target + entry_margin``, or the pressure at ``entry_pressure_max``): the controller
        then starts bumplessly and its reference ramps from the slip at hand-over."""
        cfg = self.config
        stage = self.controller.stage
        stage.ramp_to(cfg.entry_pressure_max, cfg.engage_rate, dt, floor=stage.p_stroke)
        slip = omega_p - omega_t
        predicted = self.predicted(slip, dt)
        if predicted < target + cfg.entry_margin or stage.pressure >= cfg.entry_pressure_max - 1.0:
            self.since = now
            self.target = slip
            self.controller.reset(omega_p, omega_t, stage.pressure, torque)
            if self.controller.reference_lead is not None:
                self.controller.reference_lead.reset()
            return True
        return False

    def control(
        self,
        now: float,
        dt: float,
        omega_p: float,
        omega_t: float,
        target: float,
        torque: float,
        faults: Fault,
        plausible: bool = True,
    ) -> Fault:
        """CONTROL: one controller step towards the reference; returns the controller's faults.  Without
        ``plausible`` (the model residual is not quiet) the adaptation does not learn.  Once the entry ramp
        is done the tester's target is led by the loop's lag while it ramps (the controller's
        ``reference_lead``), which learns while nothing but an invalid engine torque is faulted and the
        output was not saturated."""
        ctrl = self.controller
        slip = omega_p - omega_t
        reference = self.reference(target, dt)
        lead = ctrl.reference_lead
        if lead is not None:
            entered = self.target is None
            learn_lag = entered and plausible and not faults & _NOT_TORQUE and not ctrl.record.saturation
            ahead = lead.step(target, slip, dt, learn_lag)
            if entered:
                reference += ahead
        learn = plausible and self.may_learn(now, slip, target, faults)
        return ctrl.step(omega_p, omega_t, reference, torque, dt, learn).faults

    def predicted(self, slip: float, dt: float) -> float:
        """Slip ``entry_lead`` s ahead, from the low-passed slip and its low-passed rate (rad/s)."""
        lp, rate = self._slip, self._rate
        p = self.FILTER_POLE
        if not self._primed:
            lp.reset(p * slip)
            rate.reset(0.0)
            self._primed = True
        prev = lp.y
        lp.step(p * slip, dt)
        rate.step(p * (lp.y - prev) / dt, dt)
        return lp.y + rate.y * self.config.entry_lead

    def reference(self, target: float, dt: float) -> float:
        """The controller's slip target (rad/s): the entry ramp from the slip at hand-over, then the tester's."""
        ramp = self.target
        if ramp is None:
            return target
        step = self.config.entry_target_rate * dt
        ramp = max(target, ramp - step) if ramp > target else min(target, ramp + step)
        self.target = None if ramp == target else ramp
        return ramp

    def may_learn(self, now: float, slip: float, target: float, faults: Fault) -> bool:
        """Whether the adaptation learns: ``learn_after`` s into SLIP, the entry ramp done, no fault but an
        invalid engine torque, and the slip within ``learn_band_rpm`` of the ``target``."""
        cfg = self.config
        return (
            now - self.since >= cfg.learn_after
            and self.target is None
            and not faults & _NOT_TORQUE
            and abs(slip - target) * RPM_PER_RAD_S < cfg.learn_band_rpm
        )

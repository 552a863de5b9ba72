"""A plugged-in slip controller: a PI whose bandwidth is scheduled on pump speed.

Select it anywhere a controller name is accepted::

    tcu --controller examples.gain_scheduled_pi:GainScheduledPi ...
    tcc-study run --controller examples.gain_scheduled_pi:GainScheduledPi --scenario cruise
    tcc-study sweep --controllers idobc,pi,examples.gain_scheduled_pi:GainScheduledPi --out /tmp/sweep

(run from the repository root, or register it in your distribution's ``pyproject.toml``::

    [project.entry-points."tcc_hil.controllers"]
    gs-pi = "examples.gain_scheduled_pi:GainScheduledPi"

and use ``gs-pi``).  The TCU wraps it in the same shell as its own controllers: output stage, actuator
model, clutch adaptation, and the fail-safe on a non-finite request or an exception.

:class:`BrokenPi` is a deliberately broken variant (wrong sign of the proportional gain) for the
example tests: it must fail them with a readable message.
"""

from __future__ import annotations

import math

import numpy as np

from tcc_shared.physics.converter import CapacityMap
from tcc_shared.physics.linear_model import SLIP_ROW
from tcu.controllers.registry import ControllerContext


class GainScheduledPi:
    """PI on slip with feed-forward of the engine torque, natural frequency scheduled on pump speed.

    The slip is treated as ``s' = -a s + g T_c`` (``g`` from the TCU's nominal linear model); the gains
    ``k_p = 2 zeta w_n - a``, ``k_i = w_n^2`` place the closed loop at ``s^2 + 2 zeta w_n s + w_n^2``.
    ``w_n`` goes linearly from ``wn_low`` at ``rpm_low`` to ``wn_high`` at ``rpm_high`` pump speed.
    The feed-forward is the clutch torque that balances the pump shaft at the target slip:
    ``T_e - T_pump(omega_p, omega_p - s*)``, from the nominal K-factor map.

    Parameters
    ----------
    context : ControllerContext
        The TCU's nominal model and tuning (given by the TCU when it builds the controller).
    """

    name = "gs-pi"
    code = 15  # TCU_STATUS.ActiveController: the generic plug-in code (0..3 are the built-ins')

    wn_low, wn_high = 7.0, 10.0  # rad/s
    rpm_low, rpm_high = 1000.0, 2500.0
    damping = 0.9
    sign = 1.0

    def __init__(self, context: ControllerContext) -> None:
        model = context.model
        self.g = float(SLIP_ROW @ model.B[:, 0])  # slip acceleration per N·m of clutch torque (< 0)
        self.a = float(-(SLIP_ROW @ model.A @ np.linalg.pinv(SLIP_ROW[None, :]))[0])
        self.capacity = CapacityMap(context.nominal.converter)
        self.feedforward = bool(context.config.feedforward)
        self.integral = 0.0

    def _gains(self, omega_p: float) -> tuple[float, float]:
        rpm = omega_p * 30.0 / math.pi
        f = min(max((rpm - self.rpm_low) / (self.rpm_high - self.rpm_low), 0.0), 1.0)
        wn = self.wn_low + f * (self.wn_high - self.wn_low)
        return max(2.0 * self.damping * wn - self.a, 0.1 * wn), wn * wn

    def _ff(self, omega_p: float, slip_target: float, engine_torque: float) -> float:
        if not self.feedforward:
            return 0.0
        return max(engine_torque - self.capacity.pump_torque(omega_p, omega_p - slip_target), 0.0)

    def reset(self, omega_p: float, omega_t: float, torque: float, engine_torque: float) -> None:
        """Bumpless: the integrator holds the torque in force less the feed-forward at the present slip."""
        _, ki = self._gains(omega_p)
        self.integral = (torque - self._ff(omega_p, omega_p - omega_t, engine_torque)) * self.g / ki

    def step(
        self,
        omega_p: float,
        omega_t: float,
        slip_target: float,
        engine_torque: float,
        dt: float,
        applied_torque: float,
        saturated: int,
    ) -> float:
        """One tick: clutch torque request, N·m."""
        kp, ki = self._gains(omega_p)
        err = slip_target - (omega_p - omega_t)
        increment = err * dt
        # conditional integration: hold while the increment would push further into the clamp
        if saturated and math.copysign(1.0, ki * increment / self.g) == saturated:
            increment = 0.0
        self.integral += increment
        u = (self.sign * kp * err + ki * self.integral) / self.g
        return u + self._ff(omega_p, slip_target, engine_torque)


class BrokenPi(GainScheduledPi):
    """Deliberately broken: the proportional gain has the wrong sign (positive feedback on slip)."""

    name = "broken-pi"
    sign = -8.0

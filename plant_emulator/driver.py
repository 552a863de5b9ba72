"""The driver both plants share: a slow speed-holding PI on the vehicle's speed.

The thesis holds the engine torque constant; a physical plant needs someone to ask for it.  This
driver holds the vehicle at the speed it started at, through the engine torque request, slowly
(``time_constant`` of seconds) so that it never acts in the slip loop's band.  Pure object.
"""

from __future__ import annotations


class SpeedHoldingDriver:
    """PI on vehicle speed (turbine-equivalent, rad/s) giving the engine torque request (N·m).

    With ``inertia`` J (the vehicle and turbine side, kg·m²) and ``time_constant`` tau (s) the gains are
    ``kp = 2 J / tau`` and ``ki = J / tau^2``: a critically damped speed loop with both poles at
    ``-1/tau``.
    """

    def __init__(self, inertia: float, time_constant: float) -> None:
        self.inertia = inertia
        self.time_constant = time_constant
        self.target = 0.0
        """Vehicle speed held, rad/s (turbine-equivalent)."""
        self.integral = 0.0
        """The integral term, N·m."""

    def reset(self, target: float, torque: float) -> None:
        """Hold ``target`` (rad/s), starting from the steady request ``torque`` (N·m)."""
        self.target = target
        self.integral = torque

    def step(self, omega_v: float, dt: float) -> float:
        """The torque request after ``dt`` s at vehicle speed ``omega_v`` (rad/s), N·m."""
        j, tau = self.inertia, self.time_constant
        err = self.target - omega_v
        self.integral += j / tau**2 * err * dt
        return self.integral + 2.0 * j / tau * err

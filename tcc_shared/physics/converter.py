"""Steady-state converter physics shared by the TCU (its calibration map) and the emulator: the fluid
torques of (2.1)-(2.4) with Hrovat's pressure loss, the steady operating point at fixed shaft speeds,
and the pump-capacity map a production TCU carries (pump torque = c(SR) omega_p^2).

The equations and the resolutions of the seed are documented in
:mod:`plant_emulator.torque_converter`; this module holds the algebra once so both sides use it.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import scipy.optimize

from tcc_shared.errors import ConfigError
from tcc_shared.physics.params import TorqueConverterParams
from tcc_shared.units import RPM_PER_RAD_S


class FluidModel:
    """Momentum-flux torques and the flow equation's right-hand side of (2.1)-(2.4)."""

    def __init__(self, tc: TorqueConverterParams) -> None:
        self.tc = tc
        self._tan = (math.tan(tc.a_pump), math.tan(tc.a_turbine), math.tan(tc.a_stator))
        self._tan_in = (math.tan(tc.b_pump), math.tan(tc.b_turbine), math.tan(tc.b_stator))
        self._sec2_sum = sum(1.0 / math.cos(a) ** 2 for a in (tc.a_pump, tc.a_turbine, tc.a_stator))
        rp, rt, rs = tc.r_pump, tc.r_turbine, tc.r_stator
        tp, tt, ts = self._tan
        bp, bt, bs = self._tan_in
        # the model is evaluated six times per simulated millisecond: its constant products once, here
        self._k = (
            tc.rho, 1.0 / tc.flow_area, rp * rp, rt * rt, rs * rs, rp * tp, rt * tt, rs * ts,
            ts - bp, tp - bt, tt - bs, 0.5 * tc.rho * tc.c_shock, 0.5 * tc.rho * tc.c_friction * self._sec2_sum,
            rp, rt, rs,
        )  # fmt: skip

    def fluid_torques(self, wp: float, wt: float, ws: float, q: float) -> tuple[float, float, float, float]:
        """Fluid torques on pump, turbine, stator (N·m) and the flow equation's right side (Pa)."""
        rho, inv_area, rp2, rt2, rs2, rtp, rtt, rts, dp, dt_, ds, k_shock, k_fric, rp, rt, rs = self._k
        v = q * inv_area
        mp = wp * rp2 + v * rtp  # angular momentum per unit mass leaving each element
        mt = wt * rt2 + v * rtt
        ms = ws * rs2 + v * rts
        rq = rho * q
        tau_p = -rq * (mp - ms)
        tau_t = -rq * (mt - mp)
        tau_s = -rq * (ms - mt)
        vp = rs * (ws - wp) + v * dp
        vt = rp * (wp - wt) + v * dt_
        vs = rt * (wt - ws) + v * ds
        p_loss = k_shock * (vp * vp + vt * vt + vs * vs) + k_fric * v * v
        f_q = (
            rho * (rp2 * (wp * wp - wt * wp) + rt2 * (wt * wt - ws * wt) + rs2 * (ws * ws - wp * ws))
            + rho * v * (wp * (rtp - rts) + wt * (rtt - rtp) + ws * (rts - rtt))
            - p_loss
        )
        return tau_p, tau_t, tau_s, f_q


@dataclass(frozen=True)
class SteadyPoint:
    """Steady operating point at fixed shaft speeds (a dynamometer test), SI."""

    omega_p: float
    omega_t: float
    omega_s: float
    q: float
    pump_torque: float
    turbine_torque: float
    stator_held: bool

    @property
    def speed_ratio(self) -> float:
        return self.omega_t / self.omega_p

    @property
    def torque_ratio(self) -> float:
        return self.turbine_torque / self.pump_torque


def steady_point(tc: TorqueConverterParams, omega_p: float, omega_t: float) -> SteadyPoint:
    """Steady flow and torques with both shafts held at the given speeds (clutch open).

    The stator either freewheels at the speed where its fluid torque vanishes, or -- if that speed would
    be negative -- is held at 0 by the one-way clutch.  The flow then solves ``Q' = 0`` in (2.9).
    """
    model = FluidModel(tc)
    v_tan_t, v_tan_s = math.tan(tc.a_turbine), math.tan(tc.a_stator)

    def stator_speed(q: float) -> float:
        v = q / tc.flow_area
        free = (omega_t * tc.r_turbine**2 + tc.r_turbine * v * v_tan_t - tc.r_stator * v * v_tan_s) / tc.r_stator**2
        return max(0.0, free)

    def residual(q: float) -> float:
        return model.fluid_torques(omega_p, omega_t, stator_speed(q), q)[3]

    lo, hi = 1e-9, 1.0
    if not residual(lo) > 0.0 > residual(hi):
        # the head at zero flow is not positive: no forward circulation at these speeds.  Happens for a
        # torus whose radii or angles are out of proportion (e.g. a stator radius far beyond the turbine's)
        raise ConfigError(
            f"converter has no steady forward flow at pump {omega_p * RPM_PER_RAD_S:.0f} RPM, turbine "
            f"{omega_t * RPM_PER_RAD_S:.0f} RPM: its geometry (radii, blade angles) is not a working converter"
        )
    q = float(scipy.optimize.brentq(residual, lo, hi, xtol=1e-12))
    ws = stator_speed(q)
    tau_p, tau_t, _tau_s, _ = model.fluid_torques(omega_p, omega_t, ws, q)
    return SteadyPoint(omega_p, omega_t, ws, q, -tau_p, tau_t, ws <= 0.0)


class CapacityMap:
    """Pump capacity ``T_p = c(SR) omega_p^2`` over speed ratio SR in [0, 0.999], from the nominal
    converter's steady points: what a production TCU stores as its K-factor calibration
    (``K = n / sqrt(T)``).  Linear interpolation; 0 torque at SR >= 1."""

    def __init__(self, tc: TorqueConverterParams, points: int = 60) -> None:
        ref = 1500.0 * math.pi / 30.0
        srs = [0.999 * (1.0 - (1.0 - i / (points - 1)) ** 2) for i in range(points)]  # dense near coupling
        self.sr = srs
        self.coeff = [steady_point(tc, ref, s * ref).pump_torque / ref**2 for s in srs]

    def pump_torque(self, omega_p: float, omega_t: float) -> float:
        """Fluid torque the pump absorbs at these speeds, N·m."""
        if omega_p <= 0.0:
            return 0.0
        sr = omega_t / omega_p
        if sr >= 1.0:
            return 0.0
        sr = max(sr, 0.0)
        i = min(max(bisect.bisect_right(self.sr, sr) - 1, 0), len(self.sr) - 2)
        s0, s1 = self.sr[i], self.sr[i + 1]
        c = self.coeff[i] + (self.coeff[i + 1] - self.coeff[i]) * min(max((sr - s0) / (s1 - s0), 0.0), 1.0)
        if sr > self.sr[-1]:
            c = self.coeff[-1] * (1.0 - sr) / (1.0 - self.sr[-1])
        return c * omega_p * omega_p

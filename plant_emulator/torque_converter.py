"""Nonlinear torque converter with lock-up clutch, (2.6)-(2.9) with (2.5) and the stator's one-way clutch.

States ``(omega_p, omega_t, omega_s, Q)``: pump, turbine, stator speed (rad/s) and torus flow (m^3/s).
The pump shaft carries the engine inertia and the turbine shaft the reflected vehicle inertia, so the
"pump" and "turbine" equations are those of the two shafts.

The four equations are Hrovat & Tobler's (1985) with the thesis' clutch term.  They are linear in the
derivatives: ``M [w_p', w_t', w_s', Q'] = f``, with the constant mass matrix

    M = [[J_p, 0, 0, rho S_p], [0, J_t, 0, rho S_t], [0, 0, I_s, rho S_s],
         [rho S_p, rho S_t, rho S_s, rho L_f / A]]

Resolutions of the seed (each decided, see design notes §2)
-----------------------------------------------------------
* **Clutch sign.**  (2.6) and (2.7) both *add* the clutch torque; physically it loads the pump and drives
  the turbine when ``omega_p > omega_t`` (as (2.14)-(2.15) then write), so it enters ``-T_c`` on the pump
  and ``+T_c`` on the turbine.  The apply force is floored at zero (a spring-returned piston cannot pull).
* **Stator one-way clutch.**  With ``T_s = 0`` the equations give large negative stator speeds below the
  coupling point.  A real stator sits on a one-way clutch: while the fluid pushes it backwards the clutch
  holds ``omega_s = 0`` (the stator equation is dropped; the reaction ``T_s >= 0`` follows from it); when
  the fluid torque turns positive the stator freewheels and all four states integrate.
* **P_L** (undefined in the thesis) is Hrovat's pressure loss, Pa::

      P_L = rho/2 [C_sh (v_p^2 + v_t^2 + v_s^2) + C_f V^2 (sec^2 a_p + sec^2 a_t + sec^2 a_s)],  V = Q/A

  with the shock velocities at each inlet (R_k: *exit* radius of element k; each inlet radius is the
  upstream element's exit radius; b_k: inlet angles, Adibi Asl 2014)::

      v_p = R_s (w_s - w_p) + V (tan a_s - tan b_p)
      v_t = R_p (w_p - w_t) + V (tan a_p - tan b_t)
      v_s = R_t (w_t - w_s) + V (tan a_t - tan b_s)

  ``C_f`` of Table 2.1 is the friction coefficient ``f``.

Integration (in :class:`plant_emulator.plant.Plant`, which adds the driveline states): classical RK4 at
``h = 1 ms`` (one step per control tick), subdivided when the clutch's
slip stiffness ``k = mu n r F / alpha (1/J_p + 1/J_t)`` would exceed ``h k <= 1.5`` (RK4's real-axis
stability limit is 2.78).  The flow mode has a time constant of ~8 ms at stall, the driveline mode is
near 18 Hz, and the plant evaluates the 40-50 Hz firing pulse at every RK4 stage angle, so 1 ms is
accurate as well as stable; a test compares it with a 0.05 ms reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_emulator.inputs import NO_INPUTS, PlantInputs
from tcc_shared.physics.converter import FluidModel, SteadyPoint, steady_point
from tcc_shared.physics.params import ClutchParams, TorqueConverterParams
from tcc_shared.units import RPM_PER_RAD_S

__all__ = ["ConverterOutputs", "ConverterState", "SteadyPoint", "TorqueConverter", "steady_point"]


@dataclass
class ConverterState:
    """Mutable plant state: speeds in rad/s, flow in m^3/s."""

    omega_p: float
    omega_t: float
    omega_s: float
    q: float

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.omega_p, self.omega_t, self.omega_s, self.q)


@dataclass(frozen=True)
class ConverterOutputs:
    """Torques at one evaluation, N·m (all signs as acting on the element)."""

    pump_fluid_torque: float
    turbine_fluid_torque: float
    stator_fluid_torque: float
    stator_reaction: float
    clutch_torque: float
    pressure_loss: float
    stator_held: bool


class TorqueConverter:
    """The nonlinear converter + lock-up clutch on a pump shaft of inertia ``j_pump`` and a turbine shaft
    of inertia ``j_turbine`` (kg m^2).  Pure object: :meth:`step` integrates with the dt given."""

    max_substep = 1.0e-3

    def __init__(
        self,
        converter: TorqueConverterParams,
        clutch: ClutchParams,
        j_pump: float,
        j_turbine: float,
    ) -> None:
        self.tc = converter
        self.clutch = clutch
        self.j_pump = j_pump
        self.j_turbine = j_turbine
        tc = converter
        rho = tc.rho
        m_full = np.array(
            [
                [j_pump, 0.0, 0.0, rho * tc.s_pump],
                [0.0, j_turbine, 0.0, rho * tc.s_turbine],
                [0.0, 0.0, tc.i_stator, rho * tc.s_stator],
                [rho * tc.s_pump, rho * tc.s_turbine, rho * tc.s_stator, rho * tc.fluid_length / tc.flow_area],
            ]
        )
        held = m_full[np.ix_([0, 1, 3], [0, 1, 3])]
        self._inv_free = tuple(tuple(float(v) for v in row) for row in np.linalg.inv(m_full))
        self._inv_held = tuple(tuple(float(v) for v in row) for row in np.linalg.inv(held))
        self.fluid = FluidModel(converter)
        self.fluid_torques = self.fluid.fluid_torques
        self._rho_s_stator = rho * tc.s_stator
        self.last = ConverterOutputs(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, True)
        self.inputs: PlantInputs = NO_INPUTS
        """Physical disturbances acting on the clutch this step (friction, kiss point)."""

    # -- physics -----------------------------------------------------------------------------------
    def clutch_torque(self, pressure: float, slip: float) -> float:
        """(2.5) ``mu n r (A p - F_s)^+ tanh(slip / alpha)``, N·m; ``pressure`` in Pa, slip in rad/s."""
        c = self.clutch
        inp = self.inputs
        if inp is NO_INPUTS:
            force = c.piston_area * pressure - c.spring_force
            if force <= 0.0:
                return 0.0
            return c.torque_per_newton * force * math.tanh(slip / c.alpha)
        force = c.piston_area * (pressure - inp.kiss_offset) - c.spring_force
        if force <= 0.0:
            return 0.0
        mu = inp.friction_factor(slip * RPM_PER_RAD_S)
        return c.torque_per_newton * mu * force * math.tanh(slip / c.alpha)

    def derivatives(
        self,
        x: tuple[float, float, float, float],
        t_engine: float,
        t_load: float,
        pressure: float,
        t_stator: float = 0.0,
        keep: bool = True,
    ) -> tuple[float, float, float, float]:
        """``(w_p', w_t', w_s', Q')`` for pump-shaft torque ``t_engine``, turbine load ``t_load`` and an
        external stator torque ``t_stator`` (N·m; used only to inject the thesis disturbance).  With
        ``keep`` the torques of this evaluation are kept in :attr:`last` (the integrator's inner stages
        skip that: it is a third of the call's cost)."""
        wp, wt, ws, q = x
        tau_p, tau_t, tau_s, f_q = self.fluid_torques(wp, wt, ws, q)
        tau_s += t_stator
        t_c = self.clutch_torque(pressure, wp - wt)
        fp = tau_p + t_engine - t_c
        ft = tau_t - t_load + t_c
        dwp, dwt, dws, dq, reaction, held = self._accelerations(ws, fp, ft, tau_s, f_q)
        if q <= 0.0 and dq < 0.0:
            # the torus flow is pinned at zero (the integrator allows no reverse circulation): Q' = 0 is
            # then a constraint, and without its rho S Q' reaction the shafts are uncoupled (with Q = 0
            # the fluid torques vanish too).  The unconstrained Q''s reaction, fed to the shafts while Q
            # is clamped, would run the freewheeling stator up without bound in coast.
            held = ws <= 0.0 and tau_s <= 0.0
            dwp, dwt, dq = fp / self.j_pump, ft / self.j_turbine, 0.0
            dws, reaction = (0.0, -tau_s) if held else (tau_s / self.tc.i_stator, 0.0)
        if keep:
            self.last = ConverterOutputs(tau_p, tau_t, tau_s, reaction, t_c, 0.0, held)
        return dwp, dwt, dws, dq

    def _accelerations(
        self, ws: float, fp: float, ft: float, tau_s: float, f_q: float
    ) -> tuple[float, float, float, float, float, bool]:
        """``(w_p', w_t', w_s', Q', stator reaction, stator held)`` from the mass matrix of (2.6)-(2.9);
        the one-way clutch holds the stator (``w_s' = 0``, reaction >= 0) while it is at rest and pushed
        backwards."""
        if ws <= 0.0:
            m = self._inv_held
            dq = m[2][0] * fp + m[2][1] * ft + m[2][2] * f_q
            reaction = self._rho_s_stator * dq - tau_s
            if reaction >= 0.0:
                return (
                    m[0][0] * fp + m[0][1] * ft + m[0][2] * f_q,
                    m[1][0] * fp + m[1][1] * ft + m[1][2] * f_q,
                    0.0,
                    dq,
                    reaction,
                    True,
                )
        m4 = self._inv_free
        return (
            m4[0][0] * fp + m4[0][1] * ft + m4[0][2] * tau_s + m4[0][3] * f_q,
            m4[1][0] * fp + m4[1][1] * ft + m4[1][2] * tau_s + m4[1][3] * f_q,
            m4[2][0] * fp + m4[2][1] * ft + m4[2][2] * tau_s + m4[2][3] * f_q,
            m4[3][0] * fp + m4[3][1] * ft + m4[3][2] * tau_s + m4[3][3] * f_q,
            0.0,
            False,
        )

    def rates_kernel(
        self,
        pressure: float,
        t_pump: float,
        t_stator: float,
        shaft_stiffness: float,
        shaft_damping: float,
        road: tuple[float, float, float, float, float, float],
        t_vehicle: float,
        inv_j_vehicle: float,
    ) -> Any:
        """The plant's right-hand side for one step, fused into one plain-float function.

        Returns ``rates(x, t_engine) -> (w_p', w_t', w_s', Q', phi', w_v')`` for the state ``x = (w_p,
        w_t, w_s, Q, phi, w_v)`` (rad/s, m^3/s, shaft twist rad, vehicle speed as turbine speed rad/s);
        ``rates(x, t_engine, True)`` appends the clutch torque (N·m) and whether the one-way clutch holds
        the stator, what :attr:`last` reports after :meth:`derivatives` (the plant's truth at a step's end):
        :meth:`derivatives` (with ``keep=False``) of the converter, (2.1)-(2.4) with Hrovat's pressure
        loss via :class:`~tcc_shared.physics.converter.FluidModel`, the clutch (2.5), the mass matrix of (2.6)-(2.9)
        with the one-way clutch and the flow pinned at zero, composed with the driveline the plant adds
        (shaft torque ``k phi + c (w_t - w_v)``, the road load of
        :meth:`~tcc_shared.physics.params.DrivelineParams.road_load_torque`), written out with the same operations in
        the same order, so it gives the same numbers bit for bit (``tests/test_kernels.py``).  The
        inputs held over the step are folded in once: pump-shaft torque ``t_pump`` added to the crank
        torque, stator torque ``t_stator``, the road-load constants ``road`` = (weight x rolling
        coefficient, 1/2 rho_air C_d A, weight x grade, wheel radius, overall ratio, overall ratio x
        driveline efficiency), the torque ``t_vehicle`` on the vehicle inertia (N·m) and
        ``1 / J_vehicle``."""
        rho, inv_area, rp2, rt2, rs2, rtp, rtt, rts, dp, dt_, ds, k_shock, k_fric, rp, rt, rs = self.fluid._k
        c = self.clutch
        inp = self.inputs
        undisturbed = inp is NO_INPUTS
        if undisturbed:
            force = c.piston_area * pressure - c.spring_force
            k_clutch = c.torque_per_newton * force  # (2.5) mu n r (A p - F_s), the slip term aside
        else:
            force = c.piston_area * (pressure - inp.kiss_offset) - c.spring_force
            k_clutch = c.torque_per_newton
        applied = force > 0.0
        friction = inp.friction_factor
        alpha = c.alpha
        (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = self._inv_held
        (f00, f01, f02, f03), (f10, f11, f12, f13), (f20, f21, f22, f23), (f30, f31, f32, f33) = self._inv_free
        rho_s_stator = self._rho_s_stator
        j_pump, j_turbine, i_stator = self.j_pump, self.j_turbine, self.tc.i_stator
        w_roll, c_aero, w_grade, r_wheel, ratio, ratio_eff = road
        tanh = math.tanh
        rpm = RPM_PER_RAD_S

        def rates(x: tuple[float, float, float, float, float, float], t_engine: float, outputs: bool = False) -> Any:
            wp, wt, ws, q, phi, wv = x
            shaft = shaft_stiffness * phi + shaft_damping * (wt - wv)
            # fluid torques and flow equation, (2.1)-(2.4) (FluidModel.fluid_torques)
            v = q * inv_area
            mp = wp * rp2 + v * rtp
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
            tau_s += t_stator
            # clutch (2.5)
            slip = wp - wt
            if not applied:
                t_c = 0.0
            elif undisturbed:
                t_c = k_clutch * tanh(slip / alpha)
            else:
                t_c = k_clutch * friction(slip * rpm) * force * tanh(slip / alpha)
            fp = tau_p + (t_engine + t_pump) - t_c
            ft = tau_t - shaft + t_c
            # the mass matrix of (2.6)-(2.9), one-way clutch (_accelerations)
            free = True
            if ws <= 0.0:
                dq = h20 * fp + h21 * ft + h22 * f_q
                if rho_s_stator * dq - tau_s >= 0.0:
                    dwp = h00 * fp + h01 * ft + h02 * f_q
                    dwt = h10 * fp + h11 * ft + h12 * f_q
                    dws = 0.0
                    free = False
            if free:
                dwp = f00 * fp + f01 * ft + f02 * tau_s + f03 * f_q
                dwt = f10 * fp + f11 * ft + f12 * tau_s + f13 * f_q
                dws = f20 * fp + f21 * ft + f22 * tau_s + f23 * f_q
                dq = f30 * fp + f31 * ft + f32 * tau_s + f33 * f_q
            pinned = q <= 0.0 and dq < 0.0
            if pinned:  # the flow pinned at zero (derivatives)
                dwp, dwt, dq = fp / j_pump, ft / j_turbine, 0.0
                dws = 0.0 if ws <= 0.0 and tau_s <= 0.0 else tau_s / i_stator
            # driveline: road load at the turbine shaft (DrivelineParams.road_load_torque)
            vv = wv * r_wheel / ratio
            road_load = (w_roll + c_aero * vv * abs(vv) + w_grade) * r_wheel / ratio_eff
            dwv = (shaft - road_load - t_vehicle) * inv_j_vehicle
            if outputs:
                held = (ws <= 0.0 and tau_s <= 0.0) if pinned else not free
                return (dwp, dwt, dws, dq, wt - wv, dwv, t_c, held)
            return (dwp, dwt, dws, dq, wt - wv, dwv)

        return rates

    def substeps(self, pressure: float, dt: float) -> int:
        """Number of RK4 substeps for ``dt`` so that ``h <= max_substep`` and ``h k_clutch <= 1.5``."""
        c = self.clutch
        force = max(c.piston_area * pressure - c.spring_force, 0.0)
        mu = 1.0 if self.inputs is NO_INPUTS else max(1.0, self.inputs.friction_factor(0.0) * 1.5)
        stiffness = mu * c.torque_per_newton * force / c.alpha * (1.0 / self.j_pump + 1.0 / self.j_turbine)
        h = self.max_substep if stiffness <= 0.0 else min(self.max_substep, 1.5 / stiffness)
        return max(1, math.ceil(dt / h - 1e-9))

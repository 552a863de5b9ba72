"""The whole emulated driveline as one pure object: engine + converter + clutch + hydraulics + vehicle +
thesis disturbance + reluctor sensors.  :meth:`Plant.step` advances by the dt it is given.

Operating point.  The plant starts in equilibrium with the converter open: for the requested pump speed
and open-converter slip, :func:`steady_point` gives the pump and turbine torques; the engine's mean
torque is set to the pump torque and the road grade to whatever makes the road load equal the turbine
torque.  A driver model then holds vehicle speed (a slow PI on turbine speed, 2 s time constant), so when
the clutch engages the engine speed falls towards the turbine speed as it does in a car.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from plant_emulator.disturbance import ThesisDisturbance
from plant_emulator.driver import SpeedHoldingDriver
from plant_emulator.engine import Engine, EngineParams
from plant_emulator.hydraulics import HydraulicParams, Hydraulics
from plant_emulator.inputs import NO_INPUTS, PlantInputs
from plant_emulator.reluctor import ReluctorParams, ReluctorSensor, prime_sensors
from plant_emulator.torque_converter import ConverterState, TorqueConverter, steady_point
from tcc_shared.errors import ConfigError, TccError
from tcc_shared.physics.linear_model import physical_form
from tcc_shared.physics.params import ClutchParams, DrivelineParams, NominalModel, TorqueConverterParams
from tcc_shared.units import rpm_to_rad_s


@dataclass(frozen=True)
class PlantConfig:
    """Everything that defines one emulated driveline (validated on construction)."""

    model: NominalModel = field(default_factory=NominalModel)
    engine: EngineParams = field(default_factory=EngineParams)
    hydraulics: HydraulicParams = field(default_factory=HydraulicParams)
    pump_sensor: ReluctorParams = field(default_factory=lambda: ReluctorParams(teeth=60, missing=2))
    turbine_sensor: ReluctorParams = field(default_factory=lambda: ReluctorParams(teeth=40))
    initial_pump_rpm: float = 1500.0
    initial_slip_rpm: float = 300.0
    level_pct: float = 0.0
    seed: int = 0
    driver_time_constant: float = 2.0
    tick: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("initial_pump_rpm", "initial_slip_rpm", "level_pct", "driver_time_constant", "tick"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ConfigError(f"plant: {name} must be finite, got {v!r}")
        if not 300.0 <= self.initial_pump_rpm <= 6000.0:
            raise ConfigError(f"plant: initial pump speed {self.initial_pump_rpm} RPM is outside 300..6000")
        if not 0.0 < self.initial_slip_rpm < self.initial_pump_rpm:
            raise ConfigError("plant: initial slip must be > 0 and below the pump speed")


PERTURBATION_DRAWS = 100
"""Most draws :func:`perturbed` makes before it gives up on finding a working converter."""


def perturbed(
    model: NominalModel, pct: float, seed: int, operating_point: tuple[float, float] | None = None
) -> NominalModel:
    """The nominal model with every physical parameter scaled by ``1 + U(-pct, pct)/100`` (seeded).

    Angles are perturbed by the same relative amount; the linearization constant is not (it is a
    design choice of the TCU, not a property of the plant).

    Independent draws can make a torus that is not a converter: from 20 % on, some seeds give a stator
    radius so far beyond the turbine's that the pressure head is negative at every flow and nothing
    circulates.  Such a draw is rejected and the whole model drawn again from the same seeded stream, so
    the plant stays a pure function of ``(pct, seed, operating_point)`` and a seed whose first draw is
    physical gets that draw.  Physical means: steady forward flow and a positive pump torque at 1500 RPM
    at stall and at a speed ratio of 0.5, and at ``operating_point`` (pump, turbine rad/s: the plant
    starts there in steady state); every blade angle within 85 deg; a stall torque within 0.1-10 x the
    nominal's (a blade near 90 deg gives a converter that absorbs almost no torque and a plant that
    diverges within milliseconds).  Nearer coupling a mismatched torus may stop circulating early (no
    steady flow at a speed ratio of 0.9); the dynamic model runs through that, so it is not rejected.
    """
    if not (math.isfinite(pct) and 0.0 <= pct < 100.0):
        raise ConfigError(f"mismatch must be in 0..100 %, got {pct!r}")
    if pct == 0.0:
        return model
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x3157]))

    def scale(obj: TorqueConverterParams | ClutchParams | DrivelineParams, skip: tuple[str, ...]) -> Any:
        changes: dict[str, Any] = {}
        for name, value, _unit, _src in obj.describe():
            if name in skip or not isinstance(value, float):
                continue
            changes[name] = value * (1.0 + float(rng.uniform(-pct, pct)) / 100.0)
        return replace(obj, **changes)

    nominal_stall = steady_point(model.converter, rpm_to_rad_s(1500.0), 0.0).pump_torque
    for _ in range(PERTURBATION_DRAWS):
        candidate = NominalModel(
            converter=scale(model.converter, ("q_linearization",)),
            clutch=scale(model.clutch, ("p_max",)),
            driveline=scale(model.driveline, ("gravity",)),
        )
        if _is_working_converter(candidate.converter, nominal_stall, operating_point):
            return candidate
    raise ConfigError(f"mismatch {pct} %: no working converter in {PERTURBATION_DRAWS} draws; use a smaller mismatch")


MAX_BLADE_ANGLE = math.radians(85.0)
"""A blade at 90 deg passes no flow: ``tan`` of the angle is unbounded there."""
STALL_CAPACITY_RANGE = (0.1, 10.0)
"""Stall torque, relative to the nominal converter's, of a converter that is the same machine mistaken."""


def _is_working_converter(
    tc: TorqueConverterParams, nominal_stall: float, operating_point: tuple[float, float] | None
) -> bool:
    """Whether a drawn converter is a working one (see :func:`perturbed`); ``nominal_stall`` is the
    nominal converter's pump torque at stall and 1500 RPM, N·m."""
    angles = (tc.a_pump, tc.a_turbine, tc.a_stator, tc.b_pump, tc.b_turbine, tc.b_stator)
    if any(abs(a) > MAX_BLADE_ANGLE for a in angles):
        return False
    ref = rpm_to_rad_s(1500.0)
    points = [(ref, 0.5 * ref), *([operating_point] if operating_point else [])]
    try:
        stall = steady_point(tc, ref, 0.0).pump_torque / nominal_stall
        lo, hi = STALL_CAPACITY_RANGE
        return lo <= stall <= hi and all(steady_point(tc, wp, wt).pump_torque > 0.0 for wp, wt in points)
    except ConfigError:
        return False


@dataclass
class PlantTruth:
    """What the debug node broadcasts: the true state, SI."""

    time: float = 0.0
    omega_p: float = 0.0
    omega_t: float = 0.0
    omega_s: float = 0.0
    flow: float = 0.0
    clutch_torque: float = 0.0
    clutch_pressure: float = 0.0
    engine_torque: float = 0.0
    engine_mean_torque: float = 0.0
    slip_disturbance: float = 0.0
    """Slip acceleration the TCU's nominal model does not explain, as clutch-torque equivalent, N·m."""
    stator_held: bool = True
    measured_pump: float = 0.0
    measured_turbine: float = 0.0


class PlantDivergedError(TccError):
    """The integration left the model's domain (non-finite state): a modelling limit, reported once."""


class Plant:
    """The emulated driveline (pure object).

    :meth:`step` integrates the right-hand side :meth:`TorqueConverter.rates_kernel` builds (one fused
    plain-float function per step); with :attr:`fused` False it composes
    :meth:`TorqueConverter.derivatives` and the road load instead: the same equations and the same
    numbers, bit for bit (``tests/test_kernels.py``), slower.

    Overrun (turbine faster than pump, e.g. under a large disturbance with the clutch open) would
    reverse the torus flow, where Hrovat's equations -- written for forward flow, with inlet shock
    losses -- do not apply.  We hold the flow at >= 0: in overrun the fluid then carries no torque and
    the clutch, the engine's idle governor and the road load decide; that is cruder than a coast-mode
    converter model.  Held at zero, ``Q' = 0`` is a constraint (:meth:`TorqueConverter.derivatives`):
    the shafts and the stator then feel no flow reaction, and the freewheeling stator keeps its speed.
    """

    fused = True
    """Integrate the fused right-hand side (the object composition when False)."""

    def __init__(self, config: PlantConfig, nominal: NominalModel | None = None) -> None:
        """``config.model`` is the *true* plant; ``nominal`` (default: the same) defines the slip
        disturbance the truth frame reports, i.e. what the TCU's own model does not explain."""
        self.config = config
        m = config.model
        self.j_pump = m.pump_side_inertia
        dl = m.driveline
        self.j_turbine = m.converter.i_turbine + dl.i_gearbox  # turbine shaft, up to the half-shafts
        self.j_vehicle = dl.reflected_vehicle_inertia
        self.k_shaft = dl.shaft_stiffness
        j_red = self.j_turbine * self.j_vehicle / (self.j_turbine + self.j_vehicle)
        self.c_shaft = 2.0 * dl.shaft_damping_ratio * math.sqrt(self.k_shaft * j_red)
        self.converter = TorqueConverter(m.converter, m.clutch, self.j_pump, self.j_turbine)
        self.engine = Engine(config.engine, config.seed)
        self.driver = SpeedHoldingDriver(self.j_vehicle + self.j_turbine, config.driver_time_constant)
        self.hydraulics = Hydraulics(config.hydraulics, config.tick)
        self.pump_sensor = ReluctorSensor(config.pump_sensor, config.seed * 2 + 1)
        self.turbine_sensor = ReluctorSensor(config.turbine_sensor, config.seed * 2 + 2)
        nominal_lin = physical_form(nominal or m)
        self._nom_k = 1.0 / nominal_lin.inertias[0] + 1.0 / nominal_lin.inertias[1]
        A, e = nominal_lin.A, nominal_lin.e
        # the slip row of the nominal (2.27): d(w_p - w_t)/dt = sum_j (A0j - A1j) x_j + e0 - e1 - k T_c
        self._nom_slip_row = (*(float(A[0, j] - A[1, j]) for j in range(3)), float(e[0] - e[1]))
        wp0 = rpm_to_rad_s(config.initial_pump_rpm)
        wt0 = rpm_to_rad_s(config.initial_pump_rpm - config.initial_slip_rpm)
        self._op = steady_point(m.converter, wp0, wt0)
        self.disturbance = ThesisDisturbance(
            config.level_pct, (self._op.omega_p, self._op.omega_t, max(self._op.omega_s, wt0)), config.seed
        )
        base = m.driveline.road_load_torque(wt0)
        weight_term = m.driveline.road_load_torque(wt0, grade=1.0) - base
        self.grade = (self._op.turbine_torque - base) / weight_term
        # held over the run, what each step's right-hand side is built from
        self._inv_j_vehicle = 1.0 / self.j_vehicle
        self._i_stator = m.converter.i_stator
        weight = dl.vehicle_mass * dl.gravity
        ratio = dl.overall_ratio
        self._weight = weight
        self._road_fixed = (
            weight * dl.rolling_coeff,
            0.5 * dl.air_density * dl.drag_area,
            dl.wheel_radius,
            ratio,
            ratio * dl.driveline_efficiency,
        )
        """The road-load constants of :meth:`TorqueConverter.rates_kernel` but the grade's."""
        self.reset()

    def level_size(self) -> dict[str, float]:
        """The thesis' abstract level as the torques it puts on this plant's shafts, N·m RMS: its pump
        channel on the engine + pump inertia, its turbine channel on the turbine *and the reflected
        vehicle* (they share the turbine's state in (2.31)), its stator channel on the stator.  Stated so
        that nobody reads the level as a physical disturbance (``accel`` reading)."""
        s = self.disturbance.sigma
        return {
            "pump_nm_rms": self.j_pump * s[0],
            "turbine_and_vehicle_nm_rms": (self.j_turbine + self.j_vehicle) * s[1],
            "stator_nm_rms": self.config.model.converter.i_stator * s[2],
        }

    def reset(self) -> None:
        op = self._op
        self.state = ConverterState(op.omega_p, op.omega_t, op.omega_s, op.q)
        self.twist = op.turbine_torque / self.k_shaft  # shaft wind-up carrying the road load, rad
        self.omega_v = op.omega_t  # vehicle speed as turbine-equivalent speed, rad/s
        self.time = 0.0
        self.theta_p = 0.0
        self.theta_t = 0.0
        self.engine.reset()
        self.hydraulics.reset()
        self.disturbance.reset()
        self.pump_sensor.reset()
        self.turbine_sensor.reset()
        self.driver.reset(op.omega_t, op.pump_torque)
        self.engine_mean = op.pump_torque
        self.truth = PlantTruth(
            omega_p=op.omega_p, omega_t=op.omega_t, omega_s=op.omega_s, flow=op.q, engine_mean_torque=op.pump_torque
        )
        prime_sensors(self.pump_sensor, self.turbine_sensor, self.state.omega_p, self.state.omega_t)

    @property
    def speed_target(self) -> float:
        """The vehicle speed the driver holds, rad/s (turbine-equivalent)."""
        return self.driver.target

    def step(
        self,
        dt: float,
        pressure_command: float,
        engine_mean_torque: float | None = None,
        inputs: PlantInputs = NO_INPUTS,
    ) -> PlantTruth:
        """Advance by ``dt`` s with the clutch pressure command (Pa) held; return the truth.

        ``engine_mean_torque`` (N·m) overrides the driver model when given (scenario torque profile);
        either, plus ``inputs.engine_torque_delta``, is the request the engine's idle governor may
        raise.  ``inputs`` are the physical disturbances of this step (:mod:`plant_emulator.events`).
        """
        pressure = self.hydraulics.step(pressure_command, dt) * inputs.hydraulic_gain
        request = self.driver.step(self.omega_v, dt) if engine_mean_torque is None else engine_mean_torque
        st = self.state
        mean = self.engine.governed(request + inputs.engine_torque_delta, st.omega_p)
        self.engine_mean = mean
        d = self.disturbance.step(dt)
        tc = self.converter
        tc.inputs = inputs
        n = tc.substeps(pressure, dt)
        h = dt / n
        grade = self.grade + inputs.grade_delta
        k_s, c_s = self.k_shaft, self.c_shaft
        inv_jv = self._inv_j_vehicle
        t_dp = self.j_pump * d[0] - inputs.pump_load
        t_dt = self.j_turbine * d[1] + self.j_vehicle * d[1] + inputs.output_torque
        t_ds = self._i_stator * d[2]
        fused = self.fused
        if fused:
            w_roll, c_aero, r_wheel, ratio, ratio_eff = self._road_fixed
            road_constants = (w_roll, c_aero, self._weight * grade, r_wheel, ratio, ratio_eff)
            f = tc.rates_kernel(pressure, t_dp, t_ds, k_s, c_s, road_constants, t_dt, inv_jv)
        else:
            deriv = tc.derivatives
            road = self.config.model.driveline.road_load_torque

            def f(
                x: tuple[float, float, float, float, float, float], t_engine: float
            ) -> tuple[float, float, float, float, float, float]:
                wp, wt, ws, q, phi, wv = x
                shaft = k_s * phi + c_s * (wt - wv)
                dwp, dwt, dws, dq = deriv((wp, wt, ws, q), t_engine + t_dp, shaft, pressure, t_ds, False)
                dwv = (shaft - road(wv, grade) - t_dt) * inv_jv
                return (dwp, dwt, dws, dq, wt - wv, dwv)

        misfire = inputs.misfire_every
        engine = self.engine
        torque: Callable[[float, float], float] = engine.torque
        if misfire:

            def torque(angle: float, mean: float) -> float:
                return engine.torque(angle, mean, misfire)

        pump_edges, turbine_edges = self.pump_sensor.advance, self.turbine_sensor.advance
        t_engine = 0.0
        x0, x1, x2, x3, x4, x5 = st.omega_p, st.omega_t, st.omega_s, st.q, self.twist, self.omega_v
        hh = 0.5 * h
        h6 = h / 6.0
        for _ in range(n):
            wp0, wt0 = x0, x1
            # crank torque at the RK4 stage angles: the 40-50 Hz firing pulse is resolved within the step
            th_p0, th_t0 = self.theta_p, self.theta_t
            te0 = torque(th_p0, mean)
            te_half = torque(th_p0 + hh * wp0, mean)
            t_engine = torque(th_p0 + h * wp0, mean)
            # classical RK4, the state and the stages as plain floats
            a0, a1, a2, a3, a4, a5 = f((x0, x1, x2, x3, x4, x5), te0)
            b0, b1, b2, b3, b4, b5 = f(
                (x0 + hh * a0, x1 + hh * a1, x2 + hh * a2, x3 + hh * a3, x4 + hh * a4, x5 + hh * a5), te_half
            )
            c0, c1, c2, c3, c4, c5 = f(
                (x0 + hh * b0, x1 + hh * b1, x2 + hh * b2, x3 + hh * b3, x4 + hh * b4, x5 + hh * b5), te_half
            )
            d0, d1, d2, d3, d4, d5 = f(
                (x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, x4 + h * c4, x5 + h * c5), t_engine
            )
            ws_new = x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            q_new = x3 + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
            x0 = x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            x1 = x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x2 = ws_new if ws_new > 0.0 else 0.0  # one-way clutch
            x3 = q_new if q_new > 0.0 else 0.0  # no reverse torus flow (see the class docstring)
            x4 = x4 + h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
            x5 = x5 + h6 * (a5 + 2.0 * b5 + 2.0 * c5 + d5)
            t0 = self.time
            t1 = self.time = t0 + h
            th_p1 = self.theta_p = th_p0 + hh * (wp0 + x0)
            th_t1 = self.theta_t = th_t0 + hh * (wt0 + x1)
            pump_edges(t0, th_p0, wp0, t1, th_p1, x0)
            turbine_edges(t0, th_t0, wt0, t1, th_t1, x1)
        x = (x0, x1, x2, x3, x4, x5)
        fin = math.isfinite
        if not (fin(x0) and fin(x1) and fin(x2) and fin(x3) and fin(x4) and fin(x5)):
            raise PlantDivergedError(f"the plant model diverged at t = {self.time:.3f} s (state {x})")
        st.omega_p, st.omega_t, st.omega_s, st.q, self.twist, self.omega_v = x
        # the truth: the right-hand side at the step's end state, with the clutch torque and the stator
        if fused:
            dwp, dwt, _, _, _, _, clutch_torque, stator_held = f(x, t_engine, True)
        else:
            shaft = k_s * x4 + c_s * (x1 - x5)
            dwp, dwt, _, _ = tc.derivatives((x0, x1, x2, x3), t_engine + t_dp, shaft, pressure, t_ds)
            clutch_torque, stator_held = tc.last.clutch_torque, tc.last.stator_held
        tr = self.truth
        t1 = tr.time = self.time
        tr.omega_p, tr.omega_t, tr.omega_s, tr.flow = x0, x1, x2, x3
        tr.clutch_torque = clutch_torque
        tr.clutch_pressure = pressure
        tr.engine_torque = t_engine
        tr.engine_mean_torque = mean
        tr.stator_held = stator_held
        tr.slip_disturbance = self._slip_disturbance(dwp - dwt, clutch_torque)
        tr.measured_pump = self.pump_sensor.sample(t1)
        tr.measured_turbine = self.turbine_sensor.sample(t1)
        return tr

    def _slip_disturbance(self, slip_acceleration: float, clutch_torque: float) -> float:
        """True slip acceleration (``w_p' - w_t'`` at the step's end state, rad/s^2) minus the nominal
        linear prediction, as clutch-torque equivalent (N·m)."""
        st = self.state
        c0, c1, c2, e01 = self._nom_slip_row
        nominal = c0 * st.omega_p + c1 * st.omega_t + c2 * st.omega_s + e01 - self._nom_k * clutch_torque
        return (slip_acceleration - nominal) / self._nom_k

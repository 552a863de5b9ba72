"""A second emulated driveline, built unlike the TCU's model: quasi-static K-factor converter, compliant
driveline, its own clutch, hydraulics, engine and sensors.

The TCU designs on the thesis' Hrovat-style 3-state converter (torus flow, stator speed).  A TCU checked
only on plants derived from that model is checked on its own assumptions; this plant shares none of its
converter physics, inertias, clutch gain, kiss point or hydraulic lag, so it is the mismatch.

Converter (quasi-static, no stator state, no torus-flow dynamics)
-----------------------------------------------------------------
Speed ratio ``SR = omega_t / omega_p``; pump torque ``T_p = (n_p / K(SR))^2`` (``n_p`` in RPM, ``K`` in
RPM/sqrt(N m)); turbine torque ``T_t = TR(SR) T_p``.  Both curves are tables, linearly interpolated
(:data:`K_FACTOR_TABLE`, :data:`TORQUE_RATIO_TABLE`).  The values are chosen, not one datasheet's: the
shape of published passenger-car curves (K flat to SR ~ 0.6, then rising steeply towards coupling; TR
falling about linearly from stall to the coupling point -- e.g. Gillespie, *Fundamentals of Vehicle
Dynamics*, 1992, ch. 2; Kotwicki, SAE 820393, 1982), sized for a mid-size car with a ~3 L V6:

* ``K`` at stall 140 RPM/sqrt(N m): a 300 N m engine stalls it near 2400 RPM, typical for such a car
  (the TCU's nominal converter: ~162).  The table follows ``K = 140 / sqrt(1 - SR^5)``, rounded.
* Stall torque ratio 2.10, coupling point 0.87 (TR = 1 above: the stator freewheels), peak efficiency
  0.87.
* Near coupling the table is interpolated in the capacity ``1/K^2`` (finite, 0 at SR = 1), so the fluid
  torque there is proportional to ``n_p x slip``: 17.8 N m at 1500 RPM / 50 RPM slip, 10.9 N m at
  1500 / 30 RPM, 9.5 N m at 1300 / 30 RPM and 0 at zero slip, like a real converter.
* Overrun (``SR > 1``, the turbine drives): mirrored, ``T = -c_o (n_t / K(n_p / n_t))^2`` on both
  shafts (TR = 1) with a coast capacity ``c_o = 0.6`` (a coast K about 1.3x the drive K), chosen.

Clutch, hydraulics, driveline
-----------------------------
``T_c = mu_eff n r (A p - F_s_eff)^+ tanh(slip / alpha)`` with ``mu_eff = mu * inputs.friction_factor``,
``p`` the hydraulics' output times ``inputs.hydraulic_gain`` and ``F_s_eff = F_s + A inputs.kiss_offset``.
``mu n r A = 4.40e-4 N m/Pa`` (27 % below the TCU's nominal 6.0e-4) and the kiss point ``F_s / A = 60
kPa`` (nominal 50 kPa).  Hydraulics: 28 ms lag, 7 ms dead time, 14 bar maximum (nominal 20 ms, 5 ms,
15 bar).  Driveline: turbine + gearbox input on a half-shaft spring and damper to the vehicle inertia
(referred to the turbine shaft) with rolling, aerodynamic and grade load.  Every value with its unit and
reason is in :class:`KFactorParams`.

Operating point.  Like :class:`plant_emulator.plant.Plant`: the clutch is open at the configured pump
speed and slip, the engine's mean torque equals the pump torque and the road grade is whatever makes the
road load equal the turbine torque; a slow PI driver then holds vehicle speed.

Integration: classical RK4, 1 ms steps subdivided so that ``h k_clutch <= 1.5`` (as
:meth:`plant_emulator.torque_converter.TorqueConverter.substeps`); the firing pulse is evaluated at
every stage angle.  Pure object: no clock, bus, file or logging.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

from plant_emulator.driver import SpeedHoldingDriver
from plant_emulator.engine import Engine, EngineParams
from plant_emulator.hydraulics import HydraulicParams, Hydraulics
from plant_emulator.inputs import NO_INPUTS, PlantInputs
from plant_emulator.plant import PlantDivergedError, PlantTruth
from plant_emulator.reluctor import ReluctorParams, ReluctorSensor, prime_sensors
from tcc_shared.errors import ConfigError
from tcc_shared.physics.linear_model import physical_form
from tcc_shared.physics.params import NominalModel, _param, _Validated
from tcc_shared.units import RAD_S_PER_RPM, RPM_PER_RAD_S, rpm_to_rad_s

__all__ = [
    "K_FACTOR_TABLE",
    "TORQUE_RATIO_TABLE",
    "KFactorConfig",
    "KFactorParams",
    "KFactorPlant",
    "KFactorPoint",
    "KFactorState",
]

K_FACTOR_TABLE: tuple[tuple[float, float], ...] = (
    (0.0, 140.0),
    (0.1, 140.0),
    (0.2, 140.0),
    (0.3, 140.2),
    (0.4, 140.7),
    (0.5, 142.2),
    (0.6, 145.8),
    (0.7, 153.5),
    (0.75, 160.3),
    (0.8, 170.7),
    (0.85, 187.7),
    (0.9, 218.8),
    (0.925, 246.4),
    (0.95, 294.3),
    (0.975, 406.0),
    (1.0, math.inf),
)
"""``(SR, K)``: K-factor, RPM/sqrt(N m), against speed ratio; infinite (no torque) at SR = 1."""

TORQUE_RATIO_TABLE: tuple[tuple[float, float], ...] = ((0.0, 2.10), (0.87, 1.0), (1.0, 1.0))
"""``(SR, TR)``: turbine / pump torque against speed ratio; 1 from the coupling point (0.87) on."""

_GRID = 400
"""Points per unit speed ratio of the precomputed curves (every table knot lies on this grid)."""


def _interp(table: tuple[tuple[float, float], ...], x: float) -> float:
    """Piecewise-linear ``table`` at ``x`` (clamped to its ends)."""
    if x <= table[0][0]:
        return table[0][1]
    for (x0, y0), (x1, y1) in itertools.pairwise(table):
        if x < x1:
            return y0 + (y1 - y0) * (x - x0) / (x1 - x0)
        if x == x1:
            return y1
    return table[-1][1]


_CAPACITY_TABLE = tuple((sr, 0.0 if math.isinf(k) else 1.0 / (k * k)) for sr, k in K_FACTOR_TABLE)
"""``(SR, 1/K^2)``, N m/RPM^2: the K table in the form that stays finite at SR = 1."""


@dataclass(frozen=True)
class KFactorParams(_Validated):
    """The K-factor plant's fixed parameter set (SI; each value with its unit and reason).

    A mid-size sedan with a ~3 L V6 and a 6-speed automatic in 3rd gear: 1450 kg, 0.32 m tyre radius,
    3rd gear 1.30 x final drive 3.27 (so 1450 RPM at the turbine is about 41 km/h).
    """

    overrun_capacity: float = _param(0.6, "-", "coast capacity / drive capacity (coast K ~1.3x drive K)")
    i_engine: float = _param(0.11, "kg m^2", "V6 crank + flexplate + reciprocating share")
    i_pump: float = _param(0.06, "kg m^2", "converter cover + impeller + its fluid")
    i_turbine: float = _param(0.035, "kg m^2", "turbine + its fluid")
    i_gearbox: float = _param(0.025, "kg m^2", "gearbox input shaft and drums in 3rd gear")
    vehicle_mass: float = _param(1450.0, "kg", "mid-size sedan + driver")
    i_wheels: float = _param(3.2, "kg m^2", "four wheels, tyres and brake discs, at the wheels")
    wheel_radius: float = _param(0.32, "m", "215/55 R17 rolling radius")
    gear_ratio: float = _param(1.30, "-", "3rd gear of a 6-speed automatic")
    final_drive: float = _param(3.27, "-", "final drive")
    driveline_efficiency: float = _param(0.94, "-", "gearbox + final drive")
    shaft_stiffness: float = _param(12000.0, "N m/rad", "both half-shafts + tyres, at the wheels")
    shaft_damping: float = _param(25.0, "N m s/rad", "driveline damping at the wheels (zeta ~0.1 open)")
    rolling_coeff: float = _param(0.011, "-", "low-rolling-resistance tyre on asphalt")
    drag_area: float = _param(0.66, "m^2", "C_d 0.30 x frontal 2.2 m^2")
    air_density: float = _param(1.2, "kg/m^3", "ISA sea level")
    gravity: float = _param(9.81, "m/s^2", "standard")
    mu: float = _param(0.13, "-", "paper-on-steel lining in ATF")
    n_surfaces: float = _param(2.0, "-", "single plate, both faces lined")
    mean_radius: float = _param(0.094, "m", "lining r_o 0.108 m, r_i 0.080 m")
    piston_area: float = _param(0.018, "m^2", "apply piston, annulus r_o 0.112 m, r_i 0.082 m")
    spring_force: float = _param(1080.0, "N", "return spring preload: kiss point 60 kPa")
    alpha: float = _param(1.0, "rad/s", "tanh smoothing of the friction sign (numerical, 9.5 RPM)")
    hydraulics: HydraulicParams = field(
        default_factory=lambda: HydraulicParams(time_constant=0.028, delay=0.007, p_max=14.0e5)
    )
    """VFS + a longer apply line than the nominal's: 28 ms lag, 7 ms dead time, 14 bar line pressure."""
    engine: EngineParams = field(
        default_factory=lambda: EngineParams(
            cylinders=6.0,
            gas_pulse_ratio=0.8,
            pulse_offset=10.0,
            cycle_cov=0.04,
            idle_speed=650.0 * RAD_S_PER_RPM,
            idle_gain=0.4 * RPM_PER_RAD_S,
        )
    )
    """V6: 3rd-order firing (75 Hz at 1500 RPM), gas fundamental 0.8 x mean (smaller than a
    4-cylinder's), 10 N m 3rd-order inertia torque, 4 % cycle CoV, 650 RPM idle at 0.4 N m/RPM."""
    pump_sensor: ReluctorParams = field(default_factory=lambda: ReluctorParams(teeth=60, missing=2))
    """60-2 crank wheel."""
    turbine_sensor: ReluctorParams = field(default_factory=lambda: ReluctorParams(teeth=36))
    """36-tooth turbine speed wheel."""

    @property
    def torque_per_pascal(self) -> float:
        """``mu n r A``: clutch torque per Pa of apply pressure above the kiss point, N m/Pa."""
        return self.mu * self.n_surfaces * self.mean_radius * self.piston_area

    @property
    def kiss_pressure(self) -> float:
        """Apply pressure at which the piston touches the plate, ``F_s / A``, Pa."""
        return self.spring_force / self.piston_area

    @property
    def overall_ratio(self) -> float:
        """Turbine revolutions per wheel revolution."""
        return self.gear_ratio * self.final_drive

    @property
    def j_pump(self) -> float:
        """Engine + pump inertia, kg m^2."""
        return self.i_engine + self.i_pump

    @property
    def j_turbine(self) -> float:
        """Turbine + gearbox input inertia (up to the half-shaft spring), kg m^2."""
        return self.i_turbine + self.i_gearbox

    @property
    def j_vehicle(self) -> float:
        """Vehicle mass and wheels referred to the turbine shaft, kg m^2: ``(m r^2 + I_w) / i^2``."""
        return (self.vehicle_mass * self.wheel_radius**2 + self.i_wheels) / self.overall_ratio**2

    def road_load_torque(self, omega: float, grade: float = 0.0) -> float:
        """Road load at the turbine shaft, N m, at vehicle speed ``omega`` (turbine-equivalent, rad/s).

        Rolling (its sign follows the motion, smoothed within 0.1 m/s), aero drag and ``grade`` (rise
        over run), through the overall ratio and the driveline efficiency.
        """
        v = omega * self.wheel_radius / self.overall_ratio
        weight = self.vehicle_mass * self.gravity
        force = weight * (self.rolling_coeff * math.tanh(v / 0.1) + grade)
        force += 0.5 * self.air_density * self.drag_area * v * abs(v)
        return force * self.wheel_radius / (self.overall_ratio * self.driveline_efficiency)


PARAMS = KFactorParams()
"""The one parameter set of :class:`KFactorPlant`."""


@dataclass(frozen=True)
class KFactorConfig:
    """Run configuration of one :class:`KFactorPlant` (validated on construction).

    Attributes
    ----------
    initial_pump_rpm, initial_slip_rpm : float
        Open-clutch operating point the plant starts in, RPM.
    seed : int
        Seeds the firing-pulse variation and the tone wheels' pitch errors (>= 0).
    tick : float
        Emulator tick, s (sets the hydraulic dead time in ticks).
    driver_time_constant : float
        Time constant of the speed-holding driver, s.
    """

    initial_pump_rpm: float = 1500.0
    initial_slip_rpm: float = 300.0
    seed: int = 0
    tick: float = 1e-3
    driver_time_constant: float = 2.0

    def __post_init__(self) -> None:
        for name in ("initial_pump_rpm", "initial_slip_rpm", "tick", "driver_time_constant"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"kfactor plant: {name} must be a finite number, got {v!r}")
        if not 300.0 <= self.initial_pump_rpm <= 6000.0:
            raise ConfigError(f"kfactor plant: initial pump speed {self.initial_pump_rpm} RPM is outside 300..6000")
        if not 0.0 < self.initial_slip_rpm < self.initial_pump_rpm:
            raise ConfigError("kfactor plant: initial slip must be > 0 and below the pump speed")
        if not 0.0 < self.tick <= 0.1:
            raise ConfigError(f"kfactor plant: tick must be in (0, 0.1] s, got {self.tick!r}")
        if self.driver_time_constant <= 0.0:
            raise ConfigError(f"kfactor plant: driver time constant must be > 0 s, got {self.driver_time_constant!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"kfactor plant: seed must be a whole number >= 0, got {self.seed!r}")


@dataclass
class KFactorState:
    """Mutable plant state: pump, turbine and vehicle speed (rad/s), half-shaft wind-up (rad).

    ``omega_s`` and ``q`` are always 0: the plant has no stator or torus-flow state (they are here so code
    written for :class:`plant_emulator.torque_converter.ConverterState` reads something defined).
    """

    omega_p: float
    omega_t: float
    twist: float
    omega_v: float
    omega_s: float = 0.0
    q: float = 0.0


@dataclass(frozen=True)
class KFactorPoint:
    """The open-clutch equilibrium the plant starts in: speeds rad/s, torques N m, grade rise/run."""

    omega_p: float
    omega_t: float
    pump_torque: float
    turbine_torque: float
    grade: float


class KFactorPlant:
    """The K-factor driveline (pure object); interface as :class:`plant_emulator.plant.Plant`.

    Parameters
    ----------
    config : KFactorConfig
        Operating point, seed and tick.
    nominal : NominalModel, optional
        The TCU's model (default: the nominal one).  Used only for the reported
        :attr:`PlantTruth.slip_disturbance`, never for the physics.

    Notes
    -----
    ``truth.slip_disturbance`` (N m, clutch-torque equivalent) is defined as for ``Plant``: the true slip
    acceleration minus what the nominal linear model (2.27) predicts from the true speeds and clutch
    torque, divided by the nominal ``1/J_p + 1/J_t``.  This plant has no stator speed, so the nominal
    model's stator is taken at its own quasi-steady value for the true pump and turbine speeds.
    """

    max_substep = 1.0e-3

    def __init__(self, config: KFactorConfig, nominal: NominalModel | None = None) -> None:
        self.config = config
        self.params = p = PARAMS
        self.j_pump = p.j_pump
        self.j_turbine = p.j_turbine
        self.j_vehicle = p.j_vehicle
        i2 = p.overall_ratio**2
        self.k_shaft = p.shaft_stiffness / i2
        self.c_shaft = p.shaft_damping / i2
        self.engine = Engine(p.engine, config.seed)
        self.driver = SpeedHoldingDriver(self.j_vehicle + self.j_turbine, config.driver_time_constant)
        self.hydraulics = Hydraulics(p.hydraulics, config.tick)
        self.pump_sensor = ReluctorSensor(p.pump_sensor, config.seed * 2 + 1)
        self.turbine_sensor = ReluctorSensor(p.turbine_sensor, config.seed * 2 + 2)
        self._build_curves()
        lin = physical_form(nominal or NominalModel())
        A, e = lin.A, lin.e
        self._nom_k = 1.0 / float(lin.inertias[0]) + 1.0 / float(lin.inertias[1])
        self._nom_slip_row = (*(float(A[0, j] - A[1, j]) for j in range(3)), float(e[0] - e[1]))
        a22 = float(A[2, 2])
        # quasi-steady nominal stator: 0 = A20 w_p + A21 w_t + A22 w_s + e2
        self._nom_stator = (
            (-float(A[2, 0]) / a22, -float(A[2, 1]) / a22, -float(e[2]) / a22) if a22 else (0.0, 0.0, 0.0)
        )
        wp0 = rpm_to_rad_s(config.initial_pump_rpm)
        wt0 = rpm_to_rad_s(config.initial_pump_rpm - config.initial_slip_rpm)
        tp, tt = self.fluid_torques(wp0, wt0)
        base = p.road_load_torque(wt0)
        weight_term = p.road_load_torque(wt0, grade=1.0) - base
        self.operating_point = KFactorPoint(wp0, wt0, tp, tt, (tt - base) / weight_term)
        self.grade = self.operating_point.grade
        self.reset()

    # -- converter and clutch physics --------------------------------------------------------------
    def _build_curves(self) -> None:
        """Tabulate capacity (N m s^2/rad^2) and torque ratio on a uniform SR grid for fast lookup.

        Every table knot lies on the grid, so the lookup is the tables' own piecewise-linear curve.
        """
        to_si = RPM_PER_RAD_S**2
        xs = [i / _GRID for i in range(_GRID + 1)]
        self._cap = [_interp(_CAPACITY_TABLE, x) * to_si for x in xs]
        self._tr = [_interp(TORQUE_RATIO_TABLE, x) for x in xs]
        self._cap_coast = [c * self.params.overrun_capacity for c in self._cap]

    @staticmethod
    def k_factor(speed_ratio: float) -> float:
        """K-factor at ``speed_ratio`` (0..1), RPM/sqrt(N m); infinite at 1 (no torque at zero slip)."""
        c = _interp(_CAPACITY_TABLE, min(max(speed_ratio, 0.0), 1.0))
        return math.inf if c <= 0.0 else 1.0 / math.sqrt(c)

    @staticmethod
    def torque_ratio(speed_ratio: float) -> float:
        """Turbine / pump torque at ``speed_ratio`` (0..1)."""
        return _interp(TORQUE_RATIO_TABLE, min(max(speed_ratio, 0.0), 1.0))

    def fluid_torques(self, omega_p: float, omega_t: float) -> tuple[float, float]:
        """``(pump torque, turbine torque)``, N m, at pump and turbine speed (rad/s).

        The pump torque loads the pump shaft and the turbine torque drives the turbine shaft; in overrun
        both are negative (the turbine drives the pump through the fluid).
        """
        if omega_p >= omega_t:
            if omega_p <= 0.0:
                return 0.0, 0.0
            x = omega_t / omega_p * _GRID
            if not x < _GRID:  # zero slip (and NaN: the step reports the divergence)
                return 0.0, 0.0
            if x < 0.0:
                x = 0.0
            i = int(x)
            f = x - i
            cap, tr = self._cap, self._tr
            tp = (cap[i] + (cap[i + 1] - cap[i]) * f) * omega_p * omega_p
            return tp, tp * (tr[i] + (tr[i + 1] - tr[i]) * f)
        if omega_t <= 0.0:
            return 0.0, 0.0
        x = omega_p / omega_t * _GRID
        if not x < _GRID:
            return 0.0, 0.0
        if x < 0.0:
            x = 0.0
        i = int(x)
        cap = self._cap_coast
        t = -(cap[i] + (cap[i + 1] - cap[i]) * (x - i)) * omega_t * omega_t
        return t, t

    def clutch_torque(self, pressure: float, slip: float, inputs: PlantInputs = NO_INPUTS) -> float:
        """Lock-up clutch torque, N m, at apply ``pressure`` (Pa, after the hydraulic gain) and ``slip``
        (rad/s): ``mu_eff n r (A p - F_s - A kiss_offset)^+ tanh(slip / alpha)``; it loads the pump and
        drives the turbine when ``slip > 0``."""
        p = self.params
        force = p.piston_area * (pressure - inputs.kiss_offset) - p.spring_force
        if force <= 0.0:
            return 0.0
        mu = p.mu * inputs.friction_factor(slip * RPM_PER_RAD_S)
        return mu * p.n_surfaces * p.mean_radius * force * math.tanh(slip / p.alpha)

    def substeps(self, pressure: float, dt: float, inputs: PlantInputs = NO_INPUTS) -> int:
        """RK4 substeps for ``dt`` so that ``h <= max_substep`` and ``h k_clutch <= 1.5``, where
        ``k_clutch`` is the clutch's slip stiffness at zero slip times ``1/J_p + 1/J_t``."""
        p = self.params
        force = max(p.piston_area * (pressure - inputs.kiss_offset) - p.spring_force, 0.0)
        slip_rpm = (self.state.omega_p - self.state.omega_t) * RPM_PER_RAD_S
        mu = p.mu * max(inputs.friction_factor(0.0), inputs.friction_factor(slip_rpm))
        stiffness = mu * p.n_surfaces * p.mean_radius * force / p.alpha * (1.0 / self.j_pump + 1.0 / self.j_turbine)
        h = self.max_substep if stiffness <= 0.0 else min(self.max_substep, 1.5 / stiffness)
        return max(1, math.ceil(dt / h - 1e-9))

    # -- run ---------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the open-clutch equilibrium at time 0 (random streams restarted)."""
        op = self.operating_point
        self.state = KFactorState(op.omega_p, op.omega_t, op.turbine_torque / self.k_shaft, op.omega_t)
        self.time = 0.0
        self.theta_p = 0.0
        self.theta_t = 0.0
        self.engine.reset()
        self.hydraulics.reset()
        self.pump_sensor.reset()
        self.turbine_sensor.reset()
        self.driver.reset(op.omega_t, op.pump_torque)
        self.engine_mean = op.pump_torque
        prime_sensors(self.pump_sensor, self.turbine_sensor, self.state.omega_p, self.state.omega_t)
        self.truth = PlantTruth(
            omega_p=op.omega_p,
            omega_t=op.omega_t,
            engine_torque=op.pump_torque,
            engine_mean_torque=op.pump_torque,
            stator_held=True,
            measured_pump=self.pump_sensor.sample(0.0),
            measured_turbine=self.turbine_sensor.sample(0.0),
        )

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

        Parameters
        ----------
        dt : float
            Step, s.
        pressure_command : float
            Clutch apply pressure command, Pa (through the hydraulics).
        engine_mean_torque : float, optional
            Mean engine torque request, N m, overriding the driver model (scenario torque profile).
        inputs : PlantInputs
            Physical disturbances held over the step.

        Raises
        ------
        PlantDivergedError
            If the state becomes non-finite.
        """
        p = self.params
        pressure = self.hydraulics.step(pressure_command, dt) * inputs.hydraulic_gain
        request = self.driver.step(self.state.omega_v, dt) if engine_mean_torque is None else engine_mean_torque
        st = self.state
        mean = self.engine.governed(request + inputs.engine_torque_delta, st.omega_p)
        self.engine_mean = mean
        n = self.substeps(pressure, dt, inputs)
        h = dt / n

        force = p.piston_area * (pressure - inputs.kiss_offset) - p.spring_force
        clutch_gain = p.mu * p.n_surfaces * p.mean_radius * force if force > 0.0 else 0.0
        inv_alpha = 1.0 / p.alpha
        friction = None if inputs is NO_INPUTS else inputs.friction_factor
        fluid = self.fluid_torques
        road = p.road_load_torque
        grade = self.grade + inputs.grade_delta
        k_s, c_s = self.k_shaft, self.c_shaft
        inv_jp, inv_jt, inv_jv = 1.0 / self.j_pump, 1.0 / self.j_turbine, 1.0 / self.j_vehicle
        pump_load, out_load = inputs.pump_load, inputs.output_torque
        tanh = math.tanh

        def f(wp: float, wt: float, phi: float, wv: float, t_engine: float) -> tuple[float, float, float, float]:
            slip = wp - wt
            if clutch_gain:
                tc = clutch_gain * tanh(slip * inv_alpha)
                if friction is not None:
                    tc *= friction(slip * RPM_PER_RAD_S)
            else:
                tc = 0.0
            tp, tt = fluid(wp, wt)
            shaft = k_s * phi + c_s * (wt - wv)
            return (
                (t_engine - pump_load - tp - tc) * inv_jp,
                (tt + tc - shaft) * inv_jt,
                wt - wv,
                (shaft - road(wv, grade) - out_load) * inv_jv,
            )

        misfire = inputs.misfire_every
        torque = self.engine.torque
        t_engine = 0.0
        x0, x1, x2, x3 = st.omega_p, st.omega_t, st.twist, st.omega_v
        isfinite = math.isfinite
        for _ in range(n):
            if not (isfinite(x0) and isfinite(x1) and isfinite(x2) and isfinite(x3)):
                break  # reported below; the crank angle of a non-finite speed has no firing event
            wp0, wt0 = x0, x1
            th = self.theta_p
            te0 = torque(th, mean, misfire)
            te_half = torque(th + 0.5 * h * wp0, mean, misfire)
            t_engine = torque(th + h * wp0, mean, misfire)
            hh = 0.5 * h
            a0, a1, a2, a3 = f(x0, x1, x2, x3, te0)
            b0, b1, b2, b3 = f(x0 + hh * a0, x1 + hh * a1, x2 + hh * a2, x3 + hh * a3, te_half)
            c0, c1, c2, c3 = f(x0 + hh * b0, x1 + hh * b1, x2 + hh * b2, x3 + hh * b3, te_half)
            d0, d1, d2, d3 = f(x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, t_engine)
            h6 = h / 6.0
            x0 += h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            x1 += h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x2 += h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            x3 += h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
            t0 = self.time
            self.time = t0 + h
            th_p0, th_t0 = self.theta_p, self.theta_t
            self.theta_p += 0.5 * h * (wp0 + x0)
            self.theta_t += 0.5 * h * (wt0 + x1)
            self.pump_sensor.advance(t0, th_p0, wp0, self.time, self.theta_p, x0)
            self.turbine_sensor.advance(t0, th_t0, wt0, self.time, self.theta_t, x1)
        if not (isfinite(x0) and isfinite(x1) and isfinite(x2) and isfinite(x3)):
            raise PlantDivergedError(f"the K-factor plant diverged at t = {self.time:.3f} s (state {(x0, x1, x2, x3)})")
        st.omega_p, st.omega_t, st.twist, st.omega_v = x0, x1, x2, x3
        dwp, dwt, _, _ = f(x0, x1, x2, x3, t_engine)
        t_c = self.clutch_torque(pressure, x0 - x1, inputs)
        tr = self.truth
        tr.time = self.time
        tr.omega_p, tr.omega_t, tr.omega_s, tr.flow = x0, x1, 0.0, 0.0
        tr.clutch_torque = t_c
        tr.clutch_pressure = pressure
        tr.engine_torque = t_engine
        tr.engine_mean_torque = mean
        tr.stator_held = True
        tr.slip_disturbance = self._slip_disturbance(dwp - dwt, t_c)
        tr.measured_pump = self.pump_sensor.sample(self.time)
        tr.measured_turbine = self.turbine_sensor.sample(self.time)
        return tr

    def _slip_disturbance(self, slip_acceleration: float, clutch_torque: float) -> float:
        """True slip acceleration (rad/s^2) minus the nominal linear prediction, as clutch-torque
        equivalent, N m (see the class notes)."""
        st = self.state
        c0, c1, c2, e01 = self._nom_slip_row
        s0, s1, s2 = self._nom_stator
        omega_s = s0 * st.omega_p + s1 * st.omega_t + s2
        nominal = c0 * st.omega_p + c1 * st.omega_t + c2 * omega_s + e01 - self._nom_k * clutch_torque
        return (slip_acceleration - nominal) / self._nom_k

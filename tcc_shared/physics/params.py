"""Typed, frozen, validated parameter objects, SI units, each value with its unit and source.

The TCU designs from :class:`NominalModel` (its own knowledge of the driveline); the plant emulator
starts from the same objects and may perturb them (``--mismatch``).  Nothing here reads files or the
environment.

Sources
-------
* **Table 2.1** of the thesis (Honda CR-V converter).  Converted to SI; angles to radians.
* **Hrovat & Tobler (1985)** and the MIT-licensed model IdahoLabResearch/Type_5_Wind_Turbine_Drivetrain
  (``Type_5_Torque_Converter_Initialization.m``, citing Adibi Asl 2014) for the *inlet* blade angles that
  Table 2.1 lacks but the shock-loss term of P_L needs.
* **ultimate-nag52-fw** (``src/torque_converter.cpp``, Mercedes 722.6): lock pressure 1.4-1.7 bar, prefill
  about 0.5 bar, system maximum about 15 bar -- used to size the clutch of Table 2.2 (no values there).

Resolutions of the seed's inconsistencies (decided, see design notes §2)
------------------------------------------------------------------------
* Table 2.1 labels ``a_t = -59.04 deg`` as a *stator* exit angle; in (2.1)-(2.9) it is the turbine exit
  angle.  We use it as the turbine exit angle.
* Table 2.1 gives ``R_s = 0.066 m`` and ``a_s = 59.54 deg``; Adibi Asl / Hrovat list 0.0605 m and 64.96 deg.
  We keep **Table 2.1's values** because the thesis' linear model (2.27) -- which is what the thesis'
  results come from -- is built from them; the alternatives are recorded here so a study can swap them.
* Torques in Table 2.1 are listed in lb-ft; every equation here is SI (N·m).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from tcc_shared.errors import ConfigError


def _param(default: float, unit: str, source: str, *, positive: bool = True) -> Any:
    return field(default=default, metadata={"unit": unit, "source": source, "positive": positive})


class _Validated:
    """Mixin: every float field must be finite (and > 0 where the field says so)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if not math.isfinite(value):
                raise ConfigError(f"{type(self).__name__}.{f.name} must be finite, got {value!r}")
            if f.metadata.get("positive", False) and value <= 0.0:
                unit = f.metadata.get("unit", "")
                raise ConfigError(f"{type(self).__name__}.{f.name} must be > 0 {unit}, got {value!r}")

    def replace(self, **changes: float) -> Any:
        """Return a copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def describe(self) -> list[tuple[str, float, str, str]]:
        """Rows ``(name, value, unit, source)`` for documentation and reports."""
        return [
            (f.name, getattr(self, f.name), f.metadata.get("unit", ""), f.metadata.get("source", ""))
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
        ]


@dataclass(frozen=True)
class TorqueConverterParams(_Validated):
    """Table 2.1 (thesis), SI.  Angles in rad.  Inlet angles from Adibi Asl via the INL model."""

    rho: float = _param(840.0, "kg/m^3", "Table 2.1 fluid density")
    flow_area: float = _param(0.0097, "m^2", "Table 2.1 flow area A")
    r_pump: float = _param(0.11, "m", "Table 2.1 pump (exit) radius R_p")
    r_turbine: float = _param(0.066, "m", "Table 2.1 turbine (exit) radius R_t")
    r_stator: float = _param(0.066, "m", "Table 2.1 stator (exit) radius R_s (Adibi Asl: 0.0605)")
    a_pump: float = _param(math.radians(18.01), "rad", "Table 2.1 pump exit angle a_p", positive=False)
    a_turbine: float = _param(
        math.radians(-59.04), "rad", "Table 2.1 a_t (labelled 'stator', is the turbine exit)", positive=False
    )
    a_stator: float = _param(
        math.radians(59.54), "rad", "Table 2.1 stator exit angle a_s (Hrovat: 64.96 deg)", positive=False
    )
    b_pump: float = _param(math.radians(-9.47), "rad", "Adibi Asl 2014 pump inlet angle", positive=False)
    b_turbine: float = _param(math.radians(60.17), "rad", "Adibi Asl 2014 turbine inlet", positive=False)
    b_stator: float = _param(math.radians(0.32), "rad", "Adibi Asl 2014 stator inlet angle", positive=False)
    i_pump: float = _param(0.092, "kg m^2", "Table 2.1 pump inertia I_p")
    i_turbine: float = _param(0.026, "kg m^2", "Table 2.1 turbine inertia I_t")
    i_stator: float = _param(0.012, "kg m^2", "Table 2.1 stator inertia I_s")
    fluid_length: float = _param(0.28, "m", "Table 2.1 fluid inertia length L_f")
    c_shock: float = _param(1.0, "-", "Table 2.1 shock loss coefficient C_sh")
    c_friction: float = _param(0.25, "-", "Table 2.1 frictional loss coefficient C_f")
    s_pump: float = _param(-0.001, "m^2", "Table 2.1 pump design constant S_p", positive=False)
    s_turbine: float = _param(-0.00002, "m^2", "Table 2.1 turbine design constant S_t", positive=False)
    s_stator: float = _param(0.002, "m^2", "Table 2.1 stator design constant S_s", positive=False)
    q_linearization: float = _param(0.032, "m^3/s", "Section 2.3 linearization flow constant")


@dataclass(frozen=True)
class ClutchParams(_Validated):
    """Table 2.2 (symbols only in the thesis): values chosen here, (2.5) T = mu n r (A p - F_s) tanh(ds/alpha).

    Sizing: a single-plate lock-up clutch with friction lining on both faces (n = 2), mean radius 0.1 m,
    paper-on-steel mu = 0.12 in ATF (0.1-0.15 typical), annular apply piston of 0.025 m^2
    (r_o = 0.12 m, r_i = 0.08 m).  The return spring preload equals 0.5 bar of apply pressure (the 722.6
    prefill), so torque capacity starts there; 1.7 bar (722.6 lock pressure) then gives 72 N·m, and the
    15 bar system maximum 870 N·m -- several times engine torque, as lock-up clutches are sized.
    ``alpha`` (rad/s) smooths the friction sign through zero slip; 1 rad/s (9.5 RPM) keeps tanh > 0.99 at
    the 25 RPM smallest slip target while keeping the model integrable at 0.5 ms.
    """

    mu: float = _param(0.12, "-", "ATF paper-on-steel lining, 0.1-0.15")
    n_surfaces: float = _param(2.0, "-", "single plate, both faces lined")
    mean_radius: float = _param(0.10, "m", "design notes §2: mean radius about 0.1 m")
    piston_area: float = _param(0.025, "m^2", "annulus r_o 0.12 m, r_i 0.08 m")
    spring_force: float = _param(1250.0, "N", "0.5 bar prefill x piston area (722.6 prefill)")
    alpha: float = _param(1.0, "rad/s", "tanh slip scaling of (2.5), chosen")
    p_max: float = _param(15.0e5, "Pa", "722.6 system maximum about 15 bar")

    @property
    def torque_per_newton(self) -> float:
        """mu n r: clutch torque per net apply force, N·m/N."""
        return self.mu * self.n_surfaces * self.mean_radius


@dataclass(frozen=True)
class DrivelineParams(_Validated):
    """Engine and vehicle side the thesis holds constant (T_p, T_t): needed for a physical plant.

    Engine: 4-cylinder 4-stroke; crank + flexplate + reciprocating inertia about 0.1 kg m^2 (typical 1.5-2 L
    petrol engine without a flywheel, as on automatics).  Vehicle: Honda CR-V class, 1600 kg, 0.35 m wheel
    radius, gear 1.0 x final drive 4.0 (so 1500 RPM is about 50 km/h, the low-speed cruise the thesis
    targets), rolling resistance 0.012, C_d A = 0.86 m^2, air 1.2 kg/m^3.
    """

    i_engine: float = _param(0.10, "kg m^2", "crank+flexplate, 4-cyl petrol, typical")
    vehicle_mass: float = _param(1600.0, "kg", "CR-V class curb + driver")
    wheel_radius: float = _param(0.35, "m", "215/70 R16 rolling radius")
    gear_ratio: float = _param(1.0, "-", "4th gear (direct)")
    final_drive: float = _param(4.0, "-", "typical final drive")
    rolling_coeff: float = _param(0.012, "-", "passenger tyre on asphalt")
    drag_area: float = _param(0.86, "m^2", "C_d 0.33 x frontal 2.6 m^2")
    air_density: float = _param(1.2, "kg/m^3", "ISA sea level")
    gravity: float = _param(9.81, "m/s^2", "standard")
    driveline_efficiency: float = _param(0.95, "-", "gearbox + final drive")
    i_gearbox: float = _param(0.05, "kg m^2", "gearbox input side (clutch drums, shafts), typical")
    shaft_stiffness: float = _param(
        940.0, "N m/rad", "half-shafts ~15 kN m/rad at the wheels, reflected by 1/i^2 (plant only)"
    )
    shaft_damping_ratio: float = _param(0.1, "-", "driveline torsional damping ratio (plant only)")

    @property
    def overall_ratio(self) -> float:
        """Turbine revolutions per wheel revolution."""
        return self.gear_ratio * self.final_drive

    @property
    def reflected_vehicle_inertia(self) -> float:
        """Vehicle mass reflected to the turbine shaft, kg m^2: m r_w^2 / i^2."""
        return self.vehicle_mass * self.wheel_radius**2 / self.overall_ratio**2

    def road_load_torque(self, omega_turbine: float, grade: float = 0.0) -> float:
        """Road load at the turbine shaft, N·m, for turbine speed ``omega_turbine`` rad/s.

        Rolling + aerodynamic drag + grade (rise/run), through the overall ratio and driveline efficiency.
        """
        v = omega_turbine * self.wheel_radius / self.overall_ratio
        weight = self.vehicle_mass * self.gravity
        force = weight * self.rolling_coeff + 0.5 * self.air_density * self.drag_area * v * abs(v)
        force += weight * grade
        return force * self.wheel_radius / (self.overall_ratio * self.driveline_efficiency)


@dataclass(frozen=True)
class ActuatorParams(_Validated):
    """The TCU's nominal model of its own apply circuit: command -> dead time -> first-order lag.

    A TCU supplier characterises its variable-force solenoid and apply chamber on the bench; these are
    such calibration values (order of 20 ms lag and a few ms dead time, see
    :mod:`plant_emulator.hydraulics`).  The thesis' designs assume the clutch torque acts at once; the
    TCU uses this model to predict the torque actually applied and to lead its feed-forward."""

    time_constant: float = _param(0.020, "s", "VFS + apply chamber lag, bench calibration")
    delay: float = _param(0.005, "s", "solenoid + spool dead time, bench calibration", positive=False)


@dataclass(frozen=True)
class NominalModel(_Validated):
    """What a TCU knows of its driveline: converter, clutch, the inertias on both shafts, its actuator."""

    converter: TorqueConverterParams = field(default_factory=TorqueConverterParams)
    clutch: ClutchParams = field(default_factory=ClutchParams)
    driveline: DrivelineParams = field(default_factory=DrivelineParams)
    actuator: ActuatorParams = field(default_factory=ActuatorParams)

    @property
    def pump_side_inertia(self) -> float:
        """Engine + pump inertia, kg m^2."""
        return self.converter.i_pump + self.driveline.i_engine

    @property
    def turbine_side_inertia(self) -> float:
        """Turbine + gearbox + reflected vehicle inertia (rigid driveline), kg m^2."""
        return self.converter.i_turbine + self.driveline.i_gearbox + self.driveline.reflected_vehicle_inertia

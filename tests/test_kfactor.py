"""The K-factor plant: equilibrium, sign sanity, every PlantInputs field, determinism; Engine misfires."""

from __future__ import annotations

import inspect
import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from plant_emulator.engine import Engine, EngineParams
from plant_emulator.inputs import NO_INPUTS, PlantInputs
from plant_emulator.kfactor import KFactorConfig, KFactorPlant
from plant_emulator.plant import Plant, PlantDivergedError, PlantTruth
from tcc_shared.errors import ConfigError
from tcc_shared.physics.params import NominalModel
from tcc_shared.units import RPM_PER_RAD_S, rpm_to_rad_s

DT = 1e-3


def run(
    plant: KFactorPlant,
    seconds: float,
    pressure: float = 0.0,
    torque: float | None = None,
    inputs: PlantInputs = NO_INPUTS,
) -> np.ndarray:
    """Rows (pump RPM, turbine RPM, clutch torque, applied pressure, crank torque, mean torque)."""
    rows = []
    for _ in range(round(seconds / DT)):
        tr = plant.step(DT, pressure, torque, inputs)
        rows.append(
            (
                tr.omega_p * RPM_PER_RAD_S,
                tr.omega_t * RPM_PER_RAD_S,
                tr.clutch_torque,
                tr.clutch_pressure,
                tr.engine_torque,
                tr.engine_mean_torque,
            )
        )
    return np.array(rows)


def plant(pump: float = 1500.0, slip: float = 300.0, seed: int = 0) -> KFactorPlant:
    return KFactorPlant(KFactorConfig(initial_pump_rpm=pump, initial_slip_rpm=slip, seed=seed))


# -- equilibrium -----------------------------------------------------------------------------------


@pytest.mark.parametrize("slip", [300.0, 50.0])
def test_open_clutch_steady_state_holds(slip: float) -> None:
    pl = plant(1500.0, slip)
    op = pl.operating_point
    assert op.turbine_torque == pytest.approx(pl.params.road_load_torque(op.omega_t, pl.grade))
    log = run(pl, 1.0)
    # 40 ms moving average = 3 firing periods of the V6 at 1500 RPM (75 Hz)
    window = np.ones(40) / 40.0
    pump_avg = np.convolve(log[:, 0], window, mode="valid")
    turbine_avg = np.convolve(log[:, 1], window, mode="valid")
    assert np.max(np.abs(pump_avg - 1500.0)) < 5.0
    assert np.max(np.abs(turbine_avg - (1500.0 - slip))) < 3.0
    assert abs(log[-200:, 0].mean() - 1500.0) < 3.0
    assert np.all(log[:, 2] == 0.0)  # clutch open
    assert np.ptp(log[:, 0]) > 5.0  # the firing pulses are there


def test_truth_and_interface_match_plant() -> None:
    keys = list(inspect.signature(KFactorPlant.step).parameters)
    assert keys == list(inspect.signature(Plant.step).parameters)
    pl = plant()
    assert isinstance(pl.truth, PlantTruth)
    assert pl.speed_target == pytest.approx(rpm_to_rad_s(1200.0))
    assert pl.truth.measured_pump == pytest.approx(rpm_to_rad_s(1500.0), rel=0.01)  # sensors primed
    assert pl.truth.measured_turbine == pytest.approx(rpm_to_rad_s(1200.0), rel=0.01)
    tr = pl.step(DT, 0.0)
    assert tr is pl.truth and tr.time == pytest.approx(DT)
    assert tr.omega_s == 0.0 and tr.flow == 0.0 and tr.stator_held
    assert math.isfinite(tr.slip_disturbance)
    assert (pl.state.omega_p, pl.state.omega_t) == (tr.omega_p, tr.omega_t)


def test_reset_reproduces_the_run() -> None:
    pl = plant(seed=2)
    first = run(pl, 0.3, pressure=2.0e5, inputs=PlantInputs(misfire_every=4))
    pl.reset()
    assert pl.time == 0.0
    assert pl.state.omega_p == pytest.approx(rpm_to_rad_s(1500.0))
    second = run(pl, 0.3, pressure=2.0e5, inputs=PlantInputs(misfire_every=4))
    assert np.array_equal(first, second)


def test_determinism_for_a_seed() -> None:
    def trace(seed: int) -> list[tuple[float, ...]]:
        pl = plant(seed=seed)
        out: list[tuple[float, ...]] = []
        for _ in range(300):
            tr = pl.step(DT, 1.8e5, None, PlantInputs(misfire_every=5))
            out.append((tr.omega_p, tr.omega_t, tr.measured_pump, tr.measured_turbine, tr.engine_torque))
        return out

    assert trace(3) == trace(3)
    assert trace(3) != trace(4)


# -- parameter set: not the nominal model ------------------------------------------------------------


def test_parameters_differ_from_the_nominal_model() -> None:
    pl = plant()
    p = pl.params
    nominal = NominalModel()
    c = nominal.clutch
    nominal_gain = c.torque_per_newton * c.piston_area
    assert nominal_gain == pytest.approx(6.0e-4)
    assert 0.65 <= p.torque_per_pascal / nominal_gain <= 0.80
    assert abs(p.kiss_pressure - c.spring_force / c.piston_area) > 5e3
    assert 0.16 <= pl.j_pump <= 0.22 and abs(pl.j_pump - nominal.pump_side_inertia) > 0.01
    assert abs(pl.j_turbine - (nominal.converter.i_turbine + nominal.driveline.i_gearbox)) > 0.01
    assert p.hydraulics.time_constant >= 0.025 and p.hydraulics.delay >= 0.006
    assert p.engine.cylinders in (4.0, 6.0)
    assert pl.pump_sensor.params.teeth == 60 and pl.pump_sensor.params.missing == 2
    assert pl.turbine_sensor.params.teeth == 36


def test_converter_curves() -> None:
    pl = plant()
    assert 2.0 <= pl.torque_ratio(0.0) <= 2.3
    assert 120.0 <= pl.k_factor(0.0) <= 150.0
    assert pl.torque_ratio(0.9) == 1.0 and pl.k_factor(1.0) == math.inf
    for rpm in (1300.0, 1500.0):
        for slip, lo, hi in ((30.0, 8.0, 13.0), (50.0, 14.0, 20.0)):
            tp, tt = pl.fluid_torques(rpm_to_rad_s(rpm), rpm_to_rad_s(rpm - slip))
            assert lo <= tp <= hi and tt == tp, (rpm, slip, tp)
    assert pl.fluid_torques(150.0, 150.0) == (0.0, 0.0)
    # efficiency never above 1; torque falls with speed ratio; overrun mirrored with less capacity
    wp = rpm_to_rad_s(1500.0)
    ratios = np.linspace(0.0, 0.999, 200).tolist()
    torques = [pl.fluid_torques(wp, sr * wp) for sr in ratios]
    assert all(tt * sr <= tp + 1e-9 for (tp, tt), sr in zip(torques, ratios, strict=True))
    assert all(a[0] >= b[0] for a, b in itertools.pairwise(torques))
    tp, tt = pl.fluid_torques(rpm_to_rad_s(1450.0), rpm_to_rad_s(1500.0))
    drive, _ = pl.fluid_torques(rpm_to_rad_s(1500.0), rpm_to_rad_s(1450.0))
    assert tp == tt and -drive < tp < 0.0


# -- clutch sign and pressure -------------------------------------------------------------------------


def test_clutch_torque_sign_and_kiss_point() -> None:
    pl = plant()
    p = pl.params
    kiss = p.kiss_pressure
    assert pl.clutch_torque(kiss - 1.0, 10.0) == 0.0
    t = pl.clutch_torque(kiss + 1.0e5, 10.0)
    assert t == pytest.approx(p.torque_per_pascal * 1.0e5 * math.tanh(10.0 / p.alpha))
    assert pl.clutch_torque(kiss + 1.0e5, -10.0) == pytest.approx(-t)
    assert pl.clutch_torque(kiss + 1.0e5, 0.0) == 0.0


def test_more_pressure_less_slip_and_clutch_loads_the_pump() -> None:
    slips = []
    for pressure in (1.5e5, 2.5e5):
        log = run(plant(), 1.0, pressure=pressure)
        slips.append(log[-100:, 0].mean() - log[-100:, 1].mean())
        assert np.all(log[:, 2] >= 0.0)  # pump faster than turbine: the clutch loads the pump
    assert slips[1] < slips[0] < 300.0
    log = run(plant(), 1.0, pressure=14e5)  # full line pressure: locks, stays stable
    assert np.all(np.isfinite(log))
    assert abs(log[-100:, 0].mean() - log[-100:, 1].mean()) < 3.0


# -- every PlantInputs field ---------------------------------------------------------------------------


def pair(inputs: PlantInputs, seconds: float = 0.3, pressure: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The same run without and with ``inputs`` (engine torque fixed at the equilibrium: no driver)."""
    base, other = plant(), plant()
    torque = base.operating_point.pump_torque
    return run(base, seconds, pressure, torque), run(other, seconds, pressure, torque, inputs)


def test_engine_torque_delta_speeds_the_pump_up() -> None:
    base, other = pair(PlantInputs(engine_torque_delta=20.0))
    assert other[-1, 5] == pytest.approx(base[-1, 5] + 20.0)
    assert other[-1, 0] > base[-1, 0] + 30.0


def test_pump_load_slows_the_pump() -> None:
    base, other = pair(PlantInputs(pump_load=20.0))
    assert other[-1, 0] < base[-1, 0] - 30.0
    assert other[-1, 5] == base[-1, 5]  # the ECM does not know


def test_output_torque_and_grade_slow_the_turbine() -> None:
    base, other = pair(PlantInputs(output_torque=40.0))
    assert other[-1, 1] < base[-1, 1] - 5.0
    base, other = pair(PlantInputs(grade_delta=0.03))
    assert other[-1, 1] < base[-1, 1] - 5.0


def test_friction_scale_scales_the_clutch_torque() -> None:
    pl = plant()
    p = pl.params.kiss_pressure + 1.5e5
    assert pl.clutch_torque(p, 20.0, PlantInputs(friction_scale=0.7)) == pytest.approx(0.7 * pl.clutch_torque(p, 20.0))
    base, other = pair(PlantInputs(friction_scale=0.7), seconds=0.08, pressure=3.0e5)
    assert other[-1, 2] / base[-1, 2] == pytest.approx(0.7, abs=0.01)
    sloped = PlantInputs(friction_slope=-0.2)
    assert pl.clutch_torque(p, rpm_to_rad_s(50.0), sloped) > pl.clutch_torque(p, rpm_to_rad_s(50.0))


def test_hydraulic_gain_scales_the_apply_pressure() -> None:
    base, other = pair(PlantInputs(hydraulic_gain=0.8), seconds=0.1, pressure=3.0e5)
    assert np.allclose(other[:, 3], 0.8 * base[:, 3], rtol=1e-12, atol=0.0)
    assert 0.0 < other[-1, 2] < base[-1, 2]


def test_kiss_offset_shifts_the_kiss_point() -> None:
    pl = plant()
    kiss = pl.params.kiss_pressure
    shifted = PlantInputs(kiss_offset=20e3)
    assert pl.clutch_torque(kiss + 10e3, 20.0) > 0.0
    assert pl.clutch_torque(kiss + 10e3, 20.0, shifted) == 0.0
    drop = pl.clutch_torque(kiss + 1e5, 20.0) - pl.clutch_torque(kiss + 1e5, 20.0, shifted)
    assert drop == pytest.approx(pl.params.torque_per_pascal * 20e3 * math.tanh(20.0 / pl.params.alpha))
    base, other = pair(shifted, seconds=0.3, pressure=kiss + 10e3)
    assert base[-1, 2] > 0.0 and np.all(other[:, 2] == 0.0)


def test_misfire_slows_the_pump_and_lowers_the_mean_crank_torque() -> None:
    n = 3
    base, other = pair(PlantInputs(misfire_every=n), seconds=0.6)
    mean = base[0, 5]
    assert other[-1, 0] < base[-1, 0] - 20.0
    # crank torque sampled every 1 ms over ~45 firing periods: the pulses average out
    drop = base[:, 4].mean() - other[:, 4].mean()
    assert drop == pytest.approx(mean / n, rel=0.15)


# -- the engine's misfire extension -----------------------------------------------------------------


class _EngineBefore:
    """Engine.torque as it was before the misfire argument (reference for bit-identity)."""

    def __init__(self, params: EngineParams, seed: int) -> None:
        self.p = params
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE9]))
        self.event = -1
        self.gain = 1.0

    def torque(self, crank_angle: float, mean_torque: float) -> float:
        p = self.p
        phase = p.cylinders / 2.0 * crank_angle
        event = math.floor(phase / (2.0 * math.pi))
        if event != self.event:
            self.event = event
            self.gain = 1.0 + p.cycle_cov * float(self.rng.standard_normal())
        amplitude = (p.gas_pulse_ratio * max(mean_torque, 0.0) + p.pulse_offset) * self.gain
        return mean_torque + amplitude * math.cos(phase)


@pytest.mark.parametrize("params", [EngineParams(), EngineParams(cylinders=6.0, cycle_cov=0.1)])
def test_engine_torque_without_misfire_is_bit_identical(params: EngineParams) -> None:
    angles = np.cumsum(np.full(3000, 0.157))
    means = 40.0 + 60.0 * np.sin(angles / 7.0)
    ref, default, zero = _EngineBefore(params, 5), Engine(params, 5), Engine(params, 5)
    for a, m in zip(angles.tolist(), means.tolist(), strict=True):
        r = ref.torque(a, m)
        assert default.torque(a, m) == r
        assert zero.torque(a, m, 0) == r


@pytest.mark.parametrize("n", [2, 4, 7])
def test_engine_misfire_drops_one_combustion_in_n(n: int) -> None:
    params = replace(EngineParams(), cylinders=6.0)
    firings = 840  # a multiple of every n
    per_event = 64
    angles = (np.arange(firings * per_event) + 0.5) * (2.0 * math.pi / 3.0) / per_event
    healthy, misfiring = Engine(params, 1), Engine(params, 1)
    t_ok = np.array([healthy.torque(a, 80.0) for a in angles])
    t_mf = np.array([misfiring.torque(a, 80.0, n) for a in angles])
    assert t_ok.mean() - t_mf.mean() == pytest.approx(80.0 / n, rel=0.01)
    events = t_mf.reshape(firings, per_event)
    # a misfiring event: no combustion, only the inertia pulse around zero
    assert abs(events[n - 1].mean()) < 0.5 and np.ptp(events[n - 1]) < 2.5 * params.pulse_offset
    # negative mean (engine braking): no combustion to lose
    coast = Engine(params, 1)
    t_coast = np.array([coast.torque(a, -15.0, n) for a in angles])
    assert t_coast.mean() == pytest.approx(-15.0, abs=0.05)


# -- validation and divergence ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "changes",
    [
        {"initial_pump_rpm": math.nan},
        {"initial_pump_rpm": 200.0},
        {"initial_slip_rpm": 0.0},
        {"initial_slip_rpm": 1500.0},
        {"tick": 0.0},
        {"seed": -1},
        {"driver_time_constant": 0.0},
    ],
)
def test_bad_config_is_rejected(changes: dict[str, float]) -> None:
    with pytest.raises(ConfigError):
        KFactorConfig(**changes)  # type: ignore[arg-type]


def test_non_finite_state_raises_diverged() -> None:
    pl = plant()
    pl.step(DT, 0.0)
    pl.state.omega_t = math.nan
    with pytest.raises(PlantDivergedError):
        pl.step(DT, 2.0e5)

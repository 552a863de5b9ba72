import math

import numpy as np
import pytest

from plant_emulator.plant import Plant, PlantConfig
from plant_emulator.torque_converter import steady_point
from tcc_shared.physics.params import TorqueConverterParams

RPM = 2 * math.pi / 60
TC = TorqueConverterParams()


def test_measured_design_figures_are_reproduced():
    stall = steady_point(TC, 1600 * RPM, 0.0)
    assert stall.torque_ratio == pytest.approx(2.45, abs=0.02)
    assert 1600 / math.sqrt(stall.pump_torque) == pytest.approx(162, abs=2)  # K factor
    assert stall.q == pytest.approx(0.086, abs=0.002)
    slipping = steady_point(TC, 1600 * RPM, 0.975 * 1600 * RPM)
    assert 0.009 < slipping.q < 0.013 and 12 < slipping.pump_torque < 16


@pytest.mark.parametrize("sr", np.linspace(0.0, 0.99, 23))
def test_physical_sanity_over_the_speed_ratio(sr):
    p = steady_point(TC, 1500 * RPM, sr * 1500 * RPM)
    assert p.omega_s >= 0.0
    if p.stator_held:
        assert p.torque_ratio >= 1.0 - 1e-9
    else:
        assert p.torque_ratio == pytest.approx(1.0, abs=1e-6)  # freewheeling stator: no reaction
    losses = p.pump_torque * p.omega_p - p.turbine_torque * p.omega_t
    assert losses >= -1e-9
    assert p.stator_held == (sr < 0.87)  # coupling point between 0.8 and 0.9


@pytest.mark.parametrize("sr", [0.0, 0.5, 0.95])
def test_pump_torque_scales_with_speed_squared(sr):
    a = steady_point(TC, 1000 * RPM, sr * 1000 * RPM)
    b = steady_point(TC, 2000 * RPM, sr * 2000 * RPM)
    assert b.pump_torque / a.pump_torque == pytest.approx(4.0, rel=1e-6)


def test_one_ms_rk4_matches_a_fine_reference():
    coarse = Plant(PlantConfig(seed=3))
    fine = Plant(PlantConfig(seed=3))
    fine.converter.max_substep = 0.05e-3
    for k in range(1500):
        p = 0.0 if k < 300 else 1.4e5
        coarse.step(1e-3, p)
        fine.step(1e-3, p)
    slip_c = coarse.state.omega_p - coarse.state.omega_t
    slip_f = fine.state.omega_p - fine.state.omega_t
    assert abs(slip_c - slip_f) / RPM < 0.2
    assert abs(coarse.state.q - fine.state.q) < 1e-4


def test_stator_never_negative_in_a_dynamic_run():
    plant = Plant(PlantConfig(level_pct=50, seed=1))
    lows = []
    for k in range(3000):
        plant.step(1e-3, 0.0 if k < 1000 else 1.5e5)
        lows.append(plant.state.omega_s)
    assert min(lows) >= 0.0


def test_a_torus_that_cannot_circulate_is_a_clear_error():
    """A stator radius far beyond the turbine's gives a negative head at every flow: ConfigError with
    the speeds, not scipy's bracketing ValueError."""
    from dataclasses import replace

    from tcc_shared.errors import ConfigError

    odd = replace(TC, r_stator=2.0 * TC.r_turbine)
    with pytest.raises(ConfigError, match="no steady forward flow at pump 1500 RPM"):
        steady_point(odd, 1500 * RPM, 1200 * RPM)


@pytest.mark.parametrize("pct", [20.0, 30.0])
def test_every_mismatched_plant_is_a_working_converter_at_its_start(pct):
    """Pass: 40 seeds per level (seed 5 at 20 % drew a non-circulating torus and crashed before the
    redraw): every perturbed model has steady forward flow at the thesis start, builds a Plant, and is
    the same model when drawn again (a pure function of pct, seed and operating point)."""
    from plant_emulator.plant import perturbed
    from tcc_shared.physics.params import NominalModel

    start = (1500 * RPM, 1200 * RPM)
    for seed in range(40):
        model = perturbed(NominalModel(), pct, seed, operating_point=start)
        assert model == perturbed(NominalModel(), pct, seed, operating_point=start)
        assert steady_point(model.converter, *start).q > 0.0
        Plant(PlantConfig(model=model, seed=seed))


def test_idle_governor_holds_a_coasting_engine_above_stall():
    """Pass: with the clutch open and the engine asked for -15 N·m (a tip-out: drag torque), the crank
    settles within 40 RPM of the 700 RPM idle target and never below 600 RPM (without the governor
    it fell to 0 RPM); above idle the governor gives exactly the request."""
    plant = Plant(PlantConfig())
    pump_rpm = []
    for _ in range(4000):
        truth = plant.step(1e-3, 0.0, engine_mean_torque=-15.0)
        pump_rpm.append(truth.omega_p / RPM)
    settled = np.mean(pump_rpm[-500:])
    print(f"coasting engine: settles at {settled:.0f} RPM, lowest {min(pump_rpm):.0f} RPM")
    assert 660.0 <= settled <= 705.0 and min(pump_rpm) >= 600.0
    assert plant.engine.governed(-15.0, 1500 * RPM) == -15.0


def test_extreme_mismatch_draws_stay_machines_that_integrate():
    """Pass: at 50 % every one of 12 seeds gives blade angles within 85 deg, a stall torque within
    0.1-10x the nominal's, and a plant that integrates its first 0.3 s with the clutch open (seed 1 drew
    a 90 deg turbine inlet, absorbed 0.1 N·m at stall and diverged in 3 ms before those bounds)."""
    from plant_emulator.plant import perturbed
    from tcc_shared.physics.params import NominalModel

    nominal = NominalModel()
    stall = steady_point(nominal.converter, 1500 * RPM, 0.0).pump_torque
    for seed in range(12):
        model = perturbed(nominal, 50.0, seed, operating_point=(1500 * RPM, 1200 * RPM))
        tc = model.converter
        assert max(
            abs(a) for a in (tc.a_pump, tc.a_turbine, tc.a_stator, tc.b_pump, tc.b_turbine, tc.b_stator)
        ) < math.radians(85.0)
        assert 0.1 <= steady_point(tc, 1500 * RPM, 0.0).pump_torque / stall <= 10.0
        plant = Plant(PlantConfig(model=model, seed=seed))
        for _ in range(300):
            truth = plant.step(1e-3, 0.0)
        assert math.isfinite(truth.omega_p) and truth.omega_p > 0.0

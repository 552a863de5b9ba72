"""The speed-holding driver both plants share (pure object): on a pure inertia its loop has both poles at
-1/tau, so a speed offset e0 decays as e0 (1 - t/tau) exp(-t/tau) whatever the constant load; both
plants drive through it."""

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator.driver import SpeedHoldingDriver


@settings(max_examples=20, deadline=None)
@given(st.floats(1.0, 50.0), st.floats(0.5, 5.0), st.floats(-20.0, 20.0), st.floats(-200.0, 200.0))
def test_double_pole_at_minus_one_over_tau_on_a_pure_inertia(inertia, tau, offset, load):
    driver = SpeedHoldingDriver(inertia, tau)
    driver.reset(100.0, load)  # the steady request against the load
    omega, dt = 100.0 + offset, 1e-4
    for k in range(1, round(8 * tau / dt) + 1):
        torque = driver.step(omega, dt)
        omega += (torque - load) / inertia * dt
        if k % 1000 == 0:
            t = k * dt
            expected = offset * (1.0 - t / tau) * math.exp(-t / tau)
            assert abs((omega - 100.0) - expected) <= 2e-3 * abs(offset) + 1e-9


def test_both_plants_drive_through_it():
    from plant_emulator.kfactor import KFactorConfig, KFactorPlant
    from plant_emulator.plant import Plant, PlantConfig

    nominal, kfactor = Plant(PlantConfig()), KFactorPlant(KFactorConfig())
    for plant in (nominal, kfactor):
        assert isinstance(plant.driver, SpeedHoldingDriver)
        assert plant.speed_target == plant.driver.target > 0.0

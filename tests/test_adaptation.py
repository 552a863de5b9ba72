"""Clutch adaptation (pure object): converges to a known gain, stays bounded without excitation, freezes
when told not to learn; the calibration file; the learned gain reaches the output stage in closed loop."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcu.controllers.adaptation import Calibration, ClutchAdaptation
from tcu.converter import CapacityMap
from tcu.errors import ConfigError
from tcu.params import NominalModel

RPM = math.pi / 30
NOMINAL = NominalModel()
NOM = Calibration(6.0e-4, 50e3)


def _adaptation():
    return ClutchAdaptation(NOM, CapacityMap(NOMINAL.converter), NOMINAL.pump_side_inertia)


def _drive(ad, true_gain, seconds, learn=True, seed=0, pressure=lambda t: 1.5e5):
    """Steady slip: the engine torque is what the pump's fluid torque plus the *true* clutch torque need."""
    rng = np.random.default_rng(seed)
    wp, wt = 1450 * RPM, 1410 * RPM
    fluid = ad.map.pump_torque(wp, wt)
    for k in range(round(seconds / 1e-3)):
        p = pressure(k * 1e-3)
        te = fluid + true_gain * (p - NOM.kiss_pa) + rng.normal(0.0, 1.0)
        ad.step(wp + rng.normal(0.0, 0.02), wt, te, p, 1e-3, learn)
    return ad.calibration


@settings(max_examples=12, deadline=None)
@given(st.floats(0.65, 1.45), st.integers(0, 10_000))
def test_converges_to_the_true_gain(ratio, seed):
    cal = _drive(_adaptation(), ratio * NOM.torque_per_pa, 3.0, seed=seed)
    assert cal.torque_per_pa == pytest.approx(ratio * NOM.torque_per_pa, rel=0.03)
    assert cal.kiss_pa == NOM.kiss_pa  # not fitted online (see the module docstring)


def test_frozen_when_not_learning_and_when_the_torque_signal_is_invalid():
    ad = _adaptation()
    assert _drive(ad, 0.7 * NOM.torque_per_pa, 1.0, learn=False) == NOM
    ad.step(150.0, 148.0, math.nan, 1.5e5, 1e-3, True)
    assert ad.calibration == NOM


def test_stays_within_its_band_whatever_the_data():
    ad = _adaptation()
    cal = _drive(ad, 5.0 * NOM.torque_per_pa, 3.0)
    assert cal.torque_per_pa == pytest.approx(ad.band[1] * NOM.torque_per_pa)
    cal = _drive(ad, 0.0, 6.0)
    assert cal.torque_per_pa == pytest.approx(ad.band[0] * NOM.torque_per_pa)


def test_no_excitation_no_drift():
    """Exactly the nominal clutch and a constant pressure: the estimate stays at the nominal."""
    cal = _drive(_adaptation(), NOM.torque_per_pa, 5.0)
    assert cal.torque_per_pa == pytest.approx(NOM.torque_per_pa, rel=0.01)


def test_calibration_file_round_trip_and_errors(tmp_path):
    path = tmp_path / "cal.json"
    assert Calibration.load(path, NOM, (0.5, 1.6)) == NOM  # no file yet: the nominal
    Calibration(4.2e-4, 55e3, 1234).save(path)
    assert Calibration.load(path, NOM, (0.5, 1.6)) == Calibration(4.2e-4, 55e3, 1234)
    path.write_text('{"torque_per_pa": 1.0, "kiss_kpa": 50}')
    with pytest.raises(ConfigError, match="outside"):
        Calibration.load(path, NOM, (0.5, 1.6))
    path.write_bytes(b"\x00\xff garbage")
    with pytest.raises(ConfigError, match="not a tcc-hil calibration"):
        Calibration.load(path, NOM, (0.5, 1.6))


def test_closed_loop_learns_a_weak_clutch_and_the_cli_stores_it(tmp_path, capsys):
    from tcc_tools.study_cli import main

    cal = tmp_path / "clutch.json"
    args = ["run", "--scenario", "hold", "--duration", "5", "--disturbance", "friction:start=0,end=0.001,scale=0.7"]
    assert main([*args, "--calibration", str(cal)]) == 0
    learned = Calibration.load(cal, NOM, (0.5, 1.6))
    assert learned.torque_per_pa == pytest.approx(0.7 * NOM.torque_per_pa, rel=0.05)
    assert learned.updates > 1000
    assert "clutch calibration" in capsys.readouterr().out
    assert main([*args, "--calibration", str(tmp_path / "missing" / "c.json")]) == 2

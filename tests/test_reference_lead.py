"""The tester's slip target led by the loop's lag (:mod:`tcu.controllers.reference`): the staircase
slope, the lag learned on a model with a known lag, its bounds and freezes, the nominal loop's prior,
the calibration file, and the closed loop on the thesis profile."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_shared.errors import ConfigError
from tcc_shared.units import RAD_S_PER_RPM
from tcu.controllers.adaptation import Calibration
from tcu.controllers.reference import ReferenceLead, StaircaseSlope
from tcu.controllers.slip import ControllerConfig, make_slip_controller, nominal_ramp_lag

DT = 1e-3
CYCLE = 0.1


def _staircase(t: float, rate: float, start: float = 1.0, level: float = 40.0) -> float:
    """A ramp from ``start`` s at ``rate`` per s, sampled once per CYCLE (what a 100 ms frame carries)."""
    sent = math.floor(t / CYCLE + 1e-9) * CYCLE
    return level + rate * max(sent - start, 0.0)


def test_staircase_slope_of_a_ramp_a_step_and_a_hold():
    ramp = StaircaseSlope(CYCLE, consecutive=True)
    slopes = [ramp.step(_staircase(k * DT, -15.0), DT) for k in range(2500)]
    assert slopes[900] == 0.0  # before the ramp
    assert slopes[1150] == 0.0  # one change after a hold is not yet a ramp
    assert slopes[1500] == pytest.approx(-15.0, rel=1e-6)
    assert slopes[2400] == pytest.approx(-15.0, rel=1e-6)

    step = StaircaseSlope(CYCLE, consecutive=True)
    seen = [step.step(40.0 if k < 1000 else 30.0, DT) for k in range(1300)]
    assert all(s == 0.0 for s in seen)  # a step gets no slope
    loose = StaircaseSlope(CYCLE, consecutive=False)
    seen = [loose.step(40.0 if k < 1000 else 30.0, DT) for k in range(1300)]
    assert seen[1000] == pytest.approx(-10.0 / 1.0, rel=1e-9)  # its height over the hold
    assert seen[1200] == 0.0  # held for 1.5 cycles: steady again


def _first_order_loop(lead: ReferenceLead, tau: float, rate_rpm_s: float, seconds: float, learn: bool = True) -> float:
    """A slip loop ``tau s' + s = r_ff`` fed the led staircase target; returns its mean error over the
    last second (whole staircase cycles)."""
    slip = 40.0 * RAD_S_PER_RPM
    n = int(seconds / DT)
    err = np.empty(n)
    for k in range(n):
        target = _staircase(k * DT, rate_rpm_s * RAD_S_PER_RPM, level=40.0 * RAD_S_PER_RPM)
        r = target + lead.step(target, slip, DT, learn)
        slip += DT / tau * (r - slip)
        err[k] = slip - target
    return float(err[-1000:].mean())


@pytest.mark.parametrize("tau", [0.05, 0.1, 0.2])
@pytest.mark.parametrize("rate", [-15.0, 20.0])
def test_the_lag_converges_to_a_known_loop_lag(tau, rate):
    """On a first-order loop of lag tau, ramps up or down: the learned lag is tau (the staircase's own
    half-cycle is not the loop's), and the ramp's error is gone."""
    lead = ReferenceLead(prior=0.0, cycle=CYCLE)
    unled = _first_order_loop(ReferenceLead(0.0, CYCLE, learning_time=0.0), tau, rate, 4.0)
    err = _first_order_loop(lead, tau, rate, 4.0)
    assert lead.lag == pytest.approx(tau, abs=0.01)
    assert abs(err) < 0.1 * abs(unled)


def test_no_learning_when_the_shell_forbids_it_or_the_ramp_is_too_slow():
    lead = ReferenceLead(prior=0.05, cycle=CYCLE)
    _first_order_loop(lead, 0.15, -15.0, 3.0, learn=False)
    assert lead.lag == 0.05
    slow = ReferenceLead(prior=0.05, cycle=CYCLE)
    _first_order_loop(slow, 0.15, -0.5 * ReferenceLead.MIN_RATE / RAD_S_PER_RPM, 3.0)
    assert slow.lag == 0.05
    fixed = ReferenceLead(prior=0.05, cycle=CYCLE, learning_time=0.0)
    _first_order_loop(fixed, 0.15, -15.0, 3.0)
    assert fixed.lag == 0.05


@settings(max_examples=60, deadline=None)
@given(
    errors=st.lists(st.floats(-50.0, 50.0), min_size=50, max_size=400),
    rate=st.floats(-40.0, 40.0),
    prior=st.floats(-1.0, 1.0),
)
def test_the_lag_stays_within_its_bounds_whatever_the_error(errors, rate, prior):
    lead = ReferenceLead(prior=prior, cycle=CYCLE)
    assert 0.0 <= lead.lag <= ReferenceLead.MAX_LAG
    for k in range(3000):
        target = _staircase(k * DT, rate * RAD_S_PER_RPM, start=0.0)
        ahead = lead.step(target, target + errors[k % len(errors)], DT, True)
        assert math.isfinite(ahead)
        assert 0.0 <= lead.lag <= ReferenceLead.MAX_LAG


def test_reset_keeps_the_learned_lag_and_forgets_the_ramp():
    lead = ReferenceLead(prior=0.0, cycle=CYCLE)
    _first_order_loop(lead, 0.1, -15.0, 3.0)
    learned = lead.lag
    lead.reset()
    assert lead.lag == learned
    assert lead.step(40.0, 40.0, DT, True) == 0.0  # no slope right after a reset


def test_the_prior_is_the_nominal_loops_lag():
    """The state-feedback designs place the slip pole at 13 rad/s: their nominal lag is about its 77 ms
    (plus what the actuator lead leaves of the actuator); a slower pole lags more, as it must."""
    cfg = ControllerConfig()
    for name in ("idobc", "ddobc"):
        lag = nominal_ramp_lag(name, _nominal(), cfg)
        assert 0.8 / cfg.slip_pole < lag < 1.3 / cfg.slip_pole
    slow = dataclasses.replace(cfg, slip_pole=8.0)
    assert nominal_ramp_lag("idobc", _nominal(), slow) > 1.4 * nominal_ramp_lag("idobc", _nominal(), cfg)
    # the PI's map feed-forward leads a ramp on the design model (-0.09 s there): floored at 0
    assert nominal_ramp_lag("pi", _nominal(), cfg) == 0.0
    assert 0.0 < nominal_ramp_lag("dopc", _nominal(), cfg) < nominal_ramp_lag("idobc", _nominal(), cfg)


def _nominal():  # type: ignore[no-untyped-def]
    from tcc_shared.physics.params import NominalModel

    return NominalModel()


def test_a_stored_lag_is_the_start_and_the_file_checks_it(tmp_path):
    stored = Calibration(6.0e-4, 50e3, 10, reference_lag=0.123)
    ctrl = make_slip_controller("idobc", calibration=stored)
    assert ctrl.reference_lag == 0.123
    assert make_slip_controller("idobc", config=ControllerConfig(reference_lead=False)).reference_lag is None
    path = tmp_path / "cal.json"
    stored.save(path)
    nominal = Calibration(6.0e-4, 50e3)
    assert Calibration.load(path, nominal) == stored
    path.write_text('{"torque_per_pa": 6e-4, "kiss_kpa": 50, "reference_lag_s": 2.0}')
    with pytest.raises(ConfigError, match=r"reference_lag_s = 2 is outside 0\.\.0\.3 s"):
        Calibration.load(path, nominal)


def _thesis_profile(monkeypatch, plant: str, on: bool, calibration: Calibration | None = None):  # type: ignore[no-untyped-def]
    import sys
    from pathlib import Path

    import tcc_tools.runner as runner

    sys.path.insert(0, str(Path(__file__).parents[1] / "tools"))
    from readme_figures import _lp_error_after_entry

    monkeypatch.setattr(runner, "ControllerConfig", functools.partial(ControllerConfig, reference_lead=on))
    r = runner.run_closed_loop(
        runner.RunSpec(controller="idobc", scenario="thesis", plant=plant, calibration=calibration), keep_nodes=True
    )
    lp, w = _lp_error_after_entry(r.data)
    return float(np.sqrt(np.mean(lp[w] ** 2))), r


def test_closed_loop_thesis_profile_on_the_kfactor_plant(monkeypatch):
    """The thesis profile (a 10 RPM step, then 40 -> 25 RPM in 1 s) on the plant the TCU was not designed
    on: the lead learned within the ramp takes the tracking error down by more than a fifth, and the
    calibration it leaves starts the next drive with the learned lag."""
    off, _ = _thesis_profile(monkeypatch, "kfactor", False)
    on, run = _thesis_profile(monkeypatch, "kfactor", True)
    assert on < 0.8 * off
    learned = run.tcu.calibration
    assert learned.reference_lag is not None and learned.reference_lag > 0.05
    assert run.metrics["lockup_events"] == 0 and run.metrics["failsafe_entries"] == 0


def test_a_constant_target_is_untouched(monkeypatch):
    """No ramp, no lead: a held slip with a tip-in is the same run, sample for sample, with and without."""
    import tcc_tools.runner as runner

    out = []
    for on in (False, True):
        monkeypatch.setattr(runner, "ControllerConfig", functools.partial(ControllerConfig, reference_lead=on))
        r = runner.run_closed_loop(
            runner.RunSpec(controller="ddobc", scenario="hold", duration=6.0, disturbances=("tipin",))
        )
        out.append(np.column_stack([r.data["pressure_cmd_kpa"], r.data["pump_rpm"], r.data["turbine_rpm"]]))
    assert np.array_equal(out[0], out[1], equal_nan=True)


def test_the_cli_refuses_a_calibration_with_a_wrong_lag(tmp_path, capsys):
    from tcc_tools.study_cli import main

    path = tmp_path / "cal.json"
    path.write_text('{"format": 1, "torque_per_pa": 6e-4, "kiss_kpa": 50, "reference_lag_s": -0.1}')
    assert main(["run", "--scenario", "hold", "--duration", "1", "--calibration", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reference_lag_s = -0.1 is outside 0..0.3 s" in err[0]

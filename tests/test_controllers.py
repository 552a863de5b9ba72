"""Closed loop on the linear (physical, single-input) model: tracking, settling, no lock-up; and the
thesis-form controllers on the thesis' own model."""

import math

import numpy as np
import pytest

from tcc_shared.physics.linear_model import physical_form, thesis_form
from tcu.controllers.core import equilibrium_state
from tcu.controllers.slip import CONTROLLERS, make_slip_controller
from tcu.controllers.thesis import make_thesis_controller

RPM = 2 * math.pi / 60
SETTLE_S = {"idobc": 0.25, "ddobc": 0.25, "dopc": 0.3, "pi": 0.7}  # stated in the README


def linear_closed_loop(name, seconds=6.0, step_at=3.0, dt=1e-3, torque=80.0):
    m = physical_form()
    ctrl = make_slip_controller(name)
    x = equilibrium_state(m, np.array([1600 * RPM, 1550 * RPM]), np.zeros(1))
    w = np.array([torque, torque])  # engine torque = road load: the momentum mode stays put
    ctrl.reset(x[0], x[1], ctrl.stage.torque_to_pressure(40.0), torque)
    t_axis, slip, target = [], [], []
    for k in range(round(seconds / dt)):
        t = k * dt
        ref = 50.0 if t < step_at else 25.0
        rec = ctrl.step(x[0], x[1], ref * RPM, torque, dt)
        u = ctrl.stage.capacity(rec.pressure)
        x = x + dt * (m.A @ x + m.B[:, 0] * u + m.e + m.G_w @ w)
        t_axis.append(t + dt)
        slip.append((x[0] - x[1]) / RPM)
        target.append(ref)
    return np.array(t_axis), np.array(slip), np.array(target)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_linear_model_tracking_settling_and_no_lockup(name):
    t, slip, _target = linear_closed_loop(name)
    before = (t > 2.5) & (t < 3.0)
    assert np.max(np.abs(slip[before] - 50.0)) < 0.5  # steady state at 50 RPM
    end = t > 5.5
    assert np.max(np.abs(slip[end] - 25.0)) < 0.5  # steady state at 25 RPM
    after = t >= 3.0
    outside = np.flatnonzero(np.abs(slip[after] - 25.0) > 2.0)
    settle = (t[after][outside[-1]] - 3.0) if len(outside) else 0.0
    print(f"{name}: 50 -> 25 RPM settles to +-2 RPM in {settle * 1e3:.0f} ms, min slip {slip[after].min():.1f} RPM")
    assert settle <= SETTLE_S[name]
    assert slip.min() > 5.0


@pytest.mark.parametrize("name", CONTROLLERS)
def test_thesis_form_controllers_track_three_speeds(name):
    m = thesis_form()
    core = make_thesis_controller(name)
    x = np.array([1600.0, 1300.0, 1450.0]) * RPM
    core.reset(x, np.zeros(3))
    dt = 1e-3
    E = m.e + np.array([50.0 / 0.092, -50.0 / 0.026, 0.0])  # engine and load torques, folded into E
    u = np.zeros(3)
    r = np.array([1625.0, 1575.0, 1600.0]) * RPM
    for _ in range(3000):
        u = core.step(x, r, u, 0, dt)
        x = x + dt * (m.A @ x + u + E)
    assert np.max(np.abs(x - r)) / RPM < 0.5


def test_band_below_the_kiss_point_in_drive_only():
    """A negative torque request goes below the nominal stroke pressure down to (1 - tolerance) of it in
    drive, never in coast; the capacity fed back there is 0 (the nominal clutch carries nothing)."""
    from tcc_shared.physics.params import ClutchParams
    from tcu.controllers.output_stage import OutputStage

    stage = OutputStage(ClutchParams(), stroke_tolerance=0.25)
    stage.reset(stage.p_stroke)
    outs = [stage.step(-1e3, 1e-3) for _ in range(10)]
    assert outs[-1].pressure == pytest.approx(0.75 * stage.p_stroke) and outs[-1].saturation == -1
    assert all(o.applied_torque == 0.0 for o in outs)
    mild = stage.torque_to_pressure(-3.0)
    assert 0.75 * stage.p_stroke < mild < stage.p_stroke  # linear, not a jump to the floor
    coast = OutputStage(ClutchParams(), stroke_tolerance=0.25)
    coast.reset(coast.p_stroke)
    out = coast.step(-1e3, 1e-3, drive=False)
    assert out.pressure == coast.p_stroke and out.saturation == -1


def test_a_low_kiss_point_does_not_drag_the_slip_to_lockup(monkeypatch):
    """Pass: on a plant whose real kiss point is 40 kPa against the TCU's nominal 50 kPa (30 % mismatch,
    seed 0, cruise, 10 % disturbance), the band below the kiss point keeps lock-ups at <= 3; floored at
    the nominal kiss point the same run has many times more (measured 37): the clutch drags the slip
    through zero while the controller asks for less torque than the floor gives."""
    import functools

    from tcc_tools import runner
    from tcc_tools.runner import RunSpec, run_closed_loop
    from tcu.controllers.slip import ControllerConfig

    spec = RunSpec(controller="idobc", level_pct=10.0, seed=0, mismatch_pct=30.0, scenario="cruise")
    with_band = run_closed_loop(spec).metrics
    monkeypatch.setattr(runner, "ControllerConfig", functools.partial(ControllerConfig, stroke_tolerance=0.0))
    floored = run_closed_loop(spec).metrics
    print(f"low kiss point: lock-ups {with_band['lockup_events']} with the band, {floored['lockup_events']} floored")
    assert with_band["lockup_events"] <= 3 and floored["lockup_events"] >= 4 * max(with_band["lockup_events"], 1)
    assert with_band["tracking_rms_rpm"] < floored["tracking_rms_rpm"]

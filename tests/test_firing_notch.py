"""The engine-order notch on the measured speeds (tcu/controllers/firing.py): the filter's properties,
its depth schedule, what it does to the loops' sensitivity on the nominal model, and a closed loop at
low engine speed with and without it."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_shared.errors import ConfigError
from tcc_tools.margins import sensitivity
from tcc_tools.runner import RunSpec, run_closed_loop
from tcu.controllers.firing import FiringNotch
from tcu.controllers.slip import ControllerConfig, make_slip_controller

RPM = math.pi / 30.0
DT = 1e-3


def _run_sine(notch: FiringNotch, engine_rpm: float, line_hz: float, amplitude: float, seconds: float) -> np.ndarray:
    """Turbine speed = a constant plus a sine at ``line_hz``; the pump speed (the notch's frequency
    reference) held at ``engine_rpm``.  Returns the filtered turbine speed's last half."""
    wp, wt0 = engine_rpm * RPM, (engine_rpm - 40.0) * RPM
    notch.reset(wp, wt0)
    n = round(seconds / DT)
    out = np.empty(n)
    for k in range(n):
        wt = wt0 + amplitude * math.sin(2.0 * math.pi * line_hz * k * DT)
        out[k] = notch.step(wp, wt, DT)[1] - wt0
    return out[n // 2 :]


@given(
    engine_rpm=st.floats(300.0, 3000.0),
    wp_offset=st.floats(-5.0, 5.0),
    slip=st.floats(0.0, 30.0),
)
@settings(max_examples=60, deadline=None)
def test_a_constant_speed_passes_exactly_at_every_frequency(engine_rpm, wp_offset, slip):
    """Unit DC gain whatever the notch frequency: after a change of engine speed a steady input comes
    out as it went in (no steady error from the filter, on or off)."""
    notch = FiringNotch()
    notch.reset(1500.0 * RPM, 1450.0 * RPM)
    wp, wt = engine_rpm * RPM + wp_offset, engine_rpm * RPM - slip
    for _ in range(3000):
        yp, yt = notch.step(wp, wt, DT)
    assert yp == pytest.approx(wp, rel=1e-12, abs=1e-9)
    assert yt == pytest.approx(wt, rel=1e-12, abs=1e-9)


def test_the_firing_line_is_removed_where_the_notch_has_full_depth():
    """At 690 RPM a four-cylinder engine fires at 23 Hz: a line there is attenuated by more than 30 dB,
    a line an octave below passes with at most a few per cent lost."""
    f_fire = 2.0 * 690.0 / 60.0
    on_line = _run_sine(FiringNotch(), 690.0, f_fire, 1.0, 2.0)
    below = _run_sine(FiringNotch(), 690.0, f_fire / 4.0, 1.0, 2.0)
    assert np.max(np.abs(on_line)) < 10 ** (-30 / 20)
    assert np.max(np.abs(below)) > 0.9


@given(engine_rpm=st.floats(850.0, 6000.0), amplitude=st.floats(0.1, 50.0))
@settings(max_examples=40, deadline=None)
def test_above_the_band_the_speeds_pass_bit_for_bit(engine_rpm, amplitude):
    """Above ``max_hz`` of firing frequency (840 RPM with two firings per revolution) the notch is out:
    the speeds come out unchanged, so the loop keeps its design margins."""
    notch = FiringNotch()
    wp, wt = engine_rpm * RPM, (engine_rpm - 40.0) * RPM
    notch.reset(wp, wt)
    for k in range(500):
        x = wt + amplitude * math.sin(0.3 * k)
        assert notch.step(wp, x, DT) == (wp, x)
    assert notch.depth == 0.0


def test_the_depth_fades_linearly_over_the_band():
    notch = FiringNotch(full_depth_hz=24.0, max_hz=28.0)
    for hz, depth in ((20.0, 1.0), (24.0, 1.0), (26.0, 0.5), (27.0, 0.25), (28.0, 0.0), (9.0, 0.0)):
        wp = hz / 2.0 * 2.0 * math.pi
        notch.reset(wp, wp - 4.0)
        notch.step(wp, wp - 4.0, DT)
        assert notch.depth == pytest.approx(depth), hz


def test_entering_the_band_is_bumpless():
    """An engine slowing through the band's top edge: the filtered speed never jumps (depth starts at 0
    from a filter held in steady state)."""
    notch = FiringNotch()
    wp0 = 1000.0 * RPM
    notch.reset(wp0, wp0 - 4.0)
    prev = None
    for k in range(4000):
        wp = (1000.0 - 0.1 * k) * RPM  # 100 RPM/s down to 600 RPM
        yp, _ = notch.step(wp, wp - 4.0, DT)
        if prev is not None:
            assert abs(yp - prev) < 0.02  # rad/s per ms: the input's own rate is 0.01
        prev = yp


def test_bad_parameters_are_refused():
    with pytest.raises(ConfigError):
        FiringNotch(q=0.0)
    with pytest.raises(ConfigError):
        FiringNotch(full_depth_hz=30.0, max_hz=28.0)
    with pytest.raises(ConfigError):
        ControllerConfig(firing_notch_full_hz=5.0)
    with pytest.raises(ConfigError):
        ControllerConfig(firings_per_rev=0.0)
    assert make_slip_controller("pi", config=ControllerConfig(firing_notch_max_hz=0.0)).notch is None


@pytest.mark.parametrize("name", ["idobc", "pi"])
def test_the_notch_lowers_the_sensitivity_at_the_firing_line_and_not_raise_its_peak(name):
    """On the nominal model at 690 RPM: without the notch the loop multiplies the 23 Hz firing line by
    about 2 (its sensitivity peak); with it by 1, and the peak sensitivity anywhere is lower."""
    f = np.linspace(1.0, 120.0, 400)
    f_fire = 2.0 * 690.0 / 60.0
    off = ControllerConfig(firing_notch_max_hz=0.0)
    s_off = sensitivity(name, np.append(f, f_fire), config=off, pump_rpm=690.0)
    s_on = sensitivity(name, np.append(f, f_fire), pump_rpm=690.0)
    assert s_off[-1] > 1.8
    assert s_on[-1] == pytest.approx(1.0, abs=0.05)
    assert s_on[:-1].max() < s_off[:-1].max()


def test_at_the_design_speed_the_loop_is_the_one_designed():
    """At 1450 RPM (48 Hz firing) the notch is out: the margins' frequency response is unchanged."""
    f = np.array([4.4, 17.0, 23.0, 48.3])
    off = ControllerConfig(firing_notch_max_hz=0.0)
    np.testing.assert_array_equal(sensitivity("idobc", f, config=off), sensitivity("idobc", f))


def test_a_held_slip_at_low_engine_speed_needs_the_notch(monkeypatch):
    """The built-in ``low_rpm`` scenario (engine at ~690 RPM, firing at the loops' sensitivity peak),
    I-DOBC: without the notch the loop amplifies the firing ripple until the clutch locks up, with it the
    5 Hz-LP steady error is the open-loop ripple's (the same for every controller)."""
    import tcu.service as service

    spec = RunSpec(controller="idobc", scenario="low_rpm", duration=6.0)
    with_notch = run_closed_loop(spec).metrics
    original = service.make_slip_controller

    def without(name, nominal=None, config=None, calibration=None):  # type: ignore[no-untyped-def]
        cfg = dataclasses.replace(config or ControllerConfig(), firing_notch_max_hz=0.0)
        return original(name, nominal, cfg, calibration)

    monkeypatch.setattr(service, "make_slip_controller", without)
    without_notch = run_closed_loop(spec).metrics
    assert without_notch["lockup_events"] > 20
    assert with_notch["lockup_events"] == 0
    assert with_notch["steady_rms_lp_rpm"] < 0.7 * without_notch["steady_rms_lp_rpm"]
    assert abs(with_notch["steady_mean_rpm"]) < 0.5

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_shared.physics.params import ClutchParams
from tcu.controllers.output_stage import OutputStage, line_torque
from tcu.controllers.slip import make_slip_controller
from tcu.faults import Fault

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=1000, deadline=None)
@given(requests=st.lists(ANY_FLOAT, min_size=100, max_size=100), dts=st.lists(ANY_FLOAT, min_size=1, max_size=5))
def test_output_never_out_of_range_or_nan(requests, dts):
    """1000 examples x 100 requests = 1e5 hypothesis-generated inputs, NaN, inf and huge included."""
    stage = OutputStage(ClutchParams())
    for i, req in enumerate(requests):
        out = stage.step(req, dts[i % len(dts)])
        assert math.isfinite(out.pressure)
        assert 0.0 <= out.pressure <= stage.p_max
        assert out.applied_torque >= 0.0
        if not math.isfinite(req):
            assert out.pressure == 0.0 and out.nonfinite


def test_rate_limit_and_saturation_sign():
    stage = OutputStage(ClutchParams(), rate_limit=100e5)
    out = stage.step(1e6, 1e-3)
    assert out.pressure == 0.1e5 and out.saturation == 1  # 100 bar/s x 1 ms
    stage.reset(3e5)
    out = stage.step(-50.0, 1e-3)
    assert out.saturation == -1 and out.pressure == 2.9e5


def test_inverse_of_2_5():
    c = ClutchParams()
    stage = OutputStage(c)
    p = stage.torque_to_pressure(72.0)
    assert c.torque_per_newton * (c.piston_area * p - c.spring_force) == 72.0 or math.isclose(
        c.torque_per_newton * (c.piston_area * p - c.spring_force), 72.0
    )


@settings(max_examples=300, deadline=None)
@given(
    st.floats(0.5, 1.6),
    st.floats(0.0, 3.0),
    st.floats(0.0, 15e5),
)
def test_the_line_is_the_inverse_of_the_pressure_it_commands(gain_ratio, kiss_ratio, pressure):
    """capacity() inverts torque_to_pressure() wherever the stage may command a pressure in slip above the
    nominal kiss point, is the nominal (2.5) with max(p - kiss, 0) when the kiss point in use is at or below
    the nominal, and never rises as the pressure falls."""
    c = ClutchParams()
    stage = OutputStage(c)
    k, kiss0 = stage.nominal_gain * gain_ratio, stage.nominal_stroke
    kiss = kiss0 * kiss_ratio
    stage.calibrate(k, kiss)
    torque = stage.capacity(pressure)
    if kiss <= kiss0:
        assert torque == max(pressure - kiss, 0.0) * k
    else:
        assert torque == (max(pressure, kiss0) - kiss) * k  # linear down to the nominal kiss point
    if pressure >= min(kiss, kiss0):
        assert math.isclose(stage.torque_to_pressure(torque), pressure, rel_tol=1e-9, abs_tol=1e-6)
    assert stage.capacity(pressure * 0.9) <= torque
    assert line_torque(pressure, k, kiss, kiss0) == torque


def test_nan_measurement_gives_safe_output_and_fault_flag():
    ctrl = make_slip_controller("idobc")
    ctrl.reset(157.0, 152.0, 1.5e5, 40.0)
    rec = ctrl.step(float("nan"), 152.0, 5.0, 40.0, 1e-3)
    assert rec.pressure == 0.0 and rec.faults & Fault.CONTROLLER_NONFINITE

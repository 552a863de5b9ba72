from tcc_tools.validation import closed_loop_comparison, slip_region_deviation


def test_linear_model_follows_the_nonlinear_one_in_the_slip_region():
    c = closed_loop_comparison()
    dev = slip_region_deviation(c)
    print(f"steady slip control: max slip deviation {dev['slip']:.1f} RPM, mean {dev['slip_mean']:.1f} RPM")
    assert dev["slip_mean"] < 3.0
    assert dev["slip"] < 10.0
    assert dev["turbine"] < 5.0


def test_nonlinear_flow_in_slip_is_far_below_the_linearization_constant():
    # pins the measured deviation the README explains: 0.010-0.013 m^3/s at 25-100 RPM slip, not 0.032
    c = closed_loop_comparison()
    q = c.flow[c.t >= 5.0]
    assert q.min() > 0.006 and q.max() < 0.02
    assert q.mean() < 0.5 * 0.032

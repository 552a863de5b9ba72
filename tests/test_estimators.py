"""Disturbance estimation: a constant within 5 % in a stated time; a 40 Hz sinusoid RLS vs LMS."""

import math

import numpy as np
import pytest

from tcc_shared.physics.linear_model import SLIP_ROW, physical_form, thesis_form
from tcu.controllers.core import IDobcCore, equilibrium_state
from tcu.controllers.estimators import ScalarLms, ScalarRls
from tcu.controllers.slip import PHYSICAL_W


def drive(core, m, d_of_t, seconds, dt=1e-3, x0=None):
    x = np.array([157.0, 152.0, 150.0]) if x0 is None else x0.copy()
    nu = m.B.shape[1]
    u = np.zeros(nu)
    core.reset(m.C @ x, u)
    est, true, t_axis = [], [], []
    for k in range(round(seconds / dt)):
        t = k * dt
        d = d_of_t(t)
        core.step(m.C @ x, np.zeros(len(core.regulator.Crw)), u, 0, dt)
        est.append(core.record.d_hat.copy())
        true.append(d.copy())
        t_axis.append(t)
        x = x + dt * (m.A @ x + m.B @ u + m.e + d)
    return np.array(t_axis), np.array(est), np.array(true)


def test_constant_disturbance_is_estimated_within_5_percent_in_150_ms():
    m = physical_form()
    core = IDobcCore(m, PHYSICAL_W, SLIP_ROW[None, :], [-15.0, -9.7554], [100.0, 100.0], 50.0)
    # the stator at its own equilibrium: the disturbances act on the pump and turbine rows only (W)
    x0 = equilibrium_state(m, np.array([157.0, 152.0]), np.zeros(1))
    base = -(m.A @ x0 + m.e)  # what holds the state still
    assert abs(base[2]) < 1e-9
    step = np.array([200.0, 0.0, 0.0])  # +200 rad/s^2 on the pump (38 N m)

    def d(t):
        return base + (step if t >= 0.1 else 0.0)

    t, est, true = drive(core, m, d, 0.6, x0=x0)
    err = np.abs(est[:, 0] - true[:, 0]) / 200.0
    outside = np.flatnonzero(err >= 0.05)
    settled = t[outside[-1] + 1] - 0.1
    print(f"I-DOBC (RLS) constant disturbance step: within 5 % after {settled * 1e3:.0f} ms")
    assert 0.0 < settled <= 0.15


@pytest.mark.parametrize("estimator", ["rls", "lms"])
def test_40hz_sinusoid_amplitude_and_phase(estimator):
    """Thesis Figs 6.10-6.11 compare LMS and RLS on fast disturbances; here in the thesis form
    (C = I, the thesis-form defaults: SVF pole 1000 rad/s, RLS lambda 0.8 / LMS mu 0.2 per ms).
    With a constant regressor 1_f both reduce to a first-order filter in
    steady state (RLS gain 1 - lambda, NLMS gain mu): with lambda = 1 - mu they are identical, RLS only
    converging faster from its large initial covariance.  The figures printed are the measured ones."""
    from tcu.controllers.thesis import ThesisConfig, make_thesis_controller

    m = thesis_form()
    core = make_thesis_controller("idobc", config=ThesisConfig(estimator=estimator))
    base = -(m.A @ np.array([157.0, 152.0, 150.0]) + m.e)
    amp = 50.0
    w = 2 * math.pi * 40

    def d(t):
        return base + np.array([amp * math.sin(w * t), 0.0, 0.0])

    t, est, _true = drive(core, m, d, 1.0)
    sel = t >= 0.5
    y = est[sel, 0] - base[0]
    basis = np.column_stack((np.sin(w * t[sel]), np.cos(w * t[sel])))
    a, b = np.linalg.lstsq(basis, y, rcond=None)[0]
    gain = math.hypot(a, b) / amp
    phase = math.degrees(math.atan2(b, a))
    print(f"{estimator.upper()}: 40 Hz amplitude ratio {gain:.3f}, phase {phase:.1f} deg")
    # measured: amplitude ratio 0.38, phase -64 deg for both (identical, as the docstring explains)
    assert 0.3 < gain < 0.5
    assert -90.0 < phase < -45.0


def test_rls_and_lms_agree_in_steady_state_and_rls_starts_faster():
    rls, lms = ScalarRls(lam=0.95), ScalarLms(mu=0.05)
    phi = 1 / 300
    r_hist, l_hist = [], []
    for _ in range(200):
        r_hist.append(rls.step(10.0 * phi, phi))
        l_hist.append(lms.step(10.0 * phi, phi))
    assert abs(r_hist[2] - 10.0) < abs(l_hist[2] - 10.0)
    assert r_hist[-1] == pytest.approx(10.0, rel=1e-3) and l_hist[-1] == pytest.approx(10.0, rel=1e-3)

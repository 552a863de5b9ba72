import numpy as np
import pytest

from tcc_shared.errors import DesignError
from tcc_shared.physics.linear_model import SLIP_ROW, physical_form, thesis_form
from tcu.controllers.core import DDobcCore, IDobcCore
from tcu.controllers.design import augmented_model, design_regulator, design_uio, observer_gain
from tcu.controllers.slip import PHYSICAL_W

FORMS = {
    "physical": (physical_form, PHYSICAL_W, [2.0 * 50, 2.0 * 60]),
    "thesis": (thesis_form, np.eye(3), [150.0, 200.0, 250.0]),
}


def test_state_feedback_poles_land_where_requested():
    m = physical_form()
    reg = design_regulator(m, PHYSICAL_W, SLIP_ROW[None, :], [-15.0, -9.7554])
    eig = np.sort(np.linalg.eigvals(m.A - m.B @ reg.K).real)
    assert np.allclose(eig, [-15.0, -9.7554, 0.0], atol=1e-6)  # the momentum mode stays at 0
    t = thesis_form()
    reg_t = design_regulator(t, np.eye(3), np.eye(3), [-20.0, -25.0, -30.0])
    assert np.allclose(np.sort(np.linalg.eigvals(t.A - reg_t.K).real), [-30, -25, -20], atol=1e-6)


def test_observer_error_poles_land_where_requested():
    m = physical_form()
    A, _B, _e, C = augmented_model(m, PHYSICAL_W)
    poles = [-40.0, -45.0, -50.0, -55.0, -60.0]
    L = observer_gain(A, C, poles)
    assert np.allclose(np.sort(np.linalg.eigvals(A - L @ C).real), sorted(poles), atol=1e-6)


def test_three_disturbances_with_two_sensors_are_not_observable():
    m = physical_form()
    A, _B, _e, C = augmented_model(m, np.eye(3))
    with pytest.raises(DesignError, match="not observable"):
        observer_gain(A, C, [-10.0 - i for i in range(6)])


@pytest.mark.parametrize("form", FORMS)
def test_uio_constraints_hold(form):
    make, W, rates = FORMS[form]
    m = make()
    u = design_uio(m, W, rates)
    A, B, C = m.A, m.B, m.C
    assert np.max(np.abs(u.N - u.N @ u.G @ C + u.J @ C - A + u.G @ C @ A)) < 1e-9  # (5.7)
    assert np.max(np.abs(u.H - B + u.G @ C @ B)) < 1e-9  # (5.8)
    assert np.max(np.abs(u.G @ C @ W - W)) < 1e-9  # (5.9)
    eig = np.linalg.eigvals(u.N).real
    assert np.all(eig < 0)
    for r in rates:
        assert np.min(np.abs(eig + r)) < 1e-9


def _simulate_observer(core, m, x0, steps=400, dt=1e-3, d=None):
    """Plant from x0 with a constant input; the observer starts from a wrong state."""
    x = x0.copy()
    u = np.array([20.0])
    d = np.zeros(3) if d is None else d
    errs = []
    for _ in range(steps):
        y = m.C @ x
        core.step(y, np.array([5.0]), u, 0, dt)
        xhat = core.record.x_hat
        errs.append(np.abs(xhat - x))
        x = x + dt * (m.A @ x + m.B @ u + m.e + d)
    return np.array(errs)


@pytest.mark.parametrize("kind", ["ddobc", "idobc"])
def test_observer_state_error_converges_from_a_wrong_start(kind):
    m = physical_form()
    poles = [-15.0, -9.7554]
    core = (
        DDobcCore(m, PHYSICAL_W, SLIP_ROW[None, :], poles, [-40, -45, -50, -55, -60])
        if kind == "ddobc"
        else IDobcCore(m, PHYSICAL_W, SLIP_ROW[None, :], poles, [100.0, 100.0], 50.0)
    )
    x_true = np.array([130.0, 125.0, -40.0])
    core.reset(m.C @ (x_true + np.array([5.0, -5.0, 60.0])), np.array([0.0]))
    if kind == "ddobc":
        core.z[:3] = x_true + np.array([5.0, -5.0, 60.0])
    else:
        core.w = x_true + np.array([5.0, -5.0, 60.0]) - core.uio.G @ (m.C @ x_true)
    errs = _simulate_observer(core, m, x_true, steps=1500)
    assert errs[0].max() > 4.0
    assert errs[-1].max() < 0.05 * errs[0].max()

import numpy as np
import pytest

from tcc_shared.physics.linear_model import (
    SLIP_ROW,
    controllability_matrix,
    discretize,
    observability_matrix,
    physical_form,
    thesis_form,
)


@pytest.mark.parametrize("form", [thesis_form, physical_form])
def test_total_momentum_is_a_zero_mode(form):
    m = form()
    assert np.allclose(m.inertias @ m.A, 0.0, atol=1e-12)
    eig = np.linalg.eigvals(m.A)
    assert np.min(np.abs(eig)) < 1e-9
    assert np.all(np.real(eig) <= 1e-9)


def test_single_input_controllable_subspace_is_two_dimensional():
    m = physical_form()
    assert np.linalg.matrix_rank(controllability_matrix(m.A, m.B)) == 2
    assert abs(float(m.inertias @ m.B[:, 0])) < 1e-12  # b is orthogonal to the momentum direction


def test_pump_and_turbine_measurement_observe_the_stator():
    m = physical_form()
    assert m.C.shape == (2, 3)
    assert np.linalg.matrix_rank(observability_matrix(m.A, m.C)) == 3


def test_thesis_matrices_follow_2_27():
    m = thesis_form()
    rq = 840 * 0.032
    assert m.A[0, 0] == pytest.approx(-rq * 0.11**2 / 0.092)
    assert m.A[1, 0] == pytest.approx(rq * 0.11**2 / 0.026)
    assert m.A[2, 1] == pytest.approx(rq * 0.066**2 / 0.012)
    assert m.A[0, 1] == 0.0 and m.A[1, 2] == 0.0 and m.A[2, 0] == 0.0
    assert np.allclose(m.B, np.eye(3)) and np.allclose(m.C, np.eye(3))
    # the constant terms carry rho (printed (2.27d) drops it) and sum to zero momentum
    assert float(m.inertias @ m.e) == pytest.approx(0.0, abs=1e-9)


def test_euler_against_zoh_at_1ms():
    m = physical_form()
    Ae, Be = discretize(m.A, m.B, 1e-3, "euler")
    Az, Bz = discretize(m.A, m.B, 1e-3, "zoh")
    da = np.max(np.abs(Ae - Az))
    db = np.max(np.abs(Be - Bz)) / np.max(np.abs(Bz))
    print(f"Euler vs ZOH at 1 ms: max |dA| = {da:.2e}, max relative |dB| = {db:.2e}")
    # the difference is second order in dt * |eig| (<= 0.01 here): small but not zero
    assert 1e-7 < da < 1e-4
    assert db < 1e-2
    # slip response to a 1 ms torque pulse agrees to 0.5 %
    assert float(SLIP_ROW @ Be[:, 0]) == pytest.approx(float(SLIP_ROW @ Bz[:, 0]), rel=5e-3)

"""Linear torque-converter model (2.27)-(2.38), computed from the parameter objects (no typed matrices).

State ``x = [omega_p, omega_t, omega_s]`` in rad/s.  With the flow fixed at ``Q0`` (Section 2.3) the
momentum-flux torques of (2.1)-(2.3) become linear in the speeds:

    pump:    -rho Q0 (R_p^2 w_p - R_s^2 w_s) + rho Q0^2/A (R_s tan a_s - R_p tan a_p)
    turbine: -rho Q0 (R_t^2 w_t - R_p^2 w_p) + rho Q0^2/A (R_p tan a_p - R_t tan a_t)
    stator:  -rho Q0 (R_s^2 w_s - R_t^2 w_t) + rho Q0^2/A (R_t tan a_t - R_s tan a_s)

Resolutions of the printed equations
------------------------------------
* (2.27d, h, l) omit ``rho`` in the constant terms that (2.24)-(2.26) contain; we keep ``rho``.
* (2.27h) writes ``+T_t`` where (2.25) has ``-T_t`` (a load); we use the load sign of (2.25).
* (2.27l) is labelled E44; it is E34.
* (2.27j) uses ``R_t`` and (2.27k) ``R_s`` for the stator row, consistent with (2.26); kept.

Two forms
---------
* :func:`thesis_form` -- inertias of Table 2.1 only, ``B = I`` (three inputs in rad/s^2), ``C = I``.
  This is the formulation the thesis' Chapter 3-6 results come from.
* :func:`physical_form` -- what a TCU runs: the pump shaft carries the engine, the turbine shaft the
  reflected vehicle; one input, the clutch torque T_c in N·m, ``b = [-1/J_p, 1/J_t, 0]`` (clutch torque
  loads the pump and drives the turbine for positive slip); outputs pump and turbine speed.

Structure (design notes §2): ``[J_p, J_t, I_s] A = 0`` exactly -- total angular momentum is a mode at 0
that the clutch cannot move (``[J_p, J_t, I_s] b = 0``), so ``rank ctrb(A, b) = 2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from tcc_shared.errors import DesignError
from tcc_shared.physics.params import NominalModel, TorqueConverterParams

FloatArray = NDArray[np.float64]

SLIP_ROW: FloatArray = np.array([1.0, -1.0, 0.0])
"""Output row of slip ``s = omega_p - omega_t``."""


@dataclass(frozen=True)
class LinearModel:
    """``x' = A x + B u + e + G_w w``, ``y = C x``.

    Attributes
    ----------
    A : (3, 3) state matrix, 1/s (2.34).
    B : (3, m) input matrix: ``I`` in the thesis form (u in rad/s^2), ``b`` (3, 1) in the physical form
        (u = clutch torque, N·m).
    C : (p, 3) output matrix.
    e : (3,) constant term of the fluid momentum flux, rad/s^2 (the fluid part of (2.38)).
    G_w : (3, 2) exogenous torque inputs ``w = [T_engine, T_load]`` in N·m (engine drives the pump, the
        load brakes the turbine); the thesis folds them into E (2.27d, h).
    inertias : (3,) inertia of each state's shaft, kg m^2 (left null vector of A).
    """

    A: FloatArray
    B: FloatArray
    C: FloatArray
    e: FloatArray
    G_w: FloatArray
    inertias: FloatArray

    def derivative(self, x: FloatArray, u: FloatArray, w: FloatArray | None = None) -> FloatArray:
        """Right-hand side of (2.31): ``A x + B u + e (+ G_w w)``."""
        dx = self.A @ x + self.B @ u + self.e
        if w is not None:
            dx = dx + self.G_w @ w
        return dx


def _fluid_coefficients(tc: TorqueConverterParams, q: float) -> tuple[FloatArray, FloatArray]:
    """Torque coefficient matrix (N·m per rad/s) and constant torques (N·m) of the linearised flux."""
    rq = tc.rho * q
    kp, kt, ks = rq * tc.r_pump**2, rq * tc.r_turbine**2, rq * tc.r_stator**2
    torque_matrix = np.array(
        [
            [-kp, 0.0, ks],  # (2.27a-c) times I_p
            [kp, -kt, 0.0],  # (2.27e-g) times I_t
            [0.0, kt, -ks],  # (2.27i-k) times I_s
        ]
    )
    c = tc.rho * q * q / tc.flow_area
    tan_p, tan_t, tan_s = math.tan(tc.a_pump), math.tan(tc.a_turbine), math.tan(tc.a_stator)
    constant = np.array(
        [
            c * (tc.r_stator * tan_s - tc.r_pump * tan_p),  # (2.27d), rho kept
            c * (tc.r_pump * tan_p - tc.r_turbine * tan_t),  # (2.27h)
            c * (tc.r_turbine * tan_t - tc.r_stator * tan_s),  # (2.27l) ("E44" = E34)
        ]
    )
    return torque_matrix, constant


def _build(
    tc: TorqueConverterParams, inertias: FloatArray, B: FloatArray, C: FloatArray, q: float | None
) -> LinearModel:
    torque_matrix, constant = _fluid_coefficients(tc, tc.q_linearization if q is None else q)
    A = torque_matrix / inertias[:, None]
    e = constant / inertias
    G_w = np.array([[1.0 / inertias[0], 0.0], [0.0, -1.0 / inertias[1]], [0.0, 0.0]])
    return LinearModel(A=A, B=B, C=C, e=e, G_w=G_w, inertias=inertias)


def thesis_form(tc: TorqueConverterParams | None = None, q: float | None = None) -> LinearModel:
    """The thesis' linear model (2.31)-(2.38): Table 2.1 inertias, ``B = I``, ``C = I``."""
    tc = tc or TorqueConverterParams()
    inertias = np.array([tc.i_pump, tc.i_turbine, tc.i_stator])
    return _build(tc, inertias, np.eye(3), np.eye(3), q)


def physical_form(model: NominalModel | None = None, q: float | None = None) -> LinearModel:
    """Single-input form: ``u = T_c`` (N·m), ``b = [-1/J_p, 1/J_t, 0]``, ``y = [omega_p, omega_t]``."""
    model = model or NominalModel()
    inertias = np.array([model.pump_side_inertia, model.turbine_side_inertia, model.converter.i_stator])
    b = np.array([[-1.0 / inertias[0]], [1.0 / inertias[1]], [0.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return _build(model.converter, inertias, b, C, q)


DiscretizationMethod = Literal["euler", "zoh"]


def discretize(
    A: FloatArray, B: FloatArray, dt: float, method: DiscretizationMethod = "zoh"
) -> tuple[FloatArray, FloatArray]:
    """Discretize ``x' = A x + B u`` at step ``dt`` (s).

    ``"euler"``: (2.42)-(2.43) ``A_d = I + dt A``, ``B_d = dt B`` as the thesis does.
    ``"zoh"``: exact zero-order hold, ``[[A_d, B_d], [0, I]] = expm([[A, B], [0, 0]] dt)``.
    A constant term ``e`` discretizes like an input column (append it to ``B``).
    """
    n, m = B.shape
    if method == "euler":
        return np.eye(n) + dt * A, dt * B
    if method == "zoh":
        block = np.zeros((n + m, n + m))
        block[:n, :n] = A
        block[:n, n:] = B
        phi = scipy.linalg.expm(block * dt)
        return phi[:n, :n], phi[:n, n:]
    raise ValueError(f"unknown discretization method {method!r}")


def controllability_matrix(A: FloatArray, B: FloatArray) -> FloatArray:
    """``[B, AB, ..., A^{n-1} B]``."""
    cols = [B]
    for _ in range(A.shape[0] - 1):
        cols.append(A @ cols[-1])
    return np.hstack(cols)


def observability_matrix(A: FloatArray, C: FloatArray) -> FloatArray:
    """``[C; CA; ...; C A^{n-1}]``."""
    rows = [C]
    for _ in range(A.shape[0] - 1):
        rows.append(rows[-1] @ A)
    return np.vstack(rows)


def controllable_subspace(A: FloatArray, B: FloatArray, tol: float = 1e-9) -> FloatArray:
    """Orthonormal basis ``V`` (n, r) of the reachable subspace of ``(A, B)``.

    The subspace is A-invariant, so ``A V = V (V^T A V)`` and the reduced pair
    ``(V^T A V, V^T B)`` is controllable.  Raises :class:`DesignError` when nothing is reachable.
    """
    ctrb = controllability_matrix(A, B)
    u, s, _ = np.linalg.svd(ctrb)
    rank = int(np.sum(s > tol * max(s[0], 1.0)))
    if rank == 0:
        raise DesignError("the input reaches no state: (A, B) has an empty controllable subspace")
    return np.asarray(u[:, :rank])

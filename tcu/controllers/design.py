"""Design computations shared by the controllers: pole placement on the controllable subspace, the
setpoint gain (4.9)-(4.11), observer gains, and the unknown-input observer of Section 5.2.

All functions are pure and validate first: a design that cannot be done raises :class:`DesignError`
with the reason (rank, stability), the way python-control's ``statefbk`` does.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from operator import mul
from typing import Literal

import control
import numpy as np

from tcc_shared.errors import DesignError
from tcc_shared.physics.linear_model import FloatArray, LinearModel, controllable_subspace, observability_matrix

Cancellation = Literal["steady", "pinv"]


def _place(A: FloatArray, B: FloatArray, poles: list[float] | FloatArray) -> FloatArray:
    poles = np.asarray(poles, dtype=float)
    if len(poles) != A.shape[0]:
        raise DesignError(f"need {A.shape[0]} poles, got {len(poles)}")
    if np.any(poles.real >= 0):
        raise DesignError(f"requested poles must be in the open left half plane, got {poles}")
    try:
        with warnings.catch_warnings():
            # scipy's YT robustness iteration may stop early; the poles are still placed (tests check it)
            warnings.filterwarnings("ignore", message="Convergence was not reached")
            return np.asarray(control.place(A, B, poles), dtype=float)
    except Exception as exc:  # python-control raises ValueError / ControlDimension / slycot errors
        raise DesignError(f"pole placement failed: {exc}") from exc


@dataclass(frozen=True)
class RegulatorDesign:
    """State feedback on the reachable subspace plus the setpoint/disturbance feedforward.

    With ``V`` an orthonormal basis of the reachable subspace and ``w_hat`` its complement (the total-
    momentum direction in the physical form), ``z = V^T x`` obeys

        z' = A_c z + B_c u + A_cm m + V^T (e + W d),     m = w_hat^T x  (not reachable)

    The steady state for tracking ``C_r x = r`` at the current ``m`` and disturbance estimate solves the
    square system (4.9)-(4.10) on the reduced model,

        [[A_c, B_c], [C_r V, 0]] [z_ss; u_ss] = [-(A_cm m + V^T (e + W d)); r - C_r w_hat m]

    and the law is ``u = u_ss - K_c (z - z_ss)`` ((4.12) / (5.43) with ``N`` folded into ``u_ss``).
    With ``cancellation="pinv"`` the disturbance is left out of that system and cancelled instead by the
    thesis' ``u_d = -B^+ W d`` (4.7), (5.42).  In the thesis form (B = I) both coincide.

    A measured exogenous input ``w`` (the engine torque broadcast on CAN, N·m) enters the same steady
    state through ``V^T G_k w``: the disturbance estimate is then only what ``w`` does not explain.
    With ``K_i`` (``integral_pole`` given) the law adds integral action on the tracking error,
    ``u -= K_i xi``, ``xi' = C_r x - r``, with ``K_c`` and ``K_i`` placed together on the reachable
    model augmented by ``xi``: a slowly ramping load then leaves no steady error.
    """

    V: FloatArray
    w_hat: FloatArray | None
    K_c: FloatArray
    K: FloatArray
    M_inv: FloatArray
    A_cm: FloatArray
    VtW: FloatArray
    Vte: FloatArray
    Crw: FloatArray
    B_pinv_W: FloatArray
    n_reach: int
    cancellation: Cancellation
    VtGk: FloatArray
    """``V^T G_k``: the measured exogenous inputs' columns on the reachable subspace."""
    K_i: FloatArray
    """Integral gain on the tracking error (zeros without integral action)."""

    def law(
        self, x: FloatArray, r: FloatArray, d: FloatArray, w: float = 0.0, xi: FloatArray | None = None
    ) -> FloatArray:
        """Input ``u`` for state estimate ``x``, reference ``r``, disturbance estimate ``d``, measured
        exogenous input ``w`` and tracking-error integral ``xi``."""
        nr = self.n_reach
        m = float(self.w_hat @ x) if self.w_hat is not None else 0.0
        rhs_top = -(self.A_cm * m + self.Vte + self.VtGk * w)
        if self.cancellation == "steady":
            rhs_top = rhs_top - self.VtW @ d
        rhs = np.concatenate((rhs_top, r - self.Crw * m))
        sol = self.M_inv @ rhs
        z_ss, u_ss = sol[:nr], sol[nr:]
        u = u_ss - self.K_c @ (self.V.T @ x - z_ss)
        if xi is not None:
            u = u - self.K_i @ xi
        if self.cancellation == "pinv":
            u = u - self.B_pinv_W @ d
        return np.asarray(u)

    def affine(self) -> AffineLaw:
        """:meth:`law` with its steady state solved once: the coefficients of (4.12) / (5.43).

        ``u_ss`` and ``z_ss`` are linear in ``(x, r, d, w)`` and an affine term, so, with ``T = M_u + K_c
        M_z`` (``M_u``, ``M_z`` the rows of ``M^-1`` giving ``u_ss`` and ``z_ss``) and ``R_x`` the
        right-hand side's dependence on ``x`` through ``m = w_hat^T x``,

            K = K_c V^T - T R_x,   N = T [0; I],   B_d = T [V^T W; 0] (steady) or B^+ W (pinv),
            k_w = -T [V^T G_k; 0],   u_e = -T [V^T e; 0]

        and the law is ``u = u_e - K x + N r - B_d d + k_w w - K_i xi``.
        """
        nr = self.n_reach
        T = self.M_inv[nr:] + self.K_c @ self.M_inv[:nr]
        n = self.V.shape[0]
        if self.w_hat is not None:
            R_x = -np.vstack((np.outer(self.A_cm, self.w_hat), np.outer(self.Crw, self.w_hat)))
        else:
            R_x = np.zeros((T.shape[1], n))
        T_top = T[:, :nr]
        B_d = T_top @ self.VtW if self.cancellation == "steady" else self.B_pinv_W
        return AffineLaw(
            K=_rows(self.K_c @ self.V.T - T @ R_x),
            N=_rows(T[:, nr:]),
            B_d=_rows(B_d),
            k_w=tuple(float(v) for v in -(T_top @ self.VtGk)),
            u_e=tuple(float(v) for v in -(T_top @ self.Vte)),
            K_i=_rows(self.K_i),
        )

    def known_input_gain(self) -> float:
        """Steady-state ``du/dw`` of the law: how much input one unit of the measured input needs."""
        rhs = np.concatenate((-self.VtGk, np.zeros(self.M_inv.shape[0] - self.n_reach)))
        return float((self.M_inv @ rhs)[self.n_reach])


def _rows(a: FloatArray | np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in np.atleast_2d(a))


@dataclass(frozen=True)
class AffineLaw:
    """The regulator law of :class:`RegulatorDesign` in plain floats (see :meth:`RegulatorDesign.affine`):

        u = u_e - K x + N r - B_d d + k_w w - K_i xi                                  (4.12), (5.43)

    Rows per input; each sum runs left to right.  numpy's ``@`` does not (an optimised BLAS reorders
    and fuses the sums), so it agrees with :meth:`RegulatorDesign.law` to rounding, not bit for bit.
    """

    K: tuple[tuple[float, ...], ...]
    N: tuple[tuple[float, ...], ...]
    B_d: tuple[tuple[float, ...], ...]
    k_w: tuple[float, ...]
    u_e: tuple[float, ...]
    K_i: tuple[tuple[float, ...], ...]

    def __call__(
        self,
        x: Sequence[float],
        r: Sequence[float],
        d: Sequence[float],
        w: float = 0.0,
        xi: Sequence[float] | None = None,
    ) -> list[float]:
        """Input ``u`` (one value per input) for the arguments of :meth:`RegulatorDesign.law`."""
        out = []
        for i, u_e in enumerate(self.u_e):
            u = (
                u_e
                - sum(map(mul, self.K[i], x))
                + sum(map(mul, self.N[i], r))
                - sum(map(mul, self.B_d[i], d))
                + self.k_w[i] * w
            )
            if xi is not None:
                u -= sum(map(mul, self.K_i[i], xi))
            out.append(u)
        return out


def design_regulator(
    model: LinearModel,
    W: FloatArray,
    C_r: FloatArray,
    poles: list[float],
    cancellation: Cancellation = "steady",
    known: FloatArray | None = None,
    integral_poles: list[float] | None = None,
) -> RegulatorDesign:
    """Place the reachable closed-loop poles of ``(A, B)`` at ``poles`` and build the tracking law.

    ``known`` is the column (n,) of a measured exogenous input (``G_w[:, 0]``: engine torque);
    ``integral_poles`` (one per tracked output) adds integral action, placed with the state feedback."""
    A, B = model.A, model.B
    V = controllable_subspace(A, B)
    n, nr = A.shape[0], V.shape[1]
    if nr < n:
        q, _ = np.linalg.qr(np.hstack((V, np.eye(n))))
        w_vec: FloatArray = q[:, nr] / np.linalg.norm(q[:, nr])
        if np.linalg.norm(V.T @ w_vec) > 1e-9:
            raise DesignError("could not complete the reachable basis")
        w_hat: FloatArray | None = w_vec
        A_cm = V.T @ A @ w_vec
        Crw = C_r @ w_vec
    else:
        w_hat = None
        A_cm = np.zeros(nr)
        Crw = np.zeros(C_r.shape[0])
    A_c = V.T @ A @ V
    B_c = V.T @ B
    CrV = C_r @ V
    p_out = C_r.shape[0]
    if integral_poles:
        if len(integral_poles) != p_out:
            raise DesignError(f"need {p_out} integral poles, got {len(integral_poles)}")
        A_x = np.block([[A_c, np.zeros((nr, p_out))], [CrV, np.zeros((p_out, p_out))]])
        B_x = np.vstack((B_c, np.zeros((p_out, B.shape[1]))))
        K_x = _place(A_x, B_x, [*poles, *integral_poles])
        K_c, K_i = K_x[:, :nr], K_x[:, nr:]
    else:
        K_c = _place(A_c, B_c, poles)
        K_i = np.zeros((B.shape[1], p_out))
    m_in = B.shape[1]
    top = np.hstack((A_c, B_c))
    bottom = np.hstack((CrV, np.zeros((C_r.shape[0], m_in))))
    M = np.vstack((top, bottom))
    if M.shape[0] != M.shape[1]:
        raise DesignError(f"tracking {C_r.shape[0]} outputs with {m_in} inputs on {nr} reachable states is not square")
    if abs(np.linalg.det(M)) < 1e-12 * max(1.0, np.abs(M).max() ** M.shape[0]):
        raise DesignError("the tracked output has a transmission zero at s = 0: no setpoint gain (4.9)-(4.11)")
    return RegulatorDesign(
        V=V,
        w_hat=w_hat,
        K_c=K_c,
        K=K_c @ V.T,
        M_inv=np.asarray(np.linalg.inv(M), dtype=float),
        A_cm=A_cm,
        VtW=V.T @ W,
        Vte=V.T @ model.e,
        Crw=Crw,
        B_pinv_W=np.linalg.pinv(B) @ W,
        n_reach=nr,
        cancellation=cancellation,
        VtGk=V.T @ known if known is not None else np.zeros(nr),
        K_i=K_i,
    )


def augmented_model(model: LinearModel, W: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(4.5): ``[x; d]' = [[A, W], [0, 0]] [x; d] + [B; 0] u + [e; 0]``, ``y = [C, 0] [x; d]``.

    The disturbance model is a constant (``F = 0`` in continuous time): the thesis' "F = identity for
    unity gain" is the discrete-time identity ``d(k+1) = d(k)``, which is the same model.
    """
    n, nd = model.A.shape[0], W.shape[1]
    A_a = np.block([[model.A, W], [np.zeros((nd, n)), np.zeros((nd, nd))]])
    B_a = np.vstack((model.B, np.zeros((nd, model.B.shape[1]))))
    e_a = np.concatenate((model.e, np.zeros(nd)))
    C_a = np.hstack((model.C, np.zeros((model.C.shape[0], nd))))
    return A_a, B_a, e_a, C_a


def observer_gain(A: FloatArray, C: FloatArray, poles: list[float]) -> FloatArray:
    """Luenberger gain ``L`` with ``eig(A - L C) = poles`` (by duality; (4.3))."""
    rank = np.linalg.matrix_rank(observability_matrix(A, C))
    if rank < A.shape[0]:
        raise DesignError(f"(A, C) is not observable (rank {rank} < {A.shape[0]}): cannot place observer poles")
    return _place(A.T, C.T, poles).T


@dataclass(frozen=True)
class UioDesign:
    """Unknown input observer (5.2)-(5.15): ``w' = N w + J y + H u + Y e``, ``x_bar = w + G y``."""

    G: FloatArray
    Y: FloatArray
    S: FloatArray
    N: FloatArray
    H: FloatArray
    J: FloatArray
    Ye: FloatArray


def design_uio(model: LinearModel, W: FloatArray, rates: list[float]) -> UioDesign:
    """Section 5.2's four steps.

    1. ``G = W (C W)^+`` (5.10), ``Y = I - G C`` (5.12); requires ``rank(C W) = rank(W)``.
    2. ``S`` such that ``N = Y A - S C`` (5.13) is stable.  We take
       ``S = Y A C^+ + C^+ Lambda`` so that ``N = Y A (I - C^+ C) - C^+ Lambda C``: the measured
       directions get the eigenvalues ``-rates`` and the unmeasured ones keep those of ``Y A`` restricted
       to them (the stator row, -9.8 1/s here), which must be stable.
    3. ``H = Y B`` (5.11).
    4. ``J = S + N G`` -- (5.14) solved for J; the printed (5.15) "J = L + N E" uses other letters for it.

    The affine term ``e`` of the model enters ``w`` through ``Y`` like the input does (``Y e``).
    """
    A, B, C = model.A, model.B, model.C
    CW = C @ W
    if np.linalg.matrix_rank(CW) != np.linalg.matrix_rank(W):
        raise DesignError("UIO needs rank(C W) = rank(W): the unknown inputs must be seen by the outputs")
    G = W @ np.linalg.pinv(CW)
    n = A.shape[0]
    Y = np.eye(n) - G @ C
    rates_arr = np.asarray(rates, dtype=float)
    if len(rates_arr) != C.shape[0] or np.any(rates_arr <= 0):
        raise DesignError(f"UIO needs {C.shape[0]} positive rates, got {rates}")
    C_pinv = np.linalg.pinv(C)
    S = Y @ A @ C_pinv + C_pinv @ np.diag(rates_arr)
    N = Y @ A - S @ C
    if np.any(np.linalg.eigvals(N).real >= 0):
        raise DesignError(f"UIO error dynamics N = YA - SC are not stable: eig {np.linalg.eigvals(N)}")
    H = Y @ B
    J = S + N @ G
    return UioDesign(G=G, Y=Y, S=S, N=N, H=H, J=J, Ye=Y @ model.e)

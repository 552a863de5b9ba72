"""The four control laws as pure objects over a :class:`~tcc_shared.physics.linear_model.LinearModel` -- the same code
runs the thesis form (B = I, C = I, three inputs) and the physical single-input form.

Every core has ``reset(y, u0)`` and ``step(y, r, u_applied, saturated, dt) -> u`` where ``y`` are the
measurements, ``r`` the references of the tracked outputs ``C_r x``, ``u_applied`` the input actually
applied over the last step (after the output stage) and ``saturated`` whether it was clamped -- the
observers integrate the applied input and the estimators freeze while saturated (anti-windup).
``dt`` is the real time since the last step; integration is split into substeps of at most 1 ms.

Measured exogenous input.  ``w`` (keyword, N·m) is the engine torque the ECM broadcasts: the physical-form
cores built with ``known=G_w[:, 0]`` integrate it in their observers and feed it forward through the
regulator's steady state, so their disturbance estimate is the residual the signal does not explain.

Estimator freeze.  ``saturated`` is +1 when the output stage clamped the request from above (p_max or
the rising rate limit), -1 from below (the stroke-pressure floor), 0 otherwise.  The disturbance
estimators freeze on +1 only: there the clutch is pushed hardest, can stick, and the capacity (2.5) is
not the torque transmitted, so the estimate would absorb clutch behaviour instead of the disturbance.
On -1 the clutch torque is known to be zero, the estimate stays exact, and freezing it would deadlock
the loop at the floor: the estimate that holds the request below the floor could never be revised, and
the slip error would persist.

Kernels.  Built with ``kernel=True`` a core also has ``step_floats``: the same equations in plain
floats on tuples and lists (``step`` then calls it), for the 1 ms loop, where numpy's per-call overhead
on 2- to 5-element arrays is most of the cost.  ``step`` with ``kernel=False`` is the reference written
with the matrices.  The two differ by rounding only -- numpy's ``@`` goes through BLAS, whose kernels
reorder and fuse (FMA) the sums -- and both keep their state in the same plain-float attributes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from operator import mul

import numpy as np

from tcc_shared.errors import DesignError
from tcc_shared.physics.linear_model import FloatArray, LinearModel
from tcu.controllers.design import (
    AffineLaw,
    Cancellation,
    RegulatorDesign,
    _rows,
    augmented_model,
    design_regulator,
    design_uio,
    observer_gain,
)
from tcu.controllers.estimators import EstimatorKind, FirstOrderFilter, ScalarLms, ScalarRls

MAX_SUBSTEP = 1e-3


def _substeps(dt: float) -> tuple[int, float]:
    n = max(1, math.ceil(dt / MAX_SUBSTEP - 1e-9))
    return n, dt / n


def measured_indices(C: FloatArray) -> list[int]:
    """States measured directly by a selection matrix ``C`` (rows of the identity)."""
    idx = []
    for row in C:
        nz = np.flatnonzero(np.abs(row) > 0)
        if len(nz) != 1 or row[nz[0]] != 1.0:
            raise DesignError("C must select states (rows of the identity)")
        idx.append(int(nz[0]))
    return idx


def _known(model: LinearModel, known: FloatArray | None, w: float) -> FloatArray:
    return np.zeros(model.A.shape[0]) if known is None else known * w


def equilibrium_state(
    model: LinearModel, y: FloatArray, u: FloatArray, known: FloatArray | None = None, w: float = 0.0
) -> FloatArray:
    """State with the measured entries from ``y`` and each unmeasured one at its own row's equilibrium
    (``x_i' = 0`` given the others): a bumpless starting estimate."""
    idx = measured_indices(model.C)
    x = np.zeros(model.A.shape[0])
    x[idx] = y
    g = _known(model, known, w)
    for i in range(len(x)):
        if i not in idx:
            rest = model.A[i] @ x - model.A[i, i] * x[i] + model.B[i] @ u + model.e[i] + g[i]
            x[i] = -rest / model.A[i, i]
    return x


def lumped_disturbance(
    model: LinearModel,
    W: FloatArray,
    x: FloatArray,
    u: FloatArray,
    known: FloatArray | None = None,
    w: float = 0.0,
) -> FloatArray:
    """Disturbance ``d`` (least squares) that holds ``x`` in equilibrium: ``W d = -(A x + B u + e + g w)``."""
    rhs = -(model.A @ x + model.B @ u + model.e + _known(model, known, w))
    return np.asarray(np.linalg.lstsq(W, rhs, rcond=None)[0])


def _sign(v: float) -> int:
    """``np.sign`` for a float (NaN gives 0)."""
    return (v > 0.0) - (v < 0.0)


def _floats(a: FloatArray | Sequence[float]) -> list[float]:
    return [float(v) for v in a]


class _Tracking:
    """Integral action's state: ``xi' = C_r x - r_m``, ``r_m`` the reference through the slip pole.

    Integrating the error against the *nominal response* ``r_m' = p (r - r_m)`` rather than against ``r``
    keeps a reference step from winding the integrator up (the feedback and the steady-state law
    already track it); what remains is the error the model does not explain, e.g. behind a ramping load.
    The integral holds while the input it asks for is clamped (anti-windup).  State in plain floats
    (``_xi``, ``_rm``); :meth:`step` on arrays, :meth:`step_floats` the same in plain floats."""

    def __init__(
        self,
        C_r: FloatArray,
        regulator: RegulatorDesign,
        feedback_poles: list[float],
        integral_poles: list[float] | None,
    ) -> None:
        self.C_r = C_r
        self.K_i = regulator.K_i
        self._C = _rows(C_r)
        self._Ki0 = _rows(regulator.K_i)[0]
        self.enabled = bool(integral_poles)
        self.pole = -float(feedback_poles[0])
        self._xi = [0.0] * C_r.shape[0]
        self._rm = [0.0] * C_r.shape[0]

    @property
    def xi(self) -> FloatArray:
        return np.array(self._xi)

    @property
    def r_m(self) -> FloatArray:
        return np.array(self._rm)

    def reset(self, x: FloatArray) -> None:
        self._xi = [0.0] * self.C_r.shape[0]
        self._rm = _floats(self.C_r @ x)

    def step(self, x: FloatArray, r: FloatArray, saturated: int, dt: float) -> FloatArray | None:
        if not self.enabled:
            return None
        a = math.exp(-self.pole * dt)
        r_m = a * np.array(self._rm) + (1.0 - a) * r
        self._rm = _floats(r_m)
        error = self.C_r @ x - r_m
        if saturated and float(np.sign(-(self.K_i @ error)[0])) == float(saturated):
            return self.xi
        xi = np.array(self._xi) + error * dt
        self._xi = _floats(xi)
        return xi

    def step_floats(self, x: Sequence[float], r: Sequence[float], saturated: int, dt: float) -> list[float] | None:
        """:meth:`step` in plain floats."""
        if not self.enabled:
            return None
        a = math.exp(-self.pole * dt)
        r_m = [a * m + (1.0 - a) * ri for m, ri in zip(self._rm, r, strict=True)]
        self._rm = r_m
        error = [sum(map(mul, row, x)) - m for row, m in zip(self._C, r_m, strict=True)]
        if saturated and _sign(-sum(map(mul, self._Ki0, error))) == saturated:
            return self._xi
        self._xi = [xi + e * dt for xi, e in zip(self._xi, error, strict=True)]
        return self._xi


@dataclass
class CoreRecord:
    """What a core exposes after each step (for status frames and logs)."""

    x_hat: FloatArray
    d_hat: FloatArray


class DDobcCore:
    """D-DOBC (4.3)-(4.12): Luenberger observer of ``[x; d]`` (4.5), state feedback, setpoint gain, and
    disturbance cancellation, ``u = -K x_hat + N r - B_d d_hat`` (4.12).  The augmented state
    ``z = [x_hat; d_hat]`` is kept in plain floats (``_z``; :attr:`z` as an array)."""

    def __init__(
        self,
        model: LinearModel,
        W: FloatArray,
        C_r: FloatArray,
        feedback_poles: list[float],
        observer_poles: list[float],
        cancellation: Cancellation = "steady",
        known: FloatArray | None = None,
        integral_poles: list[float] | None = None,
        kernel: bool = False,
    ) -> None:
        self.model = model
        self.W = W
        self.regulator = design_regulator(model, W, C_r, feedback_poles, cancellation, known, integral_poles)
        A_a, B_a, e_a, C_a = augmented_model(model, W)
        self.L = observer_gain(A_a, C_a, observer_poles)
        self.F = A_a - self.L @ C_a  # observer error dynamics
        k_a = np.zeros(A_a.shape[0]) if known is None else np.concatenate((known, np.zeros(W.shape[1])))
        self.G = np.hstack((B_a, self.L, e_a[:, None], k_a[:, None]))  # inputs [u; y; 1; w]
        self.known = known
        self.n = model.A.shape[0]
        self._z = [0.0] * A_a.shape[0]
        self.tracking = _Tracking(C_r, self.regulator, feedback_poles, integral_poles)
        self.kernel = kernel
        self._F = _rows(self.F)
        self._G = _rows(self.G)
        self._law: AffineLaw = self.regulator.affine()

    @property
    def z(self) -> FloatArray:
        """The observer's state ``[x_hat; d_hat]``."""
        return np.array(self._z)

    @z.setter
    def z(self, value: FloatArray) -> None:
        self._z = _floats(value)

    @property
    def d_values(self) -> list[float]:
        """``d_hat`` in plain floats."""
        return self._z[self.n :]

    def reset(self, y: FloatArray, u0: FloatArray, w: float = 0.0) -> None:
        x0 = equilibrium_state(self.model, y, u0, self.known, w)
        self.z = np.concatenate((x0, lumped_disturbance(self.model, self.W, x0, u0, self.known, w)))
        self.tracking.reset(x0)

    @property
    def record(self) -> CoreRecord:
        z = self.z
        return CoreRecord(z[: self.n], z[self.n :])

    def step(
        self, y: FloatArray, r: FloatArray, u_applied: FloatArray, saturated: int, dt: float, w: float = 0.0
    ) -> FloatArray:
        if self.kernel:
            return np.array(self.step_floats(_floats(y), _floats(r), _floats(u_applied), saturated, dt, w))
        n, h = _substeps(dt)
        inputs = np.concatenate((u_applied, y, (1.0, w)))
        drive = self.G @ inputs
        z = self.z
        d_frozen = z[self.n :].copy() if saturated > 0 else None
        for _ in range(n):
            z = z + h * (self.F @ z + drive)  # (4.5), Euler
        if d_frozen is not None:
            z[self.n :] = d_frozen
        self.z = z
        x = z[: self.n]
        xi = self.tracking.step(x, r, saturated, dt)
        return self.regulator.law(x, r, z[self.n :], w, xi)

    def step_floats(
        self,
        y: Sequence[float],
        r: Sequence[float],
        u_applied: Sequence[float],
        saturated: int,
        dt: float,
        w: float = 0.0,
    ) -> list[float]:
        """:meth:`step` in plain floats: (4.5) and (4.12) on tuples."""
        n, h = _substeps(dt)
        inputs = (*u_applied, *y, 1.0, w)
        drive = [sum(map(mul, row, inputs)) for row in self._G]  # B_a u + L y + e_a + k_a w
        z = self._z
        for _ in range(n):
            z = [
                zi + h * (sum(map(mul, row, z)) + di) for zi, row, di in zip(z, self._F, drive, strict=True)
            ]  # (4.5), Euler
        nx = self.n
        if saturated > 0:
            z[nx:] = self._z[nx:]  # the disturbance estimate frozen
        self._z = z
        x = z[:nx]
        xi = self.tracking.step_floats(x, r, saturated, dt)
        return self._law(x, r, z[nx:], w, xi)  # (4.12)


class IDobcCore:
    """I-DOBC (5.2)-(5.43): unknown input observer for ``x_bar``, SVF + RLS/LMS for ``d_hat`` per
    disturbed channel, and the combined law ``u = -K x + N r - B_d d_hat`` (5.43).

    ``x_hat = x_bar``: the UIO converges to ``x`` (its error obeys ``e' = N e`` by (5.7)-(5.9)), so we do
    not subtract ``d_hat`` from it as (5.1) suggests -- ``x`` (rad/s) and ``d`` (rad/s^2) have different
    units and the subtraction would bias the feedback.  The UIO state ``w``, ``x_bar`` and ``d_hat`` are
    kept in plain floats (``_v``, ``_xb``, ``_d``; the attributes give arrays).
    """

    def __init__(
        self,
        model: LinearModel,
        W: FloatArray,
        C_r: FloatArray,
        feedback_poles: list[float],
        uio_rates: list[float],
        svf_pole: float,
        estimator: EstimatorKind = "rls",
        rls_forgetting: float = 0.95,
        lms_mu: float = 0.05,
        cancellation: Cancellation = "steady",
        known: FloatArray | None = None,
        integral_poles: list[float] | None = None,
        kernel: bool = False,
    ) -> None:
        if not svf_pole > 0:
            raise DesignError(f"SVF pole p must be > 0 rad/s, got {svf_pole}")
        self.model = model
        self.W = W
        self.regulator = design_regulator(model, W, C_r, feedback_poles, cancellation, known, integral_poles)
        self.known = known
        self._k = [0.0] * model.A.shape[0] if known is None else [float(v) for v in known]
        self.w_filter = FirstOrderFilter(svf_pole)
        self.tracking = _Tracking(C_r, self.regulator, feedback_poles, integral_poles)
        self.uio = design_uio(model, W, uio_rates)
        self.channels = [int(np.flatnonzero(col)[0]) for col in W.T]
        self.p = svf_pole
        n, m = model.A.shape[0], model.B.shape[1]
        self.n = n
        self.x_filters = [FirstOrderFilter(svf_pole) for _ in range(n)]
        self.u_filters = [FirstOrderFilter(svf_pole) for _ in range(m)]
        self.one_filter = FirstOrderFilter(svf_pole)
        self.estimators: list[ScalarRls | ScalarLms] = [
            ScalarRls(lam=rls_forgetting) if estimator == "rls" else ScalarLms(mu=lms_mu) for _ in self.channels
        ]
        self._A = [[float(v) for v in row] for row in model.A]
        self._B = [[float(v) for v in row] for row in model.B]
        self._e = [float(v) for v in model.e]
        u = self.uio
        y_k = u.Y @ (known if known is not None else np.zeros(n))
        self._wdrive = np.hstack((u.J, u.H, u.Ye[:, None], y_k[:, None]))
        self._v = [0.0] * n
        self._xb = [0.0] * n
        self._d = [0.0] * len(self.channels)
        self.kernel = kernel
        self._N = _rows(u.N)
        self._D = _rows(self._wdrive)
        self._Gy = _rows(u.G)
        self._law: AffineLaw = self.regulator.affine()

    @property
    def w(self) -> FloatArray:
        """The UIO's state ``w`` (5.3)."""
        return np.array(self._v)

    @w.setter
    def w(self, value: FloatArray) -> None:
        self._v = _floats(value)

    @property
    def x_bar(self) -> FloatArray:
        return np.array(self._xb)

    @property
    def d_hat(self) -> FloatArray:
        return np.array(self._d)

    @property
    def d_values(self) -> list[float]:
        """``d_hat`` in plain floats."""
        return self._d

    def reset(self, y: FloatArray, u0: FloatArray, w: float = 0.0) -> None:
        x0 = equilibrium_state(self.model, y, u0, self.known, w)
        self.w = x0 - self.uio.G @ y
        self.w_filter.reset(w)
        self.tracking.reset(x0)
        self._xb = _floats(x0)
        for f, v in zip(self.x_filters, x0, strict=True):
            f.reset(float(v))
        for f, v in zip(self.u_filters, u0, strict=True):
            f.reset(float(v))
        self.one_filter.reset(1.0)
        d0 = lumped_disturbance(self.model, self.W, x0, u0, self.known, w)
        for est, d in zip(self.estimators, d0, strict=True):
            est.theta0 = float(d)
            est.reset()
        self._d = _floats(d0)

    @property
    def record(self) -> CoreRecord:
        return CoreRecord(self.x_bar, self.d_hat)

    def _disturbances(self, xb: list[float], uf: list[float], w: float, saturated: int, dt: float) -> None:
        """SVF (5.22)-(5.25) and the per-channel regression (5.27), (5.31)-(5.36) into ``_d``."""
        xf = [f.step(v, dt) for f, v in zip(self.x_filters, xb, strict=True)]  # (5.22)
        one_f = self.one_filter.step(1.0, dt)  # (5.25)
        w_f = self.w_filter.step(w, dt)  # the measured input, filtered like u
        p = self.p
        A, B, e, g = self._A, self._B, self._e, self._k
        for k, i in enumerate(self.channels):
            dxf = xb[i] - p * xf[i]  # (5.23) D x / F without a derivative
            z = (
                dxf
                - sum(A[i][j] * xf[j] for j in range(self.n))
                - sum(B[i][j] * uf[j] for j in range(len(uf)))
                - e[i] * one_f
                - g[i] * w_f
            )  # (5.27)
            if saturated <= 0:
                self._d[k] = self.estimators[k].step(z, one_f, dt)  # (5.31)-(5.36)

    def step(
        self, y: FloatArray, r: FloatArray, u_applied: FloatArray, saturated: int, dt: float, w: float = 0.0
    ) -> FloatArray:
        if self.kernel:
            return np.array(self.step_floats(_floats(y), _floats(r), _floats(u_applied), saturated, dt, w))
        n, h = _substeps(dt)
        drive = self._wdrive @ np.concatenate((y, u_applied, (1.0, w)))
        v = self.w
        N = self.uio.N
        for _ in range(n):
            v = v + h * (N @ v + drive)  # (5.3), Euler
        self.w = v
        x_bar = v + self.uio.G @ y  # (5.2)
        self._xb = xb = _floats(x_bar)
        uf = [f.step(float(v), dt) for f, v in zip(self.u_filters, u_applied, strict=True)]  # (5.24)
        self._disturbances(xb, uf, w, saturated, dt)
        xi = self.tracking.step(x_bar, r, saturated, dt)
        return self.regulator.law(x_bar, r, self.d_hat, w, xi)

    def step_floats(
        self,
        y: Sequence[float],
        r: Sequence[float],
        u_applied: Sequence[float],
        saturated: int,
        dt: float,
        w: float = 0.0,
    ) -> list[float]:
        """:meth:`step` in plain floats: (5.2)-(5.3), the SVF and estimators, and (5.43) on tuples."""
        n, h = _substeps(dt)
        inputs = (*y, *u_applied, 1.0, w)
        drive = [sum(map(mul, row, inputs)) for row in self._D]  # J y + H u + Y e + Y g w
        v = self._v
        for _ in range(n):
            v = [
                vi + h * (sum(map(mul, row, v)) + di) for vi, row, di in zip(v, self._N, drive, strict=True)
            ]  # (5.3), Euler
        self._v = v
        self._xb = xb = [vi + sum(map(mul, row, y)) for vi, row in zip(v, self._Gy, strict=True)]  # (5.2)
        # the state-variable filters (5.22), (5.24), (5.25) share the pole p: FirstOrderFilter.step
        # written out with its coefficients computed once
        p = self.p
        a = math.exp(-p * dt)
        b = (1.0 - a) / p
        xf = []
        for f, v_i in zip(self.x_filters, xb, strict=True):
            f.y = a * f.y + b * v_i
            xf.append(f.y)
        uf = []
        for f, u_i in zip(self.u_filters, u_applied, strict=True):
            f.y = a * f.y + b * u_i
            uf.append(f.y)
        f = self.one_filter
        f.y = one_f = a * f.y + b * 1.0
        f = self.w_filter
        f.y = w_f = a * f.y + b * w
        A, B, e, g = self._A, self._B, self._e, self._k
        if saturated <= 0:
            d = self._d
            for k, i in enumerate(self.channels):
                # (5.23) D x / F = x - p x_f, then the regression target (5.27)
                z = xb[i] - p * xf[i] - sum(map(mul, A[i], xf)) - sum(map(mul, B[i], uf)) - e[i] * one_f - g[i] * w_f
                d[k] = self.estimators[k].step(z, one_f, dt)  # (5.31)-(5.36)
        xi = self.tracking.step_floats(xb, r, saturated, dt)
        return self._law(xb, r, self._d, w, xi)  # (5.43)


class DopcCore:
    """DA-DOPC (3.2)-(3.19): one-step-ahead law with Q/R weighting and an LMS disturbance estimate.

    (3.14) is printed with ``(R - B^T C^T Q C B)^{-1}``; minimising (3.3) gives ``+`` (the Hessian is
    ``2 (R + B^T C^T Q C B)``).  We use, with the Euler model (2.42)-(2.44) at the actual dt,

        u(k) = (R + B^T C^T Q C B)^{-1} B^T C^T Q (y*(k+1) - C A x(k) - C e - d_hat(k))      (3.14)

    LMS (3.18)-(3.19).  The text: the estimate is updated from "the error between the reference output
    y*(k) and the actual output y(k)".  We implement exactly that, ``d_hat(k+1) = d_hat(k) + mu (y(k) -
    y*(k))``, with the sign that makes ``d_hat`` the disturbance *as predicted* in (3.14) (a slip above
    target means an unexplained push upwards).  The printed (3.18) mixes in the model prediction, which
    with ``R > 0`` leaves a steady offset of ``rho/(1-rho)`` times the model's per-step drift; the
    tracking-error form is offset-free.  ``d_hat`` lives in output space, per step.  Weighting:
    ``Q = I``, ``R = ||C_r B||^2 / q_over_r`` -- in the thesis form (``C_r B = I``) exactly the thesis'
    Q/R ratio; in the physical form the same ratio gives the same closed-loop contraction per step.
    Unmeasured states are integrated open loop from their own rows.
    State in plain floats (``_x``, ``_dh``; the attributes give arrays).
    """

    def __init__(
        self,
        model: LinearModel,
        C_r: FloatArray,
        q_over_r: float,
        mu: float,
        known: FloatArray | None = None,
        kernel: bool = False,
    ) -> None:
        if not (q_over_r > 0 and 0.0 < mu < 1.0):
            raise DesignError(f"DA-DOPC needs Q/R > 0 and 0 < mu < 1, got {q_over_r}, {mu}")
        self.model = model
        self.known = known
        # a change of the measured input is cancelled like the thesis' (3.15) cancels d,
        # u_k = -(C_r B)^+ C_r g (w - w_0), outside the Q/R trade-off (w_0 at reset: bumpless); the
        # one-step law and the LMS handle what remains
        crb_pinv = np.linalg.pinv(C_r @ model.B)
        self._k_known = np.zeros(model.B.shape[1]) if known is None else -(crb_pinv @ (C_r @ known))
        self._w0 = 0.0
        self.C_r = C_r
        self.idx = measured_indices(model.C)
        self.unmeasured = [i for i in range(model.A.shape[0]) if i not in self.idx]
        crb = C_r @ model.B
        self.R = float(np.sum(crb**2) / crb.shape[0]) / q_over_r * np.eye(model.B.shape[1])
        self.mu = mu
        self._gain_dt = -1.0
        self._gain: FloatArray = np.zeros((model.B.shape[1], C_r.shape[0]))
        self._gain_k: tuple[tuple[float, ...], ...] = _rows(self._gain)
        self._x = [0.0] * model.A.shape[0]
        self._dh = [0.0] * C_r.shape[0]
        self._last_r: list[float] | None = None
        self.kernel = kernel
        self._A, self._B, self._C = _rows(model.A), _rows(model.B), _rows(C_r)
        self._e = _floats(model.e)
        self._kn = [0.0] * model.A.shape[0] if known is None else _floats(known)
        self._kk = _floats(self._k_known)

    @property
    def x(self) -> FloatArray:
        return np.array(self._x)

    @property
    def d_hat(self) -> FloatArray:
        return np.array(self._dh)

    @d_hat.setter
    def d_hat(self, value: FloatArray) -> None:
        self._dh = _floats(value)

    @property
    def d_values(self) -> list[float]:
        """``d_hat`` in plain floats."""
        return self._dh

    def reset(self, y: FloatArray, u0: FloatArray, w: float = 0.0) -> None:
        self._x = _floats(equilibrium_state(self.model, y, u0, self.known, w))
        self._dh = [0.0] * self.C_r.shape[0]
        self._last_r = None
        self._w0 = w

    @property
    def record(self) -> CoreRecord:
        return CoreRecord(self.x, self.d_hat)

    def _gain_for(self, dt: float) -> FloatArray:
        if dt != self._gain_dt:
            cb = self.C_r @ (dt * self.model.B)
            self._gain = np.asarray(np.linalg.solve(self.R + cb.T @ cb, cb.T), dtype=float)  # (3.14), Q = I
            self._gain_k = _rows(self._gain)
            self._gain_dt = dt
        return self._gain

    def gain_rows(self, dt: float) -> tuple[tuple[float, ...], ...]:
        """The gain of (3.14) at ``dt`` in plain floats."""
        if dt != self._gain_dt:
            self._gain_for(dt)
        return self._gain_k

    def step(
        self, y: FloatArray, r: FloatArray, u_applied: FloatArray, saturated: int, dt: float, w: float = 0.0
    ) -> FloatArray:
        if self.kernel:
            return np.array(self.step_floats(_floats(y), _floats(r), _floats(u_applied), saturated, dt, w))
        m = self.model
        x = self.x
        x_new = x.copy()
        x_new[self.idx] = y
        g = _known(m, self.known, w)
        for i in self.unmeasured:  # open-loop reconstruction of unmeasured states
            x_new[i] = x[i] + dt * (m.A[i] @ x + m.B[i] @ u_applied + m.e[i] + g[i])
        self._x = _floats(x_new)
        if self._last_r is not None and saturated <= 0:
            step = self.mu * (self.C_r @ x_new - np.array(self._last_r))  # (3.18)-(3.19)
            # conditional integration at the floor: the estimate is an integrator of the tracking error,
            # and one that keeps pushing the input into its lower limit (a coast, where the clutch
            # cannot raise the slip) only winds up
            pushes_down = saturated < 0 and float((self._gain_for(dt) @ step)[0]) > 0.0
            if not pushes_down:
                self.d_hat = self.d_hat + step
        self._last_r = _floats(r)
        u_k = self._k_known * (w - self._w0)
        free = self.C_r @ (x_new + dt * (m.A @ x_new + m.e + g + m.B @ u_k)) + self.d_hat  # C A_bar x + C e_bar + d_hat
        return np.asarray(self._gain_for(dt) @ (r - free) + u_k)

    def step_floats(
        self,
        y: Sequence[float],
        r: Sequence[float],
        u_applied: Sequence[float],
        saturated: int,
        dt: float,
        w: float = 0.0,
    ) -> list[float]:
        """:meth:`step` in plain floats: the Euler model (2.42)-(2.44), (3.14) and (3.18)-(3.19)."""
        A, B, C, e = self._A, self._B, self._C, self._e
        x = self._x
        x_new = list(x)
        for k, i in enumerate(self.idx):
            x_new[i] = y[k]
        g = [gi * w for gi in self._kn]
        for i in self.unmeasured:  # open-loop reconstruction of unmeasured states
            x_new[i] = x[i] + dt * (sum(map(mul, A[i], x)) + sum(map(mul, B[i], u_applied)) + e[i] + g[i])
        self._x = x_new
        gain = self.gain_rows(dt)
        if self._last_r is not None and saturated <= 0:
            step = [
                self.mu * (sum(map(mul, row, x_new)) - lr) for row, lr in zip(C, self._last_r, strict=True)
            ]  # (3.18)-(3.19)
            if not (saturated < 0 and sum(map(mul, gain[0], step)) > 0.0):  # conditional integration at the floor
                self._dh = [d + s for d, s in zip(self._dh, step, strict=True)]
        self._last_r = list(r)
        u_k = [k * (w - self._w0) for k in self._kk]
        x_pred = [
            xi + dt * (sum(map(mul, A[i], x_new)) + e[i] + g[i] + sum(map(mul, B[i], u_k)))
            for i, xi in enumerate(x_new)
        ]
        err = [
            ri - (sum(map(mul, row, x_pred)) + d) for ri, row, d in zip(r, C, self._dh, strict=True)
        ]  # y* - C A_bar x - C e_bar - d
        return [sum(map(mul, row, err)) + uk for row, uk in zip(gain, u_k, strict=True)]  # (3.14)


class PiCore:
    """PI on the tracked outputs with conditional-integration anti-windup (production TCUs, thesis [5]).

    Each output is treated as ``y' = -a y + g u``; ``a`` is the tracked output's own model pole
    (``-C_r A C_r^+``, diagonal) and ``g = C_r B``; gains ``k_p = 2 zeta w_n - a``, ``k_i = w_n^2`` give
    ``s^2 + 2 zeta w_n s + w_n^2``: ``u = g^+ (k_p e + k_i integral e)``.  State in plain floats
    (``_x``, ``_int``; the attributes give arrays).
    """

    def __init__(
        self, model: LinearModel, C_r: FloatArray, bandwidth: float, damping: float, kernel: bool = False
    ) -> None:
        if not (bandwidth > 0 and damping > 0):
            raise DesignError("PI needs bandwidth > 0 rad/s and damping > 0")
        self.model = model
        self.C_r = C_r
        self.idx = measured_indices(model.C)
        a = -np.diag(C_r @ model.A @ np.linalg.pinv(C_r))
        self.kp = np.maximum(2.0 * damping * bandwidth - a, 0.1 * bandwidth)
        self.ki = np.full(C_r.shape[0], bandwidth**2)
        self.g_pinv = np.linalg.pinv(C_r @ model.B)
        self._int = [0.0] * C_r.shape[0]
        self._x = [0.0] * model.A.shape[0]
        self.kernel = kernel
        self._A, self._B, self._C, self._gp = _rows(model.A), _rows(model.B), _rows(C_r), _rows(self.g_pinv)
        self._e = _floats(model.e)
        self._kp, self._ki = _floats(self.kp), _floats(self.ki)

    @property
    def x(self) -> FloatArray:
        return np.array(self._x)

    @property
    def integral(self) -> FloatArray:
        return np.array(self._int)

    @integral.setter
    def integral(self, value: FloatArray) -> None:
        self._int = _floats(value)

    def reset(self, y: FloatArray, u0: FloatArray, integral_input: FloatArray | None = None, w: float = 0.0) -> None:
        """Start with the integrator holding the input ``integral_input`` (bumpless), default none."""
        self._x = _floats(equilibrium_state(self.model, y, u0))
        self._int = [0.0] * self.C_r.shape[0]
        if integral_input is not None:
            self.integral = np.linalg.lstsq(self.g_pinv, integral_input, rcond=None)[0] / self.ki

    @property
    def record(self) -> CoreRecord:
        return CoreRecord(self.x, self.ki * self.integral)

    def step(
        self, y: FloatArray, r: FloatArray, u_applied: FloatArray, saturated: int, dt: float, w: float = 0.0
    ) -> FloatArray:
        """``w`` is accepted for a common signature; the PI's feed-forward lives in the shell."""
        if self.kernel:
            return np.array(self.step_floats(_floats(y), _floats(r), _floats(u_applied), saturated, dt, w))
        m = self.model
        x_old = self.x
        x = x_old.copy()
        x[self.idx] = y
        for i in range(len(x)):
            if i not in self.idx:
                x[i] = x_old[i] + dt * (m.A[i] @ x_old + m.B[i] @ u_applied + m.e[i])
        self._x = _floats(x)
        err = r - self.C_r @ x
        increment = err * dt
        if saturated:
            # conditional integration: hold only the channels whose increment pushes further into the
            # clamp (``saturated`` is +1 when the applied input was clamped from above, -1 from below)
            push = np.sign(self.g_pinv @ (self.ki * increment))
            if push.size == 1:
                if float(push[0]) == float(saturated):
                    increment = np.zeros_like(increment)
            else:
                increment = np.where(push == float(saturated), 0.0, increment)
        integral = self.integral + increment
        self.integral = integral
        return np.asarray(self.g_pinv @ (self.kp * err + self.ki * integral))

    def step_floats(
        self,
        y: Sequence[float],
        r: Sequence[float],
        u_applied: Sequence[float],
        saturated: int,
        dt: float,
        w: float = 0.0,
    ) -> list[float]:
        """:meth:`step` in plain floats."""
        A, B, e = self._A, self._B, self._e
        x_old = self._x
        x = list(x_old)
        for k, i in enumerate(self.idx):
            x[i] = y[k]
        for i in range(len(x)):
            if i not in self.idx:
                x[i] = x_old[i] + dt * (sum(map(mul, A[i], x_old)) + sum(map(mul, B[i], u_applied)) + e[i])
        self._x = x
        err = [ri - sum(map(mul, row, x)) for ri, row in zip(r, self._C, strict=True)]
        increment = [er * dt for er in err]
        if saturated:  # conditional integration, as in step
            ki_inc = [k * inc for k, inc in zip(self._ki, increment, strict=True)]
            push = [_sign(sum(map(mul, row, ki_inc))) for row in self._gp]
            if len(push) == 1:
                if push[0] == saturated:
                    increment = [0.0] * len(increment)
            else:
                increment = [0.0 if pu == saturated else inc for pu, inc in zip(push, increment, strict=True)]
        self._int = integral = [i + inc for i, inc in zip(self._int, increment, strict=True)]
        drive = [kp * er + ki * i for kp, er, ki, i in zip(self._kp, err, self._ki, integral, strict=True)]
        return [sum(map(mul, row, drive)) for row in self._gp]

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

Kernels.  Every core also has ``step_floats`` (``step`` calls it when built with ``kernel=True``): the
same equations in plain floats, for the 1 ms loop, where numpy's per-call overhead on 2- to 5-element
arrays is most of the cost.  It runs a function each core's ``_generate_kernel`` writes for its design
at construction -- every product of a matrix row and a vector written out left to right with the
coefficients as exact float literals, the dimensions unrolled, the coefficients that depend on ``dt``
recomputed only when it changes -- because a loop over such short rows spends its time in
``sum``/``map``/``zip``, not in the arithmetic.  ``step`` with ``kernel=False`` is the reference written
with the matrices.  The two differ by rounding only -- numpy's ``@`` goes through BLAS, whose kernels
reorder and fuse (FMA) the sums -- and both keep their state in the same plain-float attributes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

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


def _dot(row: Sequence[float | str], names: Sequence[str]) -> str:
    """Source of ``sum(map(mul, row, values))`` unrolled, the coefficients as exact float literals (or
    the names of variables holding them): the same products added in the same order to the same start,
    0.0 (``sum`` of floats accumulates from 0.0), so the same number to the bit, a zero's sign included."""
    if not row:
        return "0"
    terms = (f"{c if isinstance(c, str) else repr(float(c))} * {v}" for c, v in zip(row, names, strict=True))
    return "(0.0 + " + " + ".join(terms) + ")"


def _vars(prefix: str, n: int) -> list[str]:
    return [f"{prefix}{i}" for i in range(n)]


def _check_finite(label: str, *matrices: Sequence[Sequence[float]]) -> None:
    if not all(math.isfinite(c) for m in matrices for row in m for c in row):
        raise DesignError(f"{label}: a non-finite coefficient in the design")


def _regulator_source(tracking: _Tracking, law: AffineLaw, x: list[str], r: list[str], d: list[str]) -> list[str]:
    """Kernel lines of :meth:`_Tracking.step` (its reference-model factor ``a_r`` in scope) and of
    :class:`AffineLaw`, (4.12) / (5.43), on the named state ``x``, reference ``r`` and estimate ``d``;
    the last line returns the input."""
    lines = []
    xi_term = ""
    if tracking.enabled:
        nr = len(tracking._C)
        xi = _vars("xi", nr)
        lines += [
            *(f"    m{j} = a_r * tracking._rm[{j}] + (1.0 - a_r) * {r[j]}" for j in range(nr)),
            f"    tracking._rm = [{', '.join(f'm{j}' for j in range(nr))}]",
            *(f"    e{j} = {_dot(row, x)} - m{j}" for j, row in enumerate(tracking._C)),
            f"    if saturated and sign(-{_dot(tracking._Ki0, _vars('e', nr))}) == saturated:",
            f"        {', '.join(xi)}, = tracking._xi",
            "    else:",
            f"        {', '.join(xi)} = " + ", ".join(f"tracking._xi[{j}] + e{j} * dt" for j in range(nr)),
            f"        tracking._xi = [{', '.join(xi)}]",
        ]
    out = []
    for i, u_e in enumerate(law.u_e):
        if tracking.enabled:
            xi_term = f" - {_dot(law.K_i[i], _vars('xi', len(tracking._C)))}"
        lines.append(
            f"    out{i} = {u_e!r} - {_dot(law.K[i], x)} + {_dot(law.N[i], r)} - {_dot(law.B_d[i], d)}"
            f" + {law.k_w[i]!r} * w{xi_term}"
        )
        out.append(f"out{i}")
    lines.append(f"    return [{', '.join(out)}]")
    return lines


def _kernel_head(y: list[str], r: list[str], u: list[str]) -> list[str]:
    """The kernel's signature (that of ``step_floats``) and its arguments unpacked into the names."""
    return [
        "def step(y, r, u_applied, saturated, dt, w=0.0):",
        f"    {', '.join(y)}, = y",
        f"    {', '.join(r)}, = r",
        f"    {', '.join(u)}, = u_applied",
    ]


def _open_loop_source(
    idx: list[int],
    A: Sequence[Sequence[float]],
    B: Sequence[Sequence[float]],
    e: Sequence[float],
    names: dict[str, list[str]],
    known: bool = False,
) -> list[str]:
    """Lines setting ``xn`` from the old state ``x``: the measured states from ``y``, the others one Euler
    step of their own rows from ``x`` and the input ``u`` (plus the known input's ``g_w<i>`` with
    ``known``)."""
    x, xn, y, u = names["x"], names["xn"], names["y"], names["u"]
    lines = []
    for i in range(len(x)):
        if i in idx:
            lines.append(f"    {xn[i]} = {y[idx.index(i)]}")
        else:
            known_term = f" + g_w{i}" if known else ""
            lines.append(f"    {xn[i]} = {x[i]} + dt * ({_dot(A[i], x)} + {_dot(B[i], u)} + {e[i]!r}{known_term})")
    return lines


def _compile_kernel(lines: list[str], names: dict[str, object], label: str) -> Callable[..., list[float]]:
    """The function ``step`` the source ``lines`` define, its free names from ``names``."""
    scope = {"substeps": _substeps, "exp": math.exp, "sign": _sign, **names}
    exec(compile("\n".join(lines) + "\n", f"<{label} kernel>", "exec"), scope)
    return scope["step"]  # type: ignore[return-value]


class _Tracking:
    """Integral action's state: ``xi' = C_r x - r_m``, ``r_m`` the reference through the slip pole.

    Integrating the error against the *nominal response* ``r_m' = p (r - r_m)`` rather than against ``r``
    keeps a reference step from winding the integrator up (the feedback and the steady-state law
    already track it); what remains is the error the model does not explain, e.g. behind a ramping load.
    The integral holds while the input it asks for is clamped (anti-windup).  State in plain floats
    (``_xi``, ``_rm``); :meth:`step` on arrays, the cores' generated kernels the same in plain floats."""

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
        self._xi = [xi + e * dt for xi, e in zip(self._xi, error, strict=True)]
        return self._xi


class _GeneratedKernel:
    """A core whose ``step_floats`` is a function generated for its design (``_generate_kernel``, bound
    to the object's own filters and estimators as ``_fused``).  Copies and pickles carry the state, not
    the function: the copy generates its own."""

    _fused: Callable[..., list[float]]

    def _generate_kernel(self) -> Callable[..., list[float]]:
        raise NotImplementedError

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        del state["_fused"]
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._fused = self._generate_kernel()


@dataclass
class CoreRecord:
    """What a core exposes after each step (for status frames and logs)."""

    x_hat: FloatArray
    d_hat: FloatArray


class DDobcCore(_GeneratedKernel):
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
        self._fused = self._generate_kernel()

    def _generate_kernel(self) -> Callable[..., list[float]]:
        """:meth:`step_floats` generated for this design, as :meth:`IDobcCore._generate_kernel`: (4.5)
        by Euler with the products written out, the frozen estimate, and (4.12)."""
        law = self._law
        _check_finite("D-DOBC", self._F, self._G, self.tracking._C, law.K, law.N, law.B_d, law.K_i)
        _check_finite("D-DOBC", [law.k_w, law.u_e])
        nx, nz = self.n, len(self._F)
        ny, m = len(self.model.C), self.model.B.shape[1]
        nr = len(self.tracking._C)
        y, u, r, z = _vars("y", ny), _vars("u", m), _vars("r", nr), _vars("z", nz)
        x, d, d_old = z[:nx], z[nx:], _vars("d_old", nz - nx)
        lines = [
            *_kernel_head(y, r, u),
            "    if dt != cache[0]:",
            "        ns, h = substeps(dt)",
            f"        cache[:] = (dt, ns, h, exp(-{float(self.tracking.pole)!r} * dt))",
            "    _, ns, h, a_r = cache",
            # B_a u + L y + e_a + k_a w, the inputs in the order (u, y, 1, w)
            *(f"    drive{i} = {_dot(row, [*u, *y, '1.0', 'w'])}" for i, row in enumerate(self._G)),
            f"    {', '.join(z)}, = core._z",
            f"    {', '.join(d_old)}, = {', '.join(d)},",
            "    for _ in range(ns):  # (4.5), Euler",
            f"        {', '.join(z)} = "
            + ", ".join(f"{z[i]} + h * ({_dot(row, z)} + drive{i})" for i, row in enumerate(self._F)),
            "    if saturated > 0:  # the disturbance estimate frozen",
            f"        {', '.join(d)}, = {', '.join(d_old)},",
            f"    core._z = [{', '.join(z)}]",
            *_regulator_source(self.tracking, law, x, r, d),  # (4.12)
        ]
        return _compile_kernel(
            lines, {"core": self, "tracking": self.tracking, "cache": [math.nan, 1, 0.0, 0.0]}, "D-DOBC"
        )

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
        """:meth:`step` in plain floats: (4.5) and (4.12), by the kernel :meth:`_generate_kernel` wrote
        for this design."""
        return self._fused(y, r, u_applied, saturated, dt, w)


class IDobcCore(_GeneratedKernel):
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
        self._fused = self._generate_kernel()

    def _generate_kernel(self) -> Callable[..., list[float]]:
        """:meth:`step_floats` generated for this design: every matrix product written out with its
        coefficients as float literals, the dimensions unrolled, the per-``dt`` coefficients (substeps,
        the SVF's and the reference model's exponentials) computed again only when ``dt`` changes.
        Each row's products are summed left to right as ``sum(map(mul, row, x))`` would, so it gives
        what such a loop gives to the bit; ``tests/test_controller_kernels.py`` holds it to the numpy
        reference :meth:`step` with ``kernel=False``."""
        law = self._law
        _check_finite("I-DOBC", self._D, self._N, self._Gy, self._A, self._B, [self._e, self._k, [self.p]])
        _check_finite("I-DOBC", self.tracking._C, law.K, law.N, law.B_d, law.K_i, [law.k_w, law.u_e])
        n, m, ny = self.n, len(self.u_filters), len(self._Gy[0])
        nr, nd = len(self.tracking._C), len(self.channels)
        y, u, r, v, xb = _vars("y", ny), _vars("u", m), _vars("r", nr), _vars("v", n), _vars("xb", n)
        xf, uf, d = _vars("xf", n), _vars("uf", m), _vars("d", nd)
        track = self.tracking
        p = repr(float(self.p))
        lines = [
            *_kernel_head(y, r, u),
            "    if dt != cache[0]:",
            "        ns, h = substeps(dt)",
            f"        a = exp(-{p} * dt)",
            f"        cache[:] = (dt, ns, h, a, (1.0 - a) / {p}, exp(-{float(track.pole)!r} * dt))",
            "    _, ns, h, a, b, a_r = cache",
            # J y + H u + Y e + Y g w, the inputs in the order (y, u, 1, w)
            *(f"    drive{i} = {_dot(row, [*y, *u, '1.0', 'w'])}" for i, row in enumerate(self._D)),
            f"    {', '.join(v)}, = core._v",
            "    for _ in range(ns):  # (5.3), Euler",
            f"        {', '.join(v)} = "
            + ", ".join(f"{v[i]} + h * ({_dot(row, v)} + drive{i})" for i, row in enumerate(self._N)),
            f"    core._v = [{', '.join(v)}]",
            *(f"    {xb[i]} = {v[i]} + {_dot(row, y)}  # (5.2)" for i, row in enumerate(self._Gy)),
            f"    core._xb = [{', '.join(xb)}]",
            # the state-variable filters (5.22), (5.24), (5.25): FirstOrderFilter.step, sharing the pole p
            *(f"    x_filter{i}.y = {xf[i]} = a * x_filter{i}.y + b * {xb[i]}" for i in range(n)),
            *(f"    u_filter{i}.y = {uf[i]} = a * u_filter{i}.y + b * {u[i]}" for i in range(m)),
            "    one_filter.y = one_f = a * one_filter.y + b * 1.0",
            "    w_filter.y = w_f = a * w_filter.y + b * w",
            "    d = core._d",
            "    if saturated <= 0:",
        ]
        for k, i in enumerate(self.channels):  # (5.23) D x / F = x - p x_f, the regression target (5.27)
            lines += [
                f"        z = {xb[i]} - {p} * {xf[i]} - {_dot(self._A[i], xf)} - {_dot(self._B[i], uf)}"
                f" - {self._e[i]!r} * one_f - {self._k[i]!r} * w_f",
                f"        d[{k}] = estimator{k}(z, one_f, dt)  # (5.31)-(5.36)",
            ]
        lines.append(f"    {', '.join(d)}, = d")
        lines += _regulator_source(track, law, xb, r, d)  # (5.43)
        names: dict[str, object] = {
            "core": self,
            "tracking": track,
            "cache": [math.nan, 1, 0.0, 0.0, 0.0, 0.0],
            "one_filter": self.one_filter,
            "w_filter": self.w_filter,
            **{f"x_filter{i}": f for i, f in enumerate(self.x_filters)},
            **{f"u_filter{i}": f for i, f in enumerate(self.u_filters)},
            **{f"estimator{k}": e.step for k, e in enumerate(self.estimators)},
        }
        return _compile_kernel(lines, names, "I-DOBC")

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
        """:meth:`step` in plain floats: (5.2)-(5.3), the SVF and estimators, and (5.43), by the kernel
        :meth:`_generate_kernel` wrote for this design."""
        return self._fused(y, r, u_applied, saturated, dt, w)


class DopcCore(_GeneratedKernel):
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
        self._fused = self._generate_kernel()

    def _generate_kernel(self) -> Callable[..., list[float]]:
        """:meth:`step_floats` generated for this design, as :meth:`IDobcCore._generate_kernel`: the
        Euler model (2.42)-(2.44), the LMS (3.18)-(3.19) and (3.14), the gain of (3.14) read again only
        when ``dt`` changes (it depends on it)."""
        A, B, C, e, kn, kk = self._A, self._B, self._C, self._e, self._kn, self._kk
        _check_finite("DA-DOPC", A, B, C, [e, kn, kk, [self.mu]])
        nx, m, nr, ny = len(A), len(B[0]), len(C), len(self.idx)
        y, u, r, x, xn = _vars("y", ny), _vars("u", m), _vars("r", nr), _vars("x", nx), _vars("xn", nx)
        dh, uk, xp, err = _vars("dh", nr), _vars("uk", m), _vars("xp", nx), _vars("er", nr)
        gain = [[f"g{i}_{j}" for j in range(nr)] for i in range(m)]
        flat = [g for row in gain for g in row]
        mu = repr(float(self.mu))
        lines = [
            *_kernel_head(y, r, u),
            "    if dt != cache[0]:",
            "        cache[:] = (dt, *[g for row in core.gain_rows(dt) for g in row])",
            f"    _, {', '.join(flat)}, = cache",
            f"    {', '.join(x)}, = core._x",
            *(f"    g_w{i} = {kn[i]!r} * w" for i in range(nx)),
            *_open_loop_source(self.idx, A, B, e, {"x": x, "xn": xn, "y": y, "u": u}, known=True),
            f"    core._x = [{', '.join(xn)}]",
            f"    {', '.join(dh)}, = core._dh",
            "    last_r = core._last_r",
            "    if last_r is not None and saturated <= 0:",
            *(f"        s{j} = {mu} * ({_dot(C[j], xn)} - last_r[{j}])  # (3.18)-(3.19)" for j in range(nr)),
            # conditional integration at the floor
            f"        if not (saturated < 0 and {_dot(gain[0], _vars('s', nr))} > 0.0):",
            f"            {', '.join(dh)} = " + ", ".join(f"{dh[j]} + s{j}" for j in range(nr)),
            f"            core._dh = [{', '.join(dh)}]",
            f"    core._last_r = [{', '.join(r)}]",
            "    w_step = w - core._w0",
            *(f"    {uk[i]} = {kk[i]!r} * w_step" for i in range(m)),
            *(
                f"    {xp[i]} = {xn[i]} + dt * ({_dot(A[i], xn)} + {e[i]!r} + g_w{i} + {_dot(B[i], uk)})"
                for i in range(nx)
            ),
            *(f"    {err[j]} = {r[j]} - ({_dot(C[j], xp)} + {dh[j]})" for j in range(nr)),
            f"    return [{', '.join(f'{_dot(gain[i], err)} + {uk[i]}' for i in range(m))}]  # (3.14)",
        ]
        return _compile_kernel(lines, {"core": self, "cache": [math.nan] * (1 + len(flat))}, "DA-DOPC")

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
        """:meth:`step` in plain floats: the Euler model (2.42)-(2.44), (3.14) and (3.18)-(3.19), by the
        kernel :meth:`_generate_kernel` wrote for this design."""
        return self._fused(y, r, u_applied, saturated, dt, w)


class PiCore(_GeneratedKernel):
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
        self._fused = self._generate_kernel()

    def _generate_kernel(self) -> Callable[..., list[float]]:
        """:meth:`step_floats` generated for this design, as :meth:`IDobcCore._generate_kernel`."""
        A, B, C, e, gp, kp, ki = self._A, self._B, self._C, self._e, self._gp, self._kp, self._ki
        _check_finite("PI", A, B, C, gp, [e, kp, ki])
        nx, m, nr, ny = len(A), len(B[0]), len(C), len(self.idx)
        y, u, r, x, xn = _vars("y", ny), _vars("u", m), _vars("r", nr), _vars("x", nx), _vars("xn", nx)
        err, inc, integ, drive = _vars("er", nr), _vars("inc", nr), _vars("i", nr), _vars("dr", nr)
        lines = [
            *_kernel_head(y, r, u),
            f"    {', '.join(x)}, = core._x",
            *_open_loop_source(self.idx, A, B, e, {"x": x, "xn": xn, "y": y, "u": u}),
            f"    core._x = [{', '.join(xn)}]",
            *(f"    {err[j]} = {r[j]} - {_dot(C[j], xn)}" for j in range(nr)),
            *(f"    {inc[j]} = {err[j]} * dt" for j in range(nr)),
            "    if saturated:  # conditional integration: hold the channels pushing further into the clamp",
            *(f"        ki_inc{j} = {ki[j]!r} * {inc[j]}" for j in range(nr)),
            *(f"        push{i} = sign({_dot(row, _vars('ki_inc', nr))})" for i, row in enumerate(gp)),
        ]
        if len(gp) == 1:
            lines += ["        if push0 == saturated:", f"            {', '.join(inc)}, = {', '.join(['0.0'] * nr)},"]
        else:
            lines += [f"        {inc[j]} = 0.0 if push{j} == saturated else {inc[j]}" for j in range(nr)]
        lines += [
            f"    {', '.join(integ)}, = core._int",
            f"    {', '.join(integ)}, = " + ", ".join(f"{integ[j]} + {inc[j]}" for j in range(nr)) + ",",
            f"    core._int = [{', '.join(integ)}]",
            *(f"    {drive[j]} = {kp[j]!r} * {err[j]} + {ki[j]!r} * {integ[j]}" for j in range(nr)),
            f"    return [{', '.join(_dot(row, drive) for row in gp)}]",
        ]
        return _compile_kernel(lines, {"core": self}, "PI")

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
        """:meth:`step` in plain floats, by the kernel :meth:`_generate_kernel` wrote for this design."""
        return self._fused(y, r, u_applied, saturated, dt, w)

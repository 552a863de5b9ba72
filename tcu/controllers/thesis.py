"""The thesis-form controllers (B = I, C = I, Chapters 3-6) in two variants, and the no-cancellation
baselines of Figs 3.2b, 4.14a and 5.7.

``tuned`` is the project's design (:class:`ThesisConfig`, the cores of :mod:`tcu.controllers.core`);
``printed`` is each design as the thesis prints it.  Names: ``dopc`` (DA-DOPC at the slow Q/R = 3e4),
``dopc_fast`` (DA-DOPC at the fast Q/R = 15e15, Figs 6.2b-6.5b), ``ddobc``, ``idobc`` (RLS, the
estimator Chapter 6 keeps), ``idobc_lms`` (I-DOBC with the LMS (5.36)), ``pi`` (the industry baseline,
the same in both variants: the thesis has no PI).

The printed designs
-------------------
* **D-DOBC** (4.3)-(4.12): observer (4.5) with ``L0 = [L; 0]`` -- ``L`` places the three poles of
  ``A - L C`` (Ackermann, as the thesis does), the disturbance row gets no correction, and ``F = 0`` (the
  constant disturbance model "F = identity for unity gain" is the discrete identity, see
  :func:`tcu.controllers.design.augmented_model`).  Its error dynamics are ``[[A - LC, W], [0, 0]]``:
  the estimate ``d_hat`` is never driven by the measurements and stays at its start value, so the printed
  D-DOBC runs but cannot cancel anything -- it *is* its no-cancellation baseline.  The nearest design
  that estimates d is the full augmented gain of the ``tuned`` variant.
* **DA-DOPC** (3.14)-(3.19): the one-step-ahead law on the disturbance-free Euler model (2.42)-(2.45),
  ``u = (R + B_bar^T B_bar)^-1 B_bar^T (y* - C A_bar x - C E_bar)`` ((3.14) with the sign that minimises
  (3.3): its Hessian is ``2 (R + B_bar^T C^T Q C B_bar)``), then the full cancellation (3.15)
  ``u_bar = u - B_bar^+ d_hat``.  (3.15) prints ``B^+``; the step from (3.16) to (3.17) uses
  ``B_bar B^+ = I``, which holds for ``B_bar^+ = B^+ / dt`` only -- we use that, since with ``B^+`` of
  ``B = I`` the cancellation would be 1000x too weak to give (3.17).  LMS (3.18)-(3.19) on the error
  "between the reference output y*(k) and the actual output y(k)" (the text's words; the printed (3.18)
  contains the unknown d(k)): ``d_hat(k+1) = d_hat(k) + mu (y(k) - y*(k))``, a per-step speed.  With
  the cancellation active that error is ``d - d_hat`` at the fast Q/R, so the LMS is a first-order
  estimate of d; at the slow Q/R it is an integral loop around a 29 1/s OSA loop, stable only for
  ``mu < dt^2 / (R + dt^2) = 0.029`` (the "ringing" of Chapter 3).  The thesis gives no mu; we take 0.01.
* **I-DOBC** (5.2)-(5.43): the UIO of Section 5.2 is *degenerate* in the thesis form: with ``C = I`` and
  ``W = I``, ``G = W (C W)^+ = I``, ``Y = I - G C = 0``, ``H = Y B = 0``, so ``x_bar = w + y`` with
  ``w' = N w``: ``x_bar = y`` after the first instants.  The SVF (5.21)-(5.28) with pole p, then RLS
  (5.31)-(5.35) with **lambda = 1** (no forgetting, as printed) or LMS (5.36) ``theta += mu e`` with its
  own step size mu (not normalised: the effective per-step gain is ``mu phi = mu / p``).  (5.33) prints
  ``P(k-1) = P(k-2) + ...``: with that sign and ``P(-1) = sigma = 1e9`` the covariance doubles every
  step and overflows within the first second (:func:`printed_rls_overflow_step` measures the step),
  after which the estimate is NaN -- the printed covariance cannot run, so ``printed`` runs the nearest
  that can, the textbook RLS with the minus sign and lambda = 1.  The law is (5.43),
  ``u = -K x_bar + N r - B_d d_hat`` with ``B_d = B^+ = I`` (5.42).
* **Constants.**  The printed designs use the thesis' model (2.31)/(2.45) *with* the constant term E of
  (2.27d, h), engine and load torque included (T_p = T_t = 50 N·m, the balance the study plant applies):
  ``d`` is then the random disturbance alone and every estimate starts at 0 (theta_0 = 0, (5.34)).  The
  tuned cores are built on the fluid-only ``e`` and estimate the torques as part of d.
* Poles the thesis does not print are the tuned ones (feedback -20/-25/-30 rad/s, state observer
  -200/-220/-240 rad/s, "faster than the state feedback"; SVF pole 1000 rad/s).

No-cancellation baselines (``cancel=False``, built from the printed designs): the same law with the
cancellation term removed -- ``d_hat`` is not subtracted (D-DOBC, I-DOBC) and DA-DOPC is the plain OSA
(3.14) without (3.15) -- on the model with E, so the constant torques stay balanced and only the random
disturbance is left uncancelled, the comparison Figs 3.2b, 4.14a and 5.7 make.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from tcc_shared.errors import ConfigError
from tcc_shared.physics.linear_model import FloatArray, LinearModel, thesis_form
from tcc_shared.physics.params import TorqueConverterParams
from tcu.controllers.core import DDobcCore, DopcCore, IDobcCore, PiCore
from tcu.controllers.design import design_regulator, design_uio, observer_gain
from tcu.controllers.estimators import EstimatorKind

Variant = Literal["printed", "tuned"]
VARIANTS: tuple[Variant, ...] = ("printed", "tuned")
THESIS_CONTROLLERS: tuple[str, ...] = ("dopc", "dopc_fast", "ddobc", "idobc", "idobc_lms", "pi")
"""Controller names of the thesis study (``dopc_fast`` and ``idobc_lms`` are thesis-form only)."""
BASELINE_CONTROLLERS: tuple[str, ...] = ("dopc", "dopc_fast", "ddobc", "idobc")
"""Controllers with a cancellation term, hence a no-cancellation baseline."""
BALANCE_TORQUE = 50.0
"""N·m, the constant engine and load torque of (2.27d, h) (T_p = T_t); the study plant applies it."""
MAX_SUBSTEP = 1e-3


@dataclass(frozen=True)
class ThesisConfig:
    """Thesis-form tuning (B = I, C = I).  The thesis gives no pole values; these follow its text:
    observers faster than the state feedback, a 'fast' observer for D-DOBC (Fig. 4.5), Q/R = 3e4
    ('slow', Chapter 6) for DA-DOPC, and I-DOBC estimates above the disturbance's 20 Hz corner (its
    Figs 5.8-5.11 track the disturbance closely): SVF pole 1000 rad/s, RLS lambda 0.8 / LMS mu 0.2 per
    ms (~220 rad/s).  The thesis form measures all states noise-free, so nothing limits these.

    The ``printed_*`` fields are used by the ``printed`` variant only (module docstring)."""

    feedback_poles: tuple[float, float, float] = (-20.0, -25.0, -30.0)
    observer_poles: tuple[float, ...] = (-200.0, -220.0, -240.0, -260.0, -280.0, -300.0)
    uio_rates: tuple[float, float, float] = (200.0, 200.0, 200.0)
    svf_pole: float = 1000.0
    estimator: EstimatorKind = "rls"
    rls_forgetting: float = 0.8
    lms_mu: float = 0.2
    dopc_q_over_r: float = 3.0e4
    dopc_mu: float = 0.05
    pi_bandwidth: float = 20.0
    pi_damping: float = 0.9
    dopc_fast_q_over_r: float = 15.0e15
    """The thesis' fast Q/R (Figs 6.2b-6.5b)."""
    printed_state_observer_poles: tuple[float, float, float] = (-200.0, -220.0, -240.0)
    """rad/s, eig(A - L C) of the printed D-DOBC observer (4.3)."""
    printed_dopc_mu: float = 0.01
    """Per-step LMS gain (3.19) of the printed DA-DOPC (not printed; < 0.029 for stability at Q/R 3e4)."""
    printed_rls_forgetting: float = 1.0
    """The printed RLS (5.31)-(5.35) has no forgetting."""
    printed_rls_sigma: float = 1e9
    """P(-1) = sigma (5.35), 'a large positive number'."""
    printed_lms_mu: float = 20.0
    """Step size of the printed LMS (5.36), ``theta += mu e``: per-step gain ``mu / p`` = 0.02 at p = 1000
    rad/s (~20 rad/s, below the disturbance's 126 rad/s corner: "tracks the average shape", Fig. 6.10)."""

    def __post_init__(self) -> None:
        for name in ("svf_pole", "dopc_q_over_r", "dopc_fast_q_over_r", "pi_bandwidth", "printed_lms_mu"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"thesis config: {name} must be a finite positive number, got {v!r}")
        for name in ("rls_forgetting", "printed_rls_forgetting"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ConfigError(f"thesis config: {name} must be in (0, 1]")
        for name in ("lms_mu", "dopc_mu", "printed_dopc_mu"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(f"thesis config: {name} must be in (0, 1)")
        poles = (*self.feedback_poles, *self.observer_poles, *self.printed_state_observer_poles)
        if any((not math.isfinite(p)) or p >= 0 for p in poles):
            raise ConfigError("thesis config: poles must be finite and negative")


def thesis_model(tc: TorqueConverterParams | None = None, torques: bool = True) -> LinearModel:
    """The thesis' linear model (2.31); with ``torques`` its constant term E includes the engine and load
    torques of (2.27d, h) (``BALANCE_TORQUE`` each), rad/s^2."""
    m = thesis_form(tc)
    if not torques:
        return m
    return replace(m, e=m.e + m.G_w @ np.array([BALANCE_TORQUE, BALANCE_TORQUE]))


def torque_term(tc: TorqueConverterParams | None = None) -> FloatArray:
    """The engine/load part of E, rad/s^2 (what the tuned cores estimate as part of d)."""
    m = thesis_form(tc)
    return np.asarray(m.G_w @ np.array([BALANCE_TORQUE, BALANCE_TORQUE]), dtype=float)


@dataclass
class ThesisRecord:
    """Estimates after a step: state (rad/s) and disturbance (rad/s^2, or per step for DA-DOPC)."""

    x_hat: FloatArray
    d_hat: FloatArray


def _substeps(dt: float) -> tuple[int, float]:
    n = max(1, math.ceil(dt / MAX_SUBSTEP - 1e-9))
    return n, dt / n


class PrintedDDobc:
    """D-DOBC as printed: observer (4.5) with ``L0 = [L; 0]``, ``F = 0``, law (4.12) with
    ``B_d = B^+``.

    Parameters
    ----------
    model : LinearModel
        Thesis model with E (:func:`thesis_model`).
    feedback_poles : list of float
        rad/s, eig(A - B K) (4.6).
    state_observer_poles : list of float
        rad/s, eig(A - L C) (4.3).
    cancel : bool
        False drops ``-B_d d_hat`` (Fig. 4.14a) -- identical here, since ``d_hat`` never moves.
    """

    def __init__(
        self, model: LinearModel, feedback_poles: list[float], state_observer_poles: list[float], cancel: bool = True
    ) -> None:
        n = model.A.shape[0]
        self.model = model
        self.cancel = cancel
        W = np.eye(n)
        self.regulator = design_regulator(model, W, model.C, feedback_poles, "pinv")
        self.L = observer_gain(model.A, model.C, state_observer_poles)
        self.L0 = np.vstack((self.L, np.zeros((n, model.C.shape[0]))))  # (4.5): L0 = [L; 0]
        self.A_a = np.block([[model.A, W], [np.zeros((n, n)), np.zeros((n, n))]])  # F = 0
        C_a = np.hstack((model.C, np.zeros((model.C.shape[0], n))))
        self.Fz = self.A_a - self.L0 @ C_a
        B_a = np.vstack((model.B, np.zeros((n, model.B.shape[1]))))
        e_a = np.concatenate((model.e, np.zeros(n)))
        self.G = np.hstack((B_a, self.L0, e_a[:, None]))
        self.n = n
        self.z = np.zeros(2 * n)

    def reset(self, y: FloatArray, u0: FloatArray) -> None:
        self.z = np.concatenate((np.asarray(y, dtype=float), np.zeros(self.n)))  # x_hat = y, d_hat(0) = 0

    @property
    def record(self) -> ThesisRecord:
        return ThesisRecord(self.z[: self.n].copy(), self.z[self.n :].copy())

    def step(self, y: FloatArray, r: FloatArray, u_applied: FloatArray, saturated: int, dt: float) -> FloatArray:
        k, h = _substeps(dt)
        drive = self.G @ np.concatenate((u_applied, y, (1.0,)))
        z = self.z
        for _ in range(k):
            z = z + h * (self.Fz @ z + drive)  # (4.5), Euler
        self.z = z
        d = z[self.n :] if self.cancel else np.zeros(self.n)
        return self.regulator.law(z[: self.n], r, d)  # (4.12)


class PrintedRls:
    """RLS (5.31)-(5.35) for ``z = phi theta``.  ``sign=+1`` is (5.33) as printed (the covariance grows and
    overflows); ``sign=-1`` the textbook update.  ``lam`` per step (1 = printed)."""

    __slots__ = ("lam", "p", "sign", "theta")

    def __init__(self, sigma: float, lam: float = 1.0, sign: int = -1, theta0: float = 0.0) -> None:
        self.p = sigma  # (5.35)
        self.theta = theta0  # (5.34)
        self.lam = lam
        self.sign = sign

    def step(self, z: float, phi: float) -> float:
        e = z - phi * self.theta  # (5.31)
        denom = self.lam + phi * self.p * phi
        k = self.p * phi / denom
        self.theta += k * e  # (5.32)
        self.p = (self.p + self.sign * self.p * phi * phi * self.p / denom) / self.lam  # (5.33)
        return self.theta


class PrintedLms:
    """LMS (5.36) as printed: ``theta += mu e``, ``e = z - phi theta`` (no normalisation)."""

    __slots__ = ("mu", "theta")

    def __init__(self, mu: float, theta0: float = 0.0) -> None:
        self.mu = mu
        self.theta = theta0

    def step(self, z: float, phi: float) -> float:
        self.theta += self.mu * (z - phi * self.theta)  # (5.36)
        return self.theta


def printed_rls_overflow_step(sigma: float = 1e9, svf_pole: float = 1000.0, dt: float = 1e-3) -> int:
    """Step at which the printed (5.33) covariance (``+`` sign, lambda = 1) becomes inf, for the SVF
    regressor ``phi = 1_f`` started at its steady value ``1/p``; -1 if it stays finite for 10^5 steps."""
    rls = PrintedRls(sigma, 1.0, sign=+1)
    phi = 1.0 / svf_pole
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(100_000):
            rls.step(0.0, phi)
            if not math.isfinite(rls.p):
                return k + 1
    return -1


class _Svf:
    """``y = x / (D + p)`` (5.22)-(5.25), exact for a held input."""

    __slots__ = ("p", "y")

    def __init__(self, p: float, x0: float) -> None:
        self.p = p
        self.y = x0 / p

    def step(self, x: float, dt: float) -> float:
        a = math.exp(-self.p * dt)
        self.y = a * self.y + (1.0 - a) / self.p * x
        return self.y


class PrintedIDobc:
    """I-DOBC as printed: UIO (5.2)-(5.15), SVF (5.21)-(5.28), RLS with lambda = 1 or LMS (5.36), law
    (5.43).

    Parameters
    ----------
    model : LinearModel
        Thesis model with E.
    feedback_poles : list of float
        rad/s, eig(A - B K) (5.37).
    uio_rates : list of float
        1/s, eig(N) = -rates (step two of Section 5.2).
    svf_pole : float
        p of (5.21), rad/s.
    estimator : ``"rls"`` or ``"lms"``
    rls_sigma, rls_forgetting, lms_mu : float
        (5.35), lambda per step, and mu of (5.36).
    cancel : bool
        False drops ``-B_d d_hat`` (Fig. 5.7).
    """

    def __init__(
        self,
        model: LinearModel,
        feedback_poles: list[float],
        uio_rates: list[float],
        svf_pole: float,
        estimator: EstimatorKind = "rls",
        rls_sigma: float = 1e9,
        rls_forgetting: float = 1.0,
        lms_mu: float = 20.0,
        cancel: bool = True,
    ) -> None:
        n = model.A.shape[0]
        self.model = model
        self.cancel = cancel
        W = np.eye(n)
        self.regulator = design_regulator(model, W, model.C, feedback_poles, "pinv")
        self.uio = design_uio(model, W, uio_rates)
        self.p = svf_pole
        self.n = n
        self.estimator = estimator
        self._est_args = (rls_sigma, rls_forgetting, lms_mu)
        self._A = model.A.tolist()
        self._B = model.B.tolist()
        self._e = model.e.tolist()
        self._wdrive = np.hstack((self.uio.J, self.uio.H, self.uio.Ye[:, None]))
        self.reset(np.zeros(n), np.zeros(model.B.shape[1]))

    def reset(self, y: FloatArray, u0: FloatArray) -> None:
        sigma, lam, mu = self._est_args
        self.w = np.zeros(self.n)  # x_bar(0) = y
        self.x_bar = np.asarray(y, dtype=float).copy()
        self.x_f = [_Svf(self.p, float(v)) for v in self.x_bar]
        self.u_f = [_Svf(self.p, float(v)) for v in u0]
        self.one_f = _Svf(self.p, 1.0)
        self.estimators: list[PrintedRls | PrintedLms] = [
            PrintedRls(sigma, lam) if self.estimator == "rls" else PrintedLms(mu) for _ in range(self.n)
        ]
        self.d_hat = np.zeros(self.n)

    @property
    def record(self) -> ThesisRecord:
        return ThesisRecord(self.x_bar.copy(), self.d_hat.copy())

    def step(self, y: FloatArray, r: FloatArray, u_applied: FloatArray, saturated: int, dt: float) -> FloatArray:
        k, h = _substeps(dt)
        drive = self._wdrive @ np.concatenate((y, u_applied, (1.0,)))
        w = self.w
        for _ in range(k):
            w = w + h * (self.uio.N @ w + drive)  # (5.3), Euler
        self.w = w
        self.x_bar = w + self.uio.G @ y  # (5.2)
        xb = self.x_bar.tolist()
        xf = [f.step(v, dt) for f, v in zip(self.x_f, xb, strict=True)]  # (5.22)
        uf = [f.step(float(v), dt) for f, v in zip(self.u_f, u_applied, strict=True)]  # (5.24)
        one_f = self.one_f.step(1.0, dt)  # (5.25)
        A, B, e, p = self._A, self._B, self._e, self.p
        for i in range(self.n):
            z = (
                (xb[i] - p * xf[i])  # (5.23): D x / F = x - p x_f
                - sum(A[i][j] * xf[j] for j in range(self.n))
                - sum(B[i][j] * uf[j] for j in range(len(uf)))
                - e[i] * one_f
            )  # (5.27)
            self.d_hat[i] = self.estimators[i].step(z, one_f)  # (5.31)-(5.36)
        d = self.d_hat if self.cancel else np.zeros(self.n)
        return self.regulator.law(self.x_bar, r, d)  # (5.43)


class PrintedDopc:
    """DA-DOPC as printed: OSA law (3.14) on the Euler model, full cancellation (3.15), LMS
    (3.18)-(3.19) on the tracking error (module docstring).

    Parameters
    ----------
    model : LinearModel
        Thesis model with E (C = I: every state measured).
    q_over_r : float
        Q/R weighting ratio, ``Q = I``, ``R = I / q_over_r``.
    mu : float
        Per-step LMS gain, 0 < mu < 1.
    cancel : bool
        False: the plain OSA (3.14) without (3.15) (Fig. 3.2b).
    """

    def __init__(self, model: LinearModel, q_over_r: float, mu: float, cancel: bool = True) -> None:
        if not (q_over_r > 0 and 0.0 < mu < 1.0):
            raise ConfigError(f"DA-DOPC needs Q/R > 0 and 0 < mu < 1, got {q_over_r}, {mu}")
        self.model = model
        self.q_over_r = q_over_r
        self.mu = mu
        self.cancel = cancel
        self.R = np.eye(model.B.shape[1]) / q_over_r
        self.d_hat = np.zeros(model.A.shape[0])
        self._last_r: FloatArray | None = None
        self._gain_dt = -1.0
        self._gain = np.zeros((model.B.shape[1], model.C.shape[0]))
        self._bbar_pinv = np.zeros((model.B.shape[1], model.A.shape[0]))
        self.x = np.zeros(model.A.shape[0])

    def reset(self, y: FloatArray, u0: FloatArray) -> None:
        self.x = np.asarray(y, dtype=float).copy()
        self.d_hat = np.zeros(self.model.A.shape[0])
        self._last_r = None

    @property
    def record(self) -> ThesisRecord:
        return ThesisRecord(self.x.copy(), self.d_hat.copy())

    def _gains(self, dt: float) -> tuple[FloatArray, FloatArray]:
        if dt != self._gain_dt:
            cb = self.model.C @ (dt * self.model.B)  # C B_bar (2.43)
            self._gain = np.asarray(np.linalg.solve(self.R + cb.T @ cb, cb.T), dtype=float)  # (3.14), Q = I
            self._bbar_pinv = np.asarray(np.linalg.pinv(dt * self.model.B), dtype=float)  # B_bar^+ of (3.15)-(3.17)
            self._gain_dt = dt
        return self._gain, self._bbar_pinv

    def step(self, y: FloatArray, r: FloatArray, u_applied: FloatArray, saturated: int, dt: float) -> FloatArray:
        m = self.model
        x = np.asarray(y, dtype=float)
        self.x = x.copy()
        if self.cancel and self._last_r is not None:
            self.d_hat = self.d_hat + self.mu * (m.C @ x - self._last_r)  # (3.18)-(3.19)
        self._last_r = np.asarray(r, dtype=float).copy()
        gain, bbar_pinv = self._gains(dt)
        free = m.C @ (x + dt * (m.A @ x + m.e))  # C A_bar x + C E_bar (2.42), (2.44)
        u = gain @ (r - free)  # (3.14)
        if self.cancel:
            u = u - bbar_pinv @ self.d_hat  # (3.15)
        return np.asarray(u)


ThesisCore = DDobcCore | IDobcCore | DopcCore | PiCore | PrintedDDobc | PrintedIDobc | PrintedDopc


def _known(name: str) -> str:
    if name not in THESIS_CONTROLLERS:
        raise ConfigError(f"unknown thesis controller {name!r}; choose one of {', '.join(THESIS_CONTROLLERS)}")
    return name


def make_thesis_controller(
    name: str,
    tc: TorqueConverterParams | None = None,
    config: ThesisConfig | None = None,
    variant: str = "tuned",
    cancel: bool = True,
) -> ThesisCore:
    """Build controller ``name`` on the thesis' own linear model (three inputs, all states measured).

    Parameters
    ----------
    name : str
        One of :data:`THESIS_CONTROLLERS`.
    tc : TorqueConverterParams, optional
        Converter parameters (Table 2.1 by default).
    config : ThesisConfig, optional
    variant : ``"tuned"`` or ``"printed"``
        ``tuned``: the project's design (:class:`ThesisConfig` on the cores of :mod:`tcu.controllers.core`);
        ``printed``: each design as the thesis prints it (module docstring).
    cancel : bool
        False builds the no-cancellation baseline (printed designs only; ``pi`` has none).

    Raises
    ------
    ConfigError
        Unknown name or variant, or a baseline asked of a controller without cancellation.
    """
    name = _known(name)
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}; choose printed or tuned")
    cfg = config or ThesisConfig()
    if not cancel:
        if name not in BASELINE_CONTROLLERS:
            raise ConfigError(f"{name} has no cancellation term, hence no no-cancellation baseline")
        variant = "printed"
    eye = np.eye(3)
    if name == "pi":
        return PiCore(thesis_form(tc), eye, cfg.pi_bandwidth, cfg.pi_damping)
    if variant == "tuned":
        model = thesis_form(tc)
        if name == "ddobc":
            return DDobcCore(model, eye, eye, list(cfg.feedback_poles), list(cfg.observer_poles), "pinv")
        if name in ("idobc", "idobc_lms"):
            return IDobcCore(
                model,
                eye,
                eye,
                list(cfg.feedback_poles),
                list(cfg.uio_rates),
                cfg.svf_pole,
                "lms" if name == "idobc_lms" else cfg.estimator,
                cfg.rls_forgetting,
                cfg.lms_mu,
                "pinv",
            )
        q = cfg.dopc_fast_q_over_r if name == "dopc_fast" else cfg.dopc_q_over_r
        return DopcCore(model, eye, q, cfg.dopc_mu)
    model = thesis_model(tc)
    if name == "ddobc":
        return PrintedDDobc(model, list(cfg.feedback_poles), list(cfg.printed_state_observer_poles), cancel)
    if name in ("idobc", "idobc_lms"):
        return PrintedIDobc(
            model,
            list(cfg.feedback_poles),
            list(cfg.uio_rates),
            cfg.svf_pole,
            "lms" if name == "idobc_lms" else "rls",
            cfg.printed_rls_sigma,
            cfg.printed_rls_forgetting,
            cfg.printed_lms_mu,
            cancel,
        )
    q = cfg.dopc_fast_q_over_r if name == "dopc_fast" else cfg.dopc_q_over_r
    return PrintedDopc(model, q, cfg.printed_dopc_mu, cancel)


def disturbance_estimate(core: Any, dt: float, torque: FloatArray) -> FloatArray:
    """The core's estimate of the random disturbance d, rad/s^2, comparable to the plant's d.

    The tuned cores estimate d plus the engine/load torques ``torque`` (their model lacks them) and
    DA-DOPC's estimate is a per-step speed; both are converted.  NaN for the PI.
    """
    d = np.asarray(core.record.d_hat, dtype=float)
    if isinstance(core, PrintedDopc):
        return d / dt
    if isinstance(core, DopcCore):
        return d / dt - torque
    if isinstance(core, (DDobcCore, IDobcCore)):
        return d - torque
    if isinstance(core, (PrintedDDobc, PrintedIDobc)):
        return d
    return np.full(3, math.nan)

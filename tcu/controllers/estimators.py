"""Disturbance extraction for I-DOBC: the state-variable filter (5.21)-(5.28) and the recursive
estimators RLS (5.31)-(5.35) and LMS (5.36).  Scalar, per state channel, pure Python floats (a
per-tick cost of a few microseconds).

State-variable filter.  With ``F(D) = D + p`` (5.21) the filtered signals need no derivative:
``x_f = x / F``, and ``D x / F = x - p x_f`` (5.23).  Each filter is discretised exactly for a
zero-order-held input: ``x_f(k+1) = a x_f(k) + (1 - a)/p x(k)``, ``a = exp(-p dt)``.  Then (5.27)

    z_i = D x_i/F - A_i x_f - B_i u_f - e_i 1_f  =  1_f d_i                       (5.28)

is a linear regression ``z = phi theta`` with ``phi = 1_f`` and ``theta = d_i`` (5.29)-(5.30).

Resolutions
-----------
* (5.33) prints ``P(k-1) = P(k-2) + ...``; the RLS covariance update subtracts.  We also add a
  forgetting factor ``lambda`` (``lambda = 1`` is the printed algorithm): without it the gain decays as
  1/k and a time-varying disturbance cannot be tracked.
* (5.36) prints ``theta += mu e``.  We normalise by the regressor (NLMS, ``theta += mu e / phi``) so that
  ``0 < mu < 1`` is the dimensionless per-step gain the text asks for, whatever ``p`` is.
"""

from __future__ import annotations

import math
from typing import Literal

EstimatorKind = Literal["rls", "lms"]


class FirstOrderFilter:
    """``y = x / (D + p)`` discretised exactly with the input held over each step."""

    __slots__ = ("p", "y")

    def __init__(self, p: float) -> None:
        self.p = p
        self.y = 0.0

    def reset(self, x0: float = 0.0) -> None:
        """Start in steady state for a constant input ``x0``."""
        self.y = x0 / self.p

    def step(self, x: float, dt: float) -> float:
        a = math.exp(-self.p * dt)
        self.y = a * self.y + (1.0 - a) / self.p * x
        return self.y


class ScalarRls:
    """RLS (5.31)-(5.35) for ``z = phi theta`` with forgetting factor ``lam`` (per 1 ms of time)."""

    __slots__ = ("_dt", "_lam_dt", "lam", "p", "p0", "theta", "theta0")

    def __init__(self, sigma: float = 1e9, lam: float = 0.95, theta0: float = 0.0) -> None:
        self.p0 = sigma
        self.lam = lam
        self.theta0 = theta0
        self._dt = math.nan
        self._lam_dt = lam
        self.reset()

    def reset(self) -> None:
        self.p = self.p0  # (5.35) P(-1) = sigma I
        self.theta = self.theta0  # (5.34)

    def step(self, z: float, phi: float, dt: float = 1e-3) -> float:
        if dt != self._dt:  # the forgetting factor over dt, computed again only when dt changes
            self._lam_dt = self.lam ** (dt / 1e-3)
            self._dt = dt
        lam = self._lam_dt
        e = z - phi * self.theta  # (5.31)
        k = self.p * phi / (lam + phi * self.p * phi)
        self.theta += k * e  # (5.32)
        self.p = (self.p - k * phi * self.p) / lam  # (5.33), sign corrected, with forgetting
        self.p = min(self.p, self.p0)
        return self.theta


class ScalarLms:
    """Normalised LMS (5.36): ``theta += mu e / phi`` -- ``mu`` per 1 ms of time, 0 < mu < 1."""

    __slots__ = ("mu", "theta", "theta0")

    def __init__(self, mu: float = 0.05, theta0: float = 0.0) -> None:
        self.mu = mu
        self.theta0 = theta0
        self.reset()

    def reset(self) -> None:
        self.theta = self.theta0

    def step(self, z: float, phi: float, dt: float = 1e-3) -> float:
        if abs(phi) < 1e-12:
            return self.theta
        gain = 1.0 - (1.0 - self.mu) ** (dt / 1e-3)
        self.theta += gain * (z - phi * self.theta) / phi
        return self.theta

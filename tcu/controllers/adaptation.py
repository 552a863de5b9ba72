"""Online clutch calibration: the clutch's torque per pressure, learned in a held slip.

The TCU converts a torque request to pressure with (2.5), ``T = k (p - p_kiss)``; ``k = mu n r A``
varies by 20-30 % with lining temperature, ageing and part tolerance, and nothing in the thesis' designs
learns it.  As production TCUs adapt their clutch tables, the torque balance of the pump shaft gives the
clutch torque actually transmitted while the clutch slips,

    T_c = T_engine - T_pump(omega_p, omega_t) - J_p omega_p'                     (2.6) with T_p = 0

(``T_engine`` from ENGINE_TORQUE, ``T_pump`` from the TCU's K-factor map, ``J_p`` nominal), and a
recursive least-squares fit of ``T_c = theta (p - p_kiss) / p_ref`` on the predicted applied pressure
gives ``k = theta / p_ref``.  All four signals pass the same low-pass, so the firing pulses and the
signals' different lags do not enter the regression.

The kiss point is not fitted online: a held slip excites one pressure level, where ``k`` and ``p_kiss``
trade off exactly and a two-parameter fit drifts along that line; it comes from the calibration file
(learned at several pressures, e.g. end of line), and the output stage's band below the nominal kiss
point covers its tolerance.  An unreported load on the pump shaft (an A/C compressor, a misfire) is
indistinguishable from clutch torque in this balance and is learned as gain: the band bounds it.

The fit is a Kalman filter on a random-walk parameter (the calibration drifts over ``forgetting_time``)
whose variance is capped at its prior, learning only when the shell says so (held slip, no saturation,
no fault, valid engine torque), clipped to a band around the nominal.  Pure object: ``step`` takes dt.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from tcu.converter import CapacityMap
from tcu.errors import ConfigError

P_REF = 1e5
"""Pa: the regression's pressure scale, so that both parameters are in N·m."""


@dataclass(frozen=True)
class Calibration:
    """A clutch calibration: torque per Pa above the kiss point and the kiss pressure."""

    torque_per_pa: float
    """N·m/Pa."""
    kiss_pa: float
    """Pa."""
    updates: int = 0
    """Regression updates it is based on (0: the nominal)."""

    def to_json(self) -> str:
        return json.dumps(
            {"format": 1, "torque_per_pa": self.torque_per_pa, "kiss_kpa": self.kiss_pa / 1e3, "updates": self.updates},
            indent=2,
        )

    @classmethod
    def load(cls, path: str | Path, nominal: Calibration, band: tuple[float, float]) -> Calibration:
        """Read a calibration file; a missing file gives ``nominal``.  Values outside ``band`` (relative
        to nominal) are a :class:`ConfigError`."""
        p = Path(path)
        if not p.exists():
            return nominal
        try:
            raw = json.loads(p.read_text())
            cal = cls(float(raw["torque_per_pa"]), float(raw["kiss_kpa"]) * 1e3, int(raw.get("updates", 0)))
        except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
            raise ConfigError(
                f"calibration file {p}: not a tcc-hil calibration ({type(exc).__name__}: {exc})"
            ) from None
        lo, hi = band
        for name, v, v0 in (
            ("torque_per_pa", cal.torque_per_pa, nominal.torque_per_pa),
            ("kiss", cal.kiss_pa, nominal.kiss_pa),
        ):
            if not (math.isfinite(v) and lo * v0 <= v <= hi * v0):
                raise ConfigError(f"calibration file {p}: {name} = {v:g} is outside {lo:g}..{hi:g} x nominal")
        return cal

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")


class _Lp:
    __slots__ = ("w", "y")

    def __init__(self, w: float) -> None:
        self.w = w
        self.y = math.nan

    def step(self, x: float, dt: float) -> float:
        if self.y != self.y:
            self.y = x
        else:
            a = math.exp(-self.w * dt)
            self.y = a * self.y + (1.0 - a) * x
        return self.y


class ClutchAdaptation:
    """RLS on the pump shaft's torque balance (see the module docstring)."""

    def __init__(
        self,
        nominal: Calibration,
        capacity_map: CapacityMap,
        pump_inertia: float,
        *,
        filter_hz: float = 3.0,
        forgetting_time: float = 20.0,
        gain_sigma: float = 0.3,
        kiss_sigma: float = 0.2,
        noise_nm: float = 2.0,
        band: tuple[float, float] = (0.5, 1.6),
    ) -> None:
        if not (forgetting_time > 0 and filter_hz > 0 and noise_nm > 0 and 0 < band[0] < 1 < band[1]):
            raise ConfigError("clutch adaptation: forgetting time, filter, noise must be > 0 and band around 1")
        self.nominal = nominal
        self.map = capacity_map
        self.j_pump = pump_inertia
        self.wc = 2.0 * math.pi * filter_hz
        self.forgetting_time = forgetting_time
        self.noise_var = noise_nm**2
        self.band = band
        t1 = nominal.torque_per_pa * P_REF
        t2 = nominal.torque_per_pa * nominal.kiss_pa
        self._p0 = ((gain_sigma * t1) ** 2, (kiss_sigma * t2) ** 2)
        self._filters = [_Lp(self.wc) for _ in range(4)]  # engine torque, pump torque, omega_p, pressure
        self.calibration = nominal
        self.reset(nominal)

    def reset(self, calibration: Calibration | None = None) -> None:
        """Start from ``calibration`` (default: the current one) with the prior covariance."""
        cal = calibration or self.calibration
        self.calibration = cal
        self.theta = [cal.torque_per_pa * P_REF, cal.torque_per_pa * cal.kiss_pa]
        self.P = [[self._p0[0], 0.0], [0.0, self._p0[1]]]
        self.updates = cal.updates
        self.residual = 0.0
        for f in self._filters:
            f.y = math.nan

    def step(
        self, omega_p: float, omega_t: float, engine_torque: float, pressure: float, dt: float, learn: bool
    ) -> Calibration:
        """Filter the signals (always, so they are settled when learning starts) and, with ``learn``,
        update the fit.  ``pressure`` is the predicted applied pressure, Pa; speeds rad/s; N·m; s."""
        if not (math.isfinite(engine_torque) and math.isfinite(pressure) and dt > 0):
            for f in self._filters:
                f.y = math.nan
            return self.calibration
        f_te, f_tp, f_wp, f_p = self._filters
        wp_prev = f_wp.y
        te = f_te.step(engine_torque, dt)
        tp = f_tp.step(self.map.pump_torque(omega_p, omega_t), dt)
        wp = f_wp.step(omega_p, dt)
        p = f_p.step(pressure, dt)
        if not learn or wp_prev != wp_prev:
            return self.calibration
        torque = te - tp - self.j_pump * (wp - wp_prev) / dt  # (2.6) solved for the clutch torque
        th = self.theta
        phi = (p - self.calibration.kiss_pa) / P_REF
        if phi <= 0.0:
            return self.calibration
        err = torque - phi * th[0]
        self.residual = err
        P = self.P[0][0]
        k = P * phi / (self.noise_var + phi * P * phi)
        th[0] += k * err
        # random-walk parameter model: the variance grows by P0 dt / T_drift and is capped at the prior
        self.P[0][0] = min(P - k * phi * P + self._p0[0] * dt / self.forgetting_time, self._p0[0])
        self._clip()
        self.updates += 1
        gain = th[0] / P_REF
        self.calibration = Calibration(gain, self.calibration.kiss_pa, self.updates)
        return self.calibration

    def _clip(self) -> None:
        lo, hi = self.band
        nom = self.nominal
        th = self.theta
        th[0] = min(max(th[0], lo * nom.torque_per_pa * P_REF), hi * nom.torque_per_pa * P_REF)
        gain = th[0] / P_REF
        kiss = min(max(th[1] / gain, lo * nom.kiss_pa), hi * nom.kiss_pa)
        th[1] = kiss * gain

"""The services' metric set, computed from the truth frames over the slip-control phase.

Phase: from 1 s after the TCU first reports SLIP to the end of the record.  Definitions:

* ``lockup_events`` -- entries into the lock-up band, true ``|slip| < 5 RPM``; ``lockup_time_s`` -- time
  spent there.  A slip below the band is the converter overrunning (coast: the turbine drives the pump,
  the clutch open or slipping backwards), not a lock-up -- the emulator's clutch has no stiction, so the
  slip passes through zero rather than sticking there; it counts in the error metrics instead;
* ``coupled_time_s`` -- time with true slip > 100 RPM (the converter runs away from slip control);
* ``rms_error_rpm`` / ``max_abs_error_rpm`` -- of true slip minus the requested target;
* ``tracking_rms_rpm`` -- the same error through a 5 Hz first-order low-pass (started at engagement):
  tracking without the firing ripple that slip mode is meant to absorb in the converter;
* ``isolation_ratio`` -- RMS of turbine speed minus its 5 Hz low-pass over the same for pump speed: how
  much of the engine ripple reaches the driveline (1 = none absorbed, locked clutch);
* ``min_slip_rpm``, ``pressure_max_kpa`` (commanded, whole record);
* ``clutch_energy_kj`` (whole record) -- the heat the slipping clutch took, the integral of the true
  clutch torque times the true slip (NaN without truth torques): the price of the isolation a larger
  slip buys.

:class:`SlipMetrics` is a one-pass accumulator with constant memory, so ``tcc-trace inspect`` streams
10^6-frame logs through it; :func:`slip_metrics` feeds recorded arrays through the same code.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

LOCKUP_RPM = 5.0
"""Half-width of the lock-up band around zero true slip, RPM."""
COUPLED_RPM = 100.0
SETTLE_S = 1.0
LOWPASS_HZ = 5.0
SLIP_MODE = 2

PHASE_METRICS = (
    "lockup_events",
    "lockup_time_s",
    "coupled_time_s",
    "rms_error_rpm",
    "max_abs_error_rpm",
    "tracking_rms_rpm",
    "isolation_ratio",
    "min_slip_rpm",
)
"""The metrics computed over the slip-control phase (NaN when the TCU never reached SLIP)."""


def lowpass(x: np.ndarray, t: np.ndarray, hz: float = LOWPASS_HZ) -> np.ndarray:
    """First-order low-pass (exact for a held input) over samples at times ``t``."""
    if len(x) == 0:
        return x
    y = np.empty_like(x)
    f = _Lowpass(hz)
    for i in range(len(x)):
        y[i] = f.step(float(x[i]), float(t[i]))
    return y


class _Lowpass:
    __slots__ = ("t", "w", "y")

    def __init__(self, hz: float) -> None:
        self.w = 2.0 * math.pi * hz
        self.y = math.nan
        self.t = math.nan

    def step(self, x: float, t: float) -> float:
        if self.y != self.y:  # first sample
            self.y, self.t = x, t
            return x
        a = math.exp(-self.w * max(t - self.t, 0.0))
        self.y = a * self.y + (1.0 - a) * x
        self.t = t
        return self.y


class SlipMetrics:
    """One-pass accumulator of the metric set; ``add`` one sample (RPM, kPa, s) at a time."""

    def __init__(self) -> None:
        self.engaged_at = math.nan
        self.pressure_max = -math.inf
        self._err_lp = _Lowpass(LOWPASS_HZ)
        self._wp_lp = _Lowpass(LOWPASS_HZ)
        self._wt_lp = _Lowpass(LOWPASS_HZ)
        self._last_t = math.nan
        self._n = 0
        self._sq = 0.0
        self._sq_lp = 0.0
        self._max_abs = 0.0
        self._min_slip = math.inf
        self._entries = 0
        self._low_prev = False
        self._lock_time = 0.0
        self._coupled_time = 0.0
        self._rip_p = 0.0
        self._rip_t = 0.0
        self._energy = math.nan

    def add(
        self,
        t: float,
        pump: float,
        turbine: float,
        target: float,
        mode: float,
        pressure: float,
        clutch_torque: float = math.nan,
    ) -> None:
        dt = 0.0 if self._last_t != self._last_t else t - self._last_t
        self._last_t = t
        if clutch_torque == clutch_torque:  # J: |T_c (omega_p - omega_t)| dt
            heat = abs(clutch_torque * (pump - turbine)) * (math.pi / 30.0) * dt
            self._energy = heat if self._energy != self._energy else self._energy + heat
        if pressure == pressure:
            self.pressure_max = max(self.pressure_max, pressure)
        wp_lp = self._wp_lp.step(pump, t)
        wt_lp = self._wt_lp.step(turbine, t)
        if self.engaged_at != self.engaged_at:
            if mode != SLIP_MODE:
                return
            self.engaged_at = t
        slip = pump - turbine
        err = slip - target
        err_lp = self._err_lp.step(err, t)
        if t < self.engaged_at + SETTLE_S:
            return
        self._n += 1
        self._sq += err * err
        self._sq_lp += err_lp * err_lp
        self._max_abs = max(self._max_abs, abs(err))
        self._min_slip = min(self._min_slip, slip)
        low = abs(slip) < LOCKUP_RPM
        if low and (self._n == 1 or not self._low_prev):
            self._entries += 1
        self._low_prev = low
        if self._n > 1:
            if low:
                self._lock_time += dt
            if slip > COUPLED_RPM:
                self._coupled_time += dt
        self._rip_p += (pump - wp_lp) ** 2
        self._rip_t += (turbine - wt_lp) ** 2

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "engaged_at_s": self.engaged_at,
            "pressure_max_kpa": self.pressure_max if self.pressure_max > -math.inf else math.nan,
            "clutch_energy_kj": self._energy / 1e3,
        }
        n = self._n
        if n == 0:
            out.update(dict.fromkeys(PHASE_METRICS, math.nan))
            return out
        out.update(
            lockup_events=self._entries,
            lockup_time_s=self._lock_time,
            coupled_time_s=self._coupled_time,
            rms_error_rpm=math.sqrt(self._sq / n),
            max_abs_error_rpm=self._max_abs,
            tracking_rms_rpm=math.sqrt(self._sq_lp / n),
            isolation_ratio=math.sqrt(self._rip_t / self._rip_p) if self._rip_p > 0 else math.nan,
            min_slip_rpm=self._min_slip,
        )
        return out


def slip_metrics(data: dict[str, np.ndarray]) -> dict[str, Any]:
    """Metric set from recorder arrays (RPM, kPa, s)."""
    acc = SlipMetrics()
    keys = ("t", "pump_rpm", "turbine_rpm", "target_rpm", "mode", "pressure_cmd_kpa", "clutch_torque_nm")
    cols = [data[k].tolist() if k in data else [math.nan] * len(data["t"]) for k in keys]
    for row in zip(*cols, strict=True):
        acc.add(*row)
    return acc.result()


RECOVERY_BAND_RPM = 5.0
EVENT_WINDOW_S = 2.5
STEADY_AFTER_S = 2.0

EVENT_METRICS = (
    "peak_dev_rpm",
    "peak_dev_lp_rpm",
    "recovery_s",
    "lockup_events",
    "lockup_time_s",
    "iae_lp_rpm_s",
)
"""Per-event metrics: the largest |slip - target| raw and through the 5 Hz low-pass, the time from the
onset until the low-passed error is back within +-5 RPM for good (within the window), entries into
the lock-up band ``|slip| < 5 RPM`` and the time there, and the integral of the low-passed |error|, RPM s."""


def event_metrics(
    data: dict[str, np.ndarray], onsets: list[float], window: float = EVENT_WINDOW_S
) -> list[dict[str, float]]:
    """Per-event metrics (:data:`EVENT_METRICS`) for events starting at ``onsets`` (s).  Each window
    runs ``window`` s or to the next onset; the low-pass starts at engagement like the metric set's."""
    t = data["t"]
    err = data["pump_rpm"] - data["turbine_rpm"] - data["target_rpm"]
    slip = data["pump_rpm"] - data["turbine_rpm"]
    engaged = np.flatnonzero(data["mode"] == SLIP_MODE)
    start = int(engaged[0]) if len(engaged) else 0
    lp = np.full_like(err, np.nan)
    lp[start:] = lowpass(err[start:], t[start:])
    out = []
    order = sorted(onsets)
    for i, t0 in enumerate(order):
        t1 = min(t0 + window, order[i + 1] if i + 1 < len(order) else math.inf, float(t[-1]) if len(t) else t0)
        w = (t >= t0) & (t <= t1) & (np.arange(len(t)) >= start)
        if not w.any():
            out.append(dict.fromkeys(EVENT_METRICS, math.nan) | {"onset_s": t0})
            continue
        tw, ew, lw, sw = t[w], err[w], lp[w], slip[w]
        outside = np.flatnonzero(np.abs(lw) > RECOVERY_BAND_RPM)
        low = np.abs(sw) < LOCKUP_RPM
        entries = int(low[0]) + int(np.sum(low[1:] & ~low[:-1]))
        dt = np.diff(tw, prepend=tw[0])
        out.append(
            {
                "onset_s": t0,
                "peak_dev_rpm": float(np.max(np.abs(ew))),
                "peak_dev_lp_rpm": float(np.max(np.abs(lw))),
                "recovery_s": float(tw[outside[-1]] - t0) if len(outside) else 0.0,
                "lockup_events": entries,
                "lockup_time_s": float(np.sum(dt[low])),
                "iae_lp_rpm_s": float(np.sum(np.abs(lw) * dt)),
            }
        )
    return out


def steady_metrics(data: dict[str, np.ndarray], until: float = math.inf) -> dict[str, float]:
    """Steady hold: mean and RMS of the low-passed error from 2 s after entering SLIP to ``until``."""
    t = data["t"]
    engaged = np.flatnonzero(data["mode"] == SLIP_MODE)
    if not len(engaged):
        return {"steady_mean_rpm": math.nan, "steady_rms_lp_rpm": math.nan}
    start = int(engaged[0])
    err = data["pump_rpm"] - data["turbine_rpm"] - data["target_rpm"]
    lp = lowpass(err[start:], t[start:])
    ts = t[start:]
    w = (ts >= ts[0] + STEADY_AFTER_S) & (ts < until)
    if not w.any():
        return {"steady_mean_rpm": math.nan, "steady_rms_lp_rpm": math.nan}
    return {"steady_mean_rpm": float(np.mean(lp[w])), "steady_rms_lp_rpm": float(np.sqrt(np.mean(lp[w] ** 2)))}

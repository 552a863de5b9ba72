"""The services' metric set, computed from the truth frames over the slip-control phase.

Phase: from 1 s after the TCU first reports SLIP to the end of the record.  Definitions:

* ``lockup_events`` -- entries into true slip < 5 RPM; ``lockup_time_s`` -- time spent there;
* ``coupled_time_s`` -- time with true slip > 100 RPM (the converter runs away from slip control);
* ``rms_error_rpm`` / ``max_abs_error_rpm`` -- of true slip minus the requested target;
* ``tracking_rms_rpm`` -- the same error through a 5 Hz first-order low-pass: tracking without the
  firing ripple that slip mode is meant to absorb in the converter;
* ``isolation_ratio`` -- RMS of turbine speed minus its 5 Hz low-pass over the same for pump speed: how
  much of the engine ripple reaches the driveline (1 = none absorbed, locked clutch);
* ``min_slip_rpm``, ``pressure_max_kpa`` (commanded, whole run).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

LOCKUP_RPM = 5.0
COUPLED_RPM = 100.0
SETTLE_S = 1.0
LOWPASS_HZ = 5.0
SLIP_MODE = 2


def lowpass(x: np.ndarray, t: np.ndarray, hz: float = LOWPASS_HZ) -> np.ndarray:
    """First-order low-pass (exact for a held input) over samples at times ``t``."""
    if len(x) == 0:
        return x
    y = np.empty_like(x)
    w = 2.0 * math.pi * hz
    acc = x[0]
    y[0] = acc
    dts = np.diff(t, prepend=t[0])
    for i in range(1, len(x)):
        a = math.exp(-w * max(dts[i], 0.0))
        acc = a * acc + (1.0 - a) * x[i]
        y[i] = acc
    return y


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else math.nan


def slip_metrics(data: dict[str, np.ndarray]) -> dict[str, Any]:
    """Metric set from recorder arrays (RPM, s)."""
    t = data["t"]
    slip = data["pump_rpm"] - data["turbine_rpm"]
    target = data["target_rpm"]
    engaged = np.flatnonzero(data["mode"] == SLIP_MODE)
    out: dict[str, Any] = {"engaged_at_s": math.nan}
    nan_metrics = dict.fromkeys(
        (
            "lockup_events",
            "lockup_time_s",
            "coupled_time_s",
            "rms_error_rpm",
            "max_abs_error_rpm",
            "tracking_rms_rpm",
            "isolation_ratio",
            "min_slip_rpm",
        ),
        math.nan,
    )
    out["pressure_max_kpa"] = float(np.nanmax(data["pressure_cmd_kpa"])) if len(t) else math.nan
    if len(engaged) == 0 or len(t) < 2:
        out.update(nan_metrics)
        return out
    t_engage = float(t[engaged[0]])
    out["engaged_at_s"] = t_engage
    phase = t >= t_engage + SETTLE_S
    if not np.any(phase):
        out.update(nan_metrics)
        return out
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
    err = slip - target
    from_engage = t >= t_engage
    err_lp = np.full_like(err, np.nan)
    err_lp[from_engage] = lowpass(err[from_engage], t[from_engage])
    low = slip < LOCKUP_RPM
    ph_low = low[phase]
    entries = int(ph_low[0]) + int(np.sum(ph_low[1:] & ~ph_low[:-1]))
    wp, wt = data["pump_rpm"], data["turbine_rpm"]
    ripple_p = (wp - lowpass(wp, t))[phase]
    ripple_t = (wt - lowpass(wt, t))[phase]
    out.update(
        lockup_events=entries,
        lockup_time_s=float(np.sum(dt[phase][ph_low])),
        coupled_time_s=float(np.sum(dt[phase][slip[phase] > COUPLED_RPM])),
        rms_error_rpm=_rms(err[phase]),
        max_abs_error_rpm=float(np.max(np.abs(err[phase]))),
        tracking_rms_rpm=_rms(err_lp[phase]),
        isolation_ratio=_rms(ripple_t) / _rms(ripple_p) if _rms(ripple_p) > 0 else math.nan,
        min_slip_rpm=float(np.min(slip[phase])),
    )
    return out

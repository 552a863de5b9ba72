"""The thesis' own setup (Chapters 3-6), in process: the linear model (2.31) with B = I, C = I, the
disturbance (2.46) added to x' (2.47), every state measured without noise, the controllers' thesis
form, no actuator limit.

References follow Section 5.5: pump = 1600 + s/2, turbine = 1600 - s/2, stator = 1600 RPM for a slip
target s (1625/1575/1600 at 50 RPM).  Before slip control (4 s in the thesis scenario) the reference
slip is 300 RPM, "the TC in controlled mode and a rather large slip speed of 300 RPM" (Section 3.3).
The constant engine and load torques the thesis folds into E (2.27d, h) balance (T_p = T_t = 50 N·m).
The plant is discretised exactly (zero-order hold) at 1 ms; the metric set is the services' one.

``variant`` selects the controller designs (:mod:`tcu.controllers.thesis`: ``tuned`` -- the default, the
study's designs -- or ``printed``), ``reading`` the meaning of the disturbance level
(:mod:`plant_emulator.disturbance`, default ``accel``) and ``cancel=False`` the no-cancellation baseline.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from plant_emulator.disturbance import DEFAULT_READING, ThesisDisturbance
from plant_emulator.scenario import load_scenario
from tcc_shared.physics.linear_model import discretize, thesis_form
from tcc_shared.units import RAD_S_PER_RPM, RPM_PER_RAD_S
from tcc_tools.metrics import SlipMetrics
from tcu.controllers.thesis import BALANCE_TORQUE, ThesisConfig, disturbance_estimate, make_thesis_controller

MEAN_RPM = 1600.0
OPEN_SLIP_RPM = 300.0
LOAD_TORQUE = BALANCE_TORQUE


def run_thesis(
    controller: str,
    level_pct: float,
    seed: int,
    scenario: str = "thesis",
    duration: float | None = None,
    keep_trace: bool = False,
    *,
    variant: str = "tuned",
    reading: str = DEFAULT_READING,
    cancel: bool = True,
    config: ThesisConfig | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """One run of the thesis setup; returns the services' metric set and, with ``keep_trace``, the
    arrays ``t`` (s), ``pump_rpm``, ``turbine_rpm``, ``stator_rpm``, ``target_rpm`` (NaN before slip
    control), ``d`` and ``d_hat`` ((n, 3), RPM/s: the disturbance and the controller's estimate of it).

    Raises
    ------
    ConfigError
        Unknown controller, variant or reading, or a level outside 0..1000 %.
    """
    sc = load_scenario(scenario, duration)
    m = thesis_form()
    dt = 1e-3
    Ad, Bd = discretize(m.A, np.hstack((np.eye(3), m.e[:, None])), dt, "zoh")
    E = np.array([LOAD_TORQUE / m.inertias[0], -LOAD_TORQUE / m.inertias[1], 0.0])
    core = make_thesis_controller(controller, config=config, variant=variant, cancel=cancel)
    op = (np.array([MEAN_RPM + 25.0, MEAN_RPM - 25.0, MEAN_RPM]) * RAD_S_PER_RPM).tolist()
    dist = ThesisDisturbance(level_pct, (op[0], op[1], op[2]), seed, reading=reading)
    s0 = OPEN_SLIP_RPM * RAD_S_PER_RPM
    x = np.array([MEAN_RPM * RAD_S_PER_RPM + s0 / 2, MEAN_RPM * RAD_S_PER_RPM - s0 / 2, MEAN_RPM * RAD_S_PER_RPM])
    u = np.zeros(3)
    core.reset(x, u)
    n = round(sc.duration / dt)
    acc = SlipMetrics()
    trace = np.zeros((n, 5)) if keep_trace else None
    d_tr = np.zeros((n, 3)) if keep_trace else None
    dh_tr = np.zeros((n, 3)) if keep_trace else None
    d = np.zeros(3)
    t_ctrl = 0.0
    state_err: list[float] = []
    last_change = -math.inf
    prev_s = math.nan
    wall0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        on = sc.slip_control(t) > 0.5
        s_rpm = sc.slip_target(t) if on else OPEN_SLIP_RPM
        s = s_rpm * RAD_S_PER_RPM
        r = np.array([MEAN_RPM * RAD_S_PER_RPM + s / 2, MEAN_RPM * RAD_S_PER_RPM - s / 2, MEAN_RPM * RAD_S_PER_RPM])
        if s_rpm != prev_s:
            last_change, prev_s = t, s_rpm
        if on and t >= 5.0 and t - last_change >= 0.3:
            # per-state cancellation error in steady tracking (the thesis' "+-5 RPM on pump, turbine, stator")
            state_err.append(float(np.max(np.abs(x - r))) * RPM_PER_RAD_S)
        t0 = time.perf_counter()
        u = core.step(x, r, u, 0, dt)
        t_ctrl += time.perf_counter() - t0
        if not np.all(np.isfinite(u)):
            u = np.zeros(3)
        x = Ad @ x + Bd[:, :3] @ (u + E + d) + Bd[:, 3]
        if dh_tr is not None and d_tr is not None:
            dh_tr[k] = disturbance_estimate(core, dt, E)
            d_tr[k] = d
        d = np.asarray(dist.step(dt))
        wp, wt = x[0] * RPM_PER_RAD_S, x[1] * RPM_PER_RAD_S
        acc.add(t + dt, wp, wt, s_rpm, 2.0 if on else 0.0, math.nan)
        if trace is not None:
            trace[k] = (t + dt, wp, wt, x[2] * RPM_PER_RAD_S, s_rpm if on else math.nan)
    wall = time.perf_counter() - wall0
    metrics: dict[str, Any] = {
        "controller": controller,
        "level_pct": level_pct,
        "seed": seed,
        "scenario": scenario,
        "duration_s": n * dt,
        "mismatch_pct": 0.0,
        "torque_signal_error_pct": 0.0,
        "variant": variant,
        "reading": reading,
        "cancel": cancel,
    }
    metrics.update(acc.result())
    metrics["state_error_p99_rpm"] = float(np.percentile(state_err, 99)) if state_err else math.nan
    metrics["tick_us_median"] = t_ctrl / n * 1e6
    metrics["realtime_factor"] = n * dt / wall
    data = None
    if trace is not None and d_tr is not None and dh_tr is not None:
        data = {
            "t": trace[:, 0],
            "pump_rpm": trace[:, 1],
            "turbine_rpm": trace[:, 2],
            "stator_rpm": trace[:, 3],
            "target_rpm": trace[:, 4],
            "d": d_tr * RPM_PER_RAD_S,
            "d_hat": dh_tr * RPM_PER_RAD_S,
        }
    return metrics, data

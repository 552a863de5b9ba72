"""Model validation against the thesis' Section 2.4 claims: the nonlinear plant and the linear model
under the same closed loop (``python -m tcc_tools.validation --out DIR``).

* Fig. 2.2 -- nonlinear flow ``Q(t)`` against the linearization constant 0.032 m^3/s.
* Fig. 2.3 -- nonlinear plant and linear model speeds under the same closed loop.  The linear model is
  only meant for slip mode, so it starts from the nonlinear state once slip control has settled, and
  both then run the same PI slip loop (no CAN: this validates the models, not the services) over slip
  targets 100 -> 50 -> 25 RPM.  Nonlinear speeds are compared through a 5 Hz low-pass (the linear model
  has no firing pulses).
* Fig. 2.4 -- the thesis disturbance (2.46), plant code only (:mod:`plant_emulator.validation`).

The loop is the TCU's PI controller, hence here and not in :mod:`plant_emulator`.  What the figures show
and why: README, "Model validation".
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant_emulator.driver import SpeedHoldingDriver
from plant_emulator.plant import Plant, PlantConfig
from plant_emulator.validation import save_figure, write_disturbance_figure
from tcc_shared.physics.linear_model import physical_form
from tcc_shared.physics.params import NominalModel
from tcc_shared.units import RAD_S_PER_RPM, RPM_PER_RAD_S
from tcc_tools.metrics import lowpass
from tcu.controllers.slip import make_slip_controller


@dataclass
class Comparison:
    t: np.ndarray
    flow: np.ndarray
    nonlinear: np.ndarray  # (n, 3) speeds RPM, raw
    nonlinear_lp: np.ndarray  # (n, 3) 5 Hz low-pass
    linear: np.ndarray  # (n, 3) RPM, NaN before the linear model starts
    target: np.ndarray
    linear_start: float


def _target(t: float) -> float:
    return 100.0 if t < 6.0 else 50.0 if t < 8.0 else 25.0


def closed_loop_comparison(
    duration: float = 10.0, engage: float = 2.0, linear_start: float = 4.0, seed: int = 0
) -> Comparison:
    """Run the nonlinear plant and the linear physical-form model under the same PI slip loop (the TCU's
    ``pi`` controller, no CAN): clutch applied at ``engage`` s, the linear model started from the
    nonlinear state at ``linear_start`` s, slip targets 100 -> 50 -> 25 RPM."""
    nominal = NominalModel()
    plant = Plant(PlantConfig(model=nominal, seed=seed))
    lin = physical_form(nominal)
    ctrl_nl = make_slip_controller("pi", nominal)
    ctrl_lin = make_slip_controller("pi", nominal)
    dl = nominal.driveline
    dt = 1e-3
    n = round(duration / dt)
    t_arr = np.arange(n) * dt
    flow = np.zeros(n)
    nl = np.zeros((n, 3))
    li = np.full((n, 3), np.nan)
    target = np.zeros(n)
    x_lin = np.zeros(3)
    pressure_nl = 0.0
    engaged = False
    lin_on = False
    lin_driver = SpeedHoldingDriver(lin.inertias[1], plant.config.driver_time_constant)
    for k in range(n):
        t = k * dt
        tr = plant.truth
        s_ref = _target(t) * RAD_S_PER_RPM
        if t >= engage:
            if not engaged:
                ctrl_nl.reset(tr.measured_pump, tr.measured_turbine, 0.0, tr.engine_mean_torque)
                engaged = True
            pressure_nl = ctrl_nl.step(tr.measured_pump, tr.measured_turbine, s_ref, tr.engine_mean_torque, dt).pressure
        plant.step(dt, pressure_nl)
        tr = plant.truth
        nl[k] = (tr.omega_p * RPM_PER_RAD_S, tr.omega_t * RPM_PER_RAD_S, tr.omega_s * RPM_PER_RAD_S)
        flow[k] = tr.flow
        target[k] = _target(t)
        if t >= linear_start:
            if not lin_on:
                # the linear model's stator sits at its own equilibrium (about 1600 RPM below the turbine
                # with Q0 = 0.032) -- copying the nonlinear stator speed would start it far off balance
                s_row = lin.A[2]
                ws0 = -(s_row[0] * tr.omega_p + s_row[1] * tr.omega_t + lin.e[2]) / s_row[2]
                x_lin = np.array([tr.omega_p, tr.omega_t, ws0])
                ctrl_lin.reset(x_lin[0], x_lin[1], pressure_nl, tr.engine_mean_torque)
                lin_driver.reset(plant.speed_target, tr.engine_mean_torque)
                lin_on = True
            # the same driver model as the plant's, acting on the linear model's turbine speed
            engine = lin_driver.step(x_lin[1], dt)
            rec = ctrl_lin.step(x_lin[0], x_lin[1], s_ref, engine, dt)
            torque = ctrl_lin.stage.capacity(rec.pressure)
            load = dl.road_load_torque(x_lin[1], plant.grade)
            w = np.array([engine, load])
            x_lin = x_lin + dt * (lin.A @ x_lin + lin.B[:, 0] * torque + lin.e + lin.G_w @ w)
            li[k] = x_lin * RPM_PER_RAD_S
    nl_lp = np.column_stack([lowpass(nl[:, i], t_arr) for i in range(3)])
    return Comparison(t_arr, flow, nl, nl_lp, li, target, linear_start)


def slip_region_deviation(c: Comparison, settle: float = 0.5, steady_only: bool = True) -> dict[str, float]:
    """Max and mean |linear - nonlinear (5 Hz LP)| per speed in RPM, from 1 s after the linear model
    starts (its own PI transient); with ``steady_only`` the ``settle`` s after each slip-target step are
    left out (transients reported apart).  Keys ``pump``, ``turbine``, ``slip`` (max) and ``*_mean``."""
    m = c.t >= c.linear_start + 1.0
    if steady_only:
        steps = c.t[1:][np.diff(c.target) != 0]
        for ts in steps:
            m &= ~((c.t >= ts) & (c.t < ts + settle))
    names = ("pump", "turbine", "slip")
    nl = np.column_stack((c.nonlinear_lp[:, 0], c.nonlinear_lp[:, 1], c.nonlinear_lp[:, 0] - c.nonlinear_lp[:, 1]))
    li = np.column_stack((c.linear[:, 0], c.linear[:, 1], c.linear[:, 0] - c.linear[:, 1]))
    out = {n: float(np.max(np.abs(li[m, i] - nl[m, i]))) for i, n in enumerate(names)}
    out.update({f"{n}_mean": float(np.mean(np.abs(li[m, i] - nl[m, i]))) for i, n in enumerate(names)})
    return out


def write_figures(out: Path, seed: int = 0, c: Comparison | None = None) -> list[Path]:
    """Write fig_2_2_flow.png, fig_2_3_models.png and fig_2_4_disturbance.png into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    c = closed_loop_comparison(seed=seed) if c is None else c
    paths = []

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(c.t, c.flow, label="nonlinear model Q(t)")
    ax.axhline(0.032, color="k", ls="--", label="linearization constant 0.032 m³/s")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("torus flow Q [m³/s]")
    ax.set_title("Fig. 2.2 equivalent: nonlinear flow vs constant (clutch applied at 2 s)")
    ax.grid(alpha=0.3)
    ax.legend()
    paths.append(save_figure(fig, out / "fig_2_2_flow.png"))

    fig, axs = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for i, (name, color) in enumerate((("pump", "C0"), ("turbine", "C1"), ("stator", "C2"))):
        axs[0].plot(c.t, c.nonlinear_lp[:, i], color=color, label=f"{name}, nonlinear (5 Hz LP)")
        axs[0].plot(c.t, c.linear[:, i], color=color, ls="--", label=f"{name}, linear")
    axs[0].set_ylabel("speed [RPM]")
    axs[0].legend(ncol=2, fontsize=8)
    axs[0].grid(alpha=0.3)
    axs[0].set_title("Fig. 2.3 equivalent: nonlinear plant vs linear model, same PI slip loop")
    axs[1].plot(c.t, c.nonlinear[:, 0] - c.nonlinear[:, 1], color="C0", alpha=0.4, lw=0.7, label="slip, nonlinear")
    axs[1].plot(c.t, c.nonlinear_lp[:, 0] - c.nonlinear_lp[:, 1], color="C0", label="slip, nonlinear (5 Hz LP)")
    axs[1].plot(c.t, c.linear[:, 0] - c.linear[:, 1], color="C3", ls="--", label="slip, linear")
    axs[1].plot(c.t, c.target, color="k", lw=0.8, label="slip target")
    axs[1].set_ylim(-20, 320)
    axs[1].set_xlabel("time [s]")
    axs[1].set_ylabel("slip [RPM]")
    axs[1].legend(fontsize=8)
    axs[1].grid(alpha=0.3)
    paths.append(save_figure(fig, out / "fig_2_3_models.png"))
    paths.append(write_disturbance_figure(out, seed))
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tcc_tools.validation",
        description="Write PNGs equivalent to the thesis' Figures 2.2, 2.3 and 2.4 and print the deviations.",
    )
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(sys.argv[1:] if argv is None else list(argv))
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"validation: error: --out {out} is not a folder", file=sys.stderr)
        return 2
    c = closed_loop_comparison(seed=args.seed)
    for path in write_figures(out, args.seed, c):
        print(path)
    dev = slip_region_deviation(c)
    dev_all = slip_region_deviation(c, steady_only=False)
    flow = c.flow[c.t >= c.linear_start]
    print(
        f"slip region, linear vs nonlinear (5 Hz LP), max deviation in steady slip control: pump "
        f"{dev['pump']:.1f} RPM, turbine {dev['turbine']:.1f} RPM, slip {dev['slip']:.1f} RPM (mean "
        f"{dev['slip_mean']:.1f}); including the "
        f"0.5 s after each target step: slip {dev_all['slip']:.1f} RPM; nonlinear flow {flow.min():.4f}-"
        f"{flow.max():.4f} m^3/s vs 0.032"
    )
    return 0 if math.isfinite(dev["slip"]) else 1


if __name__ == "__main__":
    sys.exit(main())

"""Report figures of one run (thesis Figs 5.13 / 6.x style): speeds, slip against target, pressure,
estimated against true disturbance, TCU state -- with units and readable labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np

STATE_NAMES = ("OPEN", "ENGAGING", "SLIP", "LOCKED", "FAIL_SAFE")


def plot_run(data: dict[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = data["t"]
    fig, axs = plt.subplots(
        5, 1, figsize=(10, 11), sharex=True, gridspec_kw={"height_ratios": [2.2, 2.2, 1.3, 1.3, 0.8]}
    )
    ax = axs[0]
    ax.plot(t, data["pump_rpm"], lw=0.8, label="pump (engine)")
    ax.plot(t, data["turbine_rpm"], lw=0.8, label="turbine")
    if np.any(np.isfinite(data["stator_rpm"])):
        ax.plot(t, data["stator_rpm"], lw=0.8, label="stator")
    ax.set_ylabel("speed [RPM]")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax.set_title(title or "closed-loop run")

    ax = axs[1]
    slip = data["pump_rpm"] - data["turbine_rpm"]
    ax.plot(t, slip, lw=0.6, color="C0", label="slip (pump − turbine)")
    ax.plot(t, np.where(data["enabled"] > 0.5, data["target_rpm"], np.nan), color="k", lw=1.2, label="slip target")
    ax.axhline(5, color="C3", ls=":", lw=0.8, label="lock-up (< 5 RPM)")
    ax.axhline(100, color="C1", ls=":", lw=0.8, label="coupled (> 100 RPM)")
    finite = slip[np.isfinite(slip)]
    top = max(120.0, float(np.percentile(finite, 99.5)) * 1.1) if len(finite) else 120.0
    ax.set_ylim(-10, min(top, 400))
    ax.set_ylabel("slip [RPM]")
    ax.legend(loc="upper right", fontsize=8, ncol=2)

    ax = axs[2]
    ax.plot(t, data["pressure_cmd_kpa"], lw=0.8, label="commanded")
    if np.any(np.isfinite(data["clutch_pressure_kpa"])):
        ax.plot(t, data["clutch_pressure_kpa"], lw=0.8, label="at the clutch")
    ax.set_ylabel("pressure [kPa]")
    ax.legend(loc="upper right", fontsize=8)

    ax = axs[3]
    if np.any(np.isfinite(data["disturbance_nm"])):
        from tcc_tools.metrics import lowpass

        ax.plot(t, data["disturbance_nm"], lw=0.5, color="0.75", label="true (instantaneous, firing pulses)")
        ax.plot(t, lowpass(np.nan_to_num(data["disturbance_nm"]), t), lw=1.0, color="k", label="true, 5 Hz low-pass")
    ax.plot(
        t, np.where(data["mode"] == 2, data["est_disturbance_nm"], np.nan), lw=1.0, color="C3", label="TCU estimate"
    )
    ax.set_ylabel("slip disturbance\n[N·m clutch eq.]")
    ax.legend(loc="upper right", fontsize=8)

    ax = axs[4]
    ax.step(t, data["mode"], where="post", color="C2")
    ax.set_yticks(range(len(STATE_NAMES)), STATE_NAMES, fontsize=7)
    ax.set_ylabel("TCU state")
    ax.set_xlabel("time [s]")
    for a in axs:
        a.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

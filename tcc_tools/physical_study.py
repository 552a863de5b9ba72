"""``tcc-study sweep``: every controller against each physical disturbance, on plants it was not designed on.

Cells: controllers x disturbances (:data:`STUDY_SET`) x conditions (:data:`CONDITIONS`: the nominal
plant, a 30 %-mismatched one, the clutch's torque per Pa 30 % low or high, the K-factor plant) x seeds.
Each run is the ``hold`` scenario (slip control to 40 RPM from 1 s, the event at 4 s) through the same
code path as ``tcc-study run``.  Outputs in ``--out``: ``results.csv`` (one row per run), ``table.md``
(mean ± std over seeds, per-event metrics of :mod:`tcc_tools.metrics`), and per disturbance a figure of
seed 0 on the nominal plant: slip raw and 5 Hz low-passed, pressure, and the disturbance against the
TCU's estimate.  Every run is a pure function of its task, so the processes give the same rows.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tcc_shared.errors import ConfigError
from tcc_tools.metrics import EVENT_METRICS

STUDY_SET: dict[str, tuple[str, ...]] = {
    "none": (),
    "tipin": ("tipin",),
    "tipout": ("tipout",),
    "accessory": ("accessory",),
    "misfire": ("misfire",),
    "grade": ("grade",),
    "pothole": ("pothole",),
    "friction": ("friction:scale=0.7,slope=-0.1",),
    "kiss_point": ("kiss_point",),
    "tipin+late": ("tipin", "torque_late:start=3"),
    "tipin+missing": ("tipin", "torque_missing:start=3"),
}
"""The project's disturbance set: name -> ``--disturbance`` strings (defaults: ``tcc-study disturbances``)."""

CONDITIONS: dict[str, dict[str, Any]] = {
    "nominal": {"plant": "nominal", "mismatch_pct": 0.0, "extra": ()},
    "mismatch30": {"plant": "nominal", "mismatch_pct": 30.0, "extra": ()},
    "clutch-30": {"plant": "nominal", "mismatch_pct": 0.0, "extra": ("friction:start=0,end=0.001,scale=0.7",)},
    "clutch+30": {"plant": "nominal", "mismatch_pct": 0.0, "extra": ("friction:start=0,end=0.001,scale=1.3",)},
    "kfactor": {"plant": "kfactor", "mismatch_pct": 0.0, "extra": ()},
}
"""Plants the TCU was not designed on (the clutch ones change mu from t = 0: torque per Pa +-30 %)."""

FIELDS = (
    "condition",
    "disturbance",
    "controller",
    "seed",
    "lockup_events",
    "lockup_time_s",
    "tracking_rms_rpm",
    "steady_mean_rpm",
    "steady_rms_lp_rpm",
    *(f"event_{k}" for k in EVENT_METRICS),
    "failsafe_entries",
    "learned_gain_pct",
    "plant_diverged_at_s",
)


@dataclass(frozen=True)
class StudySpec:
    controllers: tuple[str, ...] = ("idobc", "ddobc", "dopc", "pi")
    disturbances: tuple[str, ...] = tuple(STUDY_SET)
    conditions: tuple[str, ...] = tuple(CONDITIONS)
    seeds: int = 5
    duration: float = 7.0

    def __post_init__(self) -> None:
        bad = [d for d in self.disturbances if d not in STUDY_SET]
        if bad:
            raise ConfigError(f"--disturbances: unknown {bad}; choose from {', '.join(STUDY_SET)}")
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad:
            raise ConfigError(f"--conditions: unknown {bad}; choose from {', '.join(CONDITIONS)}")
        if self.seeds < 1:
            raise ConfigError("--seeds must be >= 1")

    def tasks(self) -> list[dict[str, Any]]:
        return [
            {"condition": cond, "disturbance": dist, "controller": c, "seed": seed, "duration": self.duration}
            for cond in self.conditions
            for dist in self.disturbances
            for c in self.controllers
            for seed in range(self.seeds)
        ]


TRACE_KEYS = (
    "t",
    "pump_rpm",
    "turbine_rpm",
    "target_rpm",
    "pressure_cmd_kpa",
    "disturbance_nm",
    "est_disturbance_nm",
    "engine_torque_nm",
)


def _engine_share() -> float:
    """Clutch-torque equivalent of 1 N·m of engine torque on the nominal slip dynamics, (1/J_p)/(1/J_p + 1/J_t):
    the part of the plant's slip disturbance the TCU is told through ENGINE_TORQUE."""
    from tcc_shared.physics.linear_model import physical_form

    j = physical_form().inertias
    return float((1.0 / j[0]) / (1.0 / j[0] + 1.0 / j[1]))


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One run: the metric row, plus the trace for seed 0 on the nominal plant."""
    from tcc_tools.runner import RunSpec, run_closed_loop

    cond = CONDITIONS[task["condition"]]
    res = run_closed_loop(
        RunSpec(
            controller=task["controller"],
            seed=task["seed"],
            scenario="hold",
            duration=task["duration"],
            mismatch_pct=cond["mismatch_pct"],
            plant=cond["plant"],
            disturbances=(*cond["extra"], *STUDY_SET[task["disturbance"]]),
        ),
        keep_nodes=True,
    )
    m = res.metrics
    row = {k: m.get(k, math.nan) for k in FIELDS}
    row.update(task)
    row.pop("duration", None)
    if res.tcu is not None:
        nominal = res.tcu.controller.stage.nominal_gain
        row["learned_gain_pct"] = 100.0 * (res.tcu.calibration.torque_per_pa / nominal - 1.0)
    trace = None
    if task["seed"] == 0 and task["condition"] == "nominal":
        trace = {k: np.asarray(res.data[k]) for k in TRACE_KEYS}
    return {"row": row, "trace": trace}


def _stats(rows: list[dict[str, Any]], key: str) -> tuple[float, float]:
    v = np.array([float(r[key]) for r in rows], dtype=float)
    v = v[np.isfinite(v)]
    return (float(v.mean()), float(v.std())) if len(v) else (math.nan, math.nan)


def _pm(rows: list[dict[str, Any]], key: str, nd: int = 1) -> str:
    m, s = _stats(rows, key)
    return "n/a" if math.isnan(m) else f"{m:.{nd}f} ± {s:.{nd}f}"


def write_table(rows: list[dict[str, Any]], path: Path, command: str) -> None:
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["condition"], r["disturbance"], r["controller"]), []).append(r)
    lines = [
        "# Physical-disturbance study (mean ± std over seeds)",
        "",
        f"Regenerate: `{command}`",
        "",
        "Scenario `hold` (40 RPM from 1 s, event at 4 s). Per-event metrics over 2.5 s from the onset; LP = the 5 Hz "
        "low-passed slip error; recovery = until the LP error stays within ±5 RPM; steady = 2 s after SLIP entry to "
        "the event; lock-ups = entries into |true slip| < 5 RPM over the run. Conditions: see "
        "`tcc_tools/physical_study.py` `CONDITIONS`.",
        "",
        "| condition | disturbance | controller | seeds | lock-ups | peak LP RPM | peak raw RPM | recovery s "
        "| IAE LP RPM·s | steady mean RPM | steady LP RMS RPM | tracking RMS RPM | learned gain % | fail-safe |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (cond, dist, c), g in groups.items():
        lines.append(
            f"| {cond} | {dist} | {c} | {len(g)} | {_pm(g, 'lockup_events')} | {_pm(g, 'event_peak_dev_lp_rpm')} "
            f"| {_pm(g, 'event_peak_dev_rpm')} | {_pm(g, 'event_recovery_s', 2)} | {_pm(g, 'event_iae_lp_rpm_s', 2)} "
            f"| {_pm(g, 'steady_mean_rpm', 2)} | {_pm(g, 'steady_rms_lp_rpm', 2)} | {_pm(g, 'tracking_rms_rpm', 2)} "
            f"| {_pm(g, 'learned_gain_pct')} | {_pm(g, 'failsafe_entries')} |"
        )
    path.write_text("\n".join(lines) + "\n")


def write_figures(results: list[dict[str, Any]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tcc_tools.metrics import lowpass

    paths = []
    by_dist: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        if r["trace"] is not None:
            by_dist.setdefault(r["row"]["disturbance"], []).append(r)
    for dist, rs in by_dist.items():
        fig, axs = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        for k, r in enumerate(sorted(rs, key=lambda r: r["row"]["controller"])):
            tr, c = r["trace"], r["row"]["controller"]
            t = tr["t"]
            err = tr["pump_rpm"] - tr["turbine_rpm"] - tr["target_rpm"]
            slip = tr["pump_rpm"] - tr["turbine_rpm"]
            axs[0].plot(t, slip, lw=0.3, color=f"C{k}", alpha=0.5)
            axs[0].plot(t, lowpass(err, t) + tr["target_rpm"], lw=1.2, color=f"C{k}", label=f"{c} (5 Hz LP)")
            axs[1].plot(t, tr["pressure_cmd_kpa"], lw=0.8, color=f"C{k}", label=c)
            axs[2].plot(t, tr["est_disturbance_nm"], lw=0.8, color=f"C{k}", label=f"{c} estimate")
            if k == 0:
                axs[0].plot(t, tr["target_rpm"], color="k", lw=0.8, label="target")
                # the estimates are what ENGINE_TORQUE does not explain: compare them with the truth less that
                told = _engine_share() * tr["engine_torque_nm"]
                axs[2].plot(
                    t,
                    lowpass(tr["disturbance_nm"] - told, t),
                    color="k",
                    lw=1.0,
                    label="true less the engine torque (5 Hz LP)",
                )
        axs[0].axhline(5, color="C3", ls=":", lw=0.8)
        axs[0].set_ylabel("slip [RPM] (thin: raw)")
        lo = min(-10.0, float(np.nanmin(axs[0].get_ylim())))
        axs[0].set_ylim(lo, None)
        axs[1].set_ylabel("pressure command [kPa]")
        axs[2].set_ylabel("slip disturbance [N·m clutch eq.]\n(PI: its integrator)")
        axs[2].set_xlabel("time [s]")
        for ax in axs:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
            ax.set_xlim(1.0, None)
        events = STUDY_SET[dist] or ("no event",)
        fig.suptitle(f"{dist}: {', '.join(events)} — nominal plant, scenario hold, seed 0", fontsize=10)
        fig.tight_layout()
        p = out / f"event_{dist.replace('+', '_')}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths


def write_study_figures(spec: StudySpec, out_dir: str | Path, workers: int = 0) -> list[Path]:
    """Only the figures (seed 0, nominal plant) of ``spec``: the runs they need, no table."""
    tasks = [t for t in spec.tasks() if t["seed"] == 0 and t["condition"] == "nominal"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    from tcc_tools.sweep import map_tasks

    return write_figures(map_tasks(run_task, tasks, workers, progress=False), out)


def run_study(
    spec: StudySpec, out_dir: str | Path, workers: int = 0, progress: bool = True, command: str | None = None
) -> list[dict[str, Any]]:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is not a folder")
    if workers < 0:
        raise ConfigError("--workers must be >= 0 (0: one per core)")
    out.mkdir(parents=True, exist_ok=True)
    from tcc_tools.sweep import map_tasks

    results = map_tasks(run_task, spec.tasks(), workers, progress=progress)
    order = {k: i for i, k in enumerate(CONDITIONS)}
    dorder = {k: i for i, k in enumerate(STUDY_SET)}
    results.sort(
        key=lambda r: (
            order[r["row"]["condition"]],
            dorder[r["row"]["disturbance"]],
            r["row"]["controller"],
            r["row"]["seed"],
        )
    )
    rows = [r["row"] for r in results]
    with (out / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(FIELDS))
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in FIELDS})
    write_table(rows, out / "table.md", command or "tcc-study sweep --out DIR")
    write_figures(results, out)
    return rows

"""``tcc-study levels``: controllers x levels of the thesis' abstract disturbance x seeds x plants (x mismatch x
torque-signal error).  The thesis' own study with its readings and variants is ``tcc-study thesis``
(:mod:`tcc_tools.thesis_study`); the physical-disturbance study is ``tcc-study sweep``.

Plants: ``thesis`` -- the thesis' own setup in process (:mod:`tcc_tools.thesis_plant`); ``nonlinear`` --
the emulator and the TCU over the in-process ``tcc-lockstep`` bus (:func:`tcc_tools.runner.run_closed_loop`,
the same code path as ``tcc-study run``).  Every run is a pure function of its task (seeded), so local
processes and a Dask cluster (``--scheduler``) give the same results.

Outputs in ``--out``: ``results.csv`` (one row per run), ``table.md`` (mean ± std over seeds),
``slip_level_<L>.png`` (slip traces per level, in the style of the thesis' Figs 6.1-6.15) and
``summary.png``.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tcc_shared.errors import ConfigError
from tcc_tools.metrics import PHASE_METRICS

CSV_FIELDS = (
    "plant",
    "controller",
    "level_pct",
    "seed",
    "mismatch_pct",
    "torque_signal_error_pct",
    "duration_s",
    "engaged_at_s",
    *PHASE_METRICS,
    "pressure_max_kpa",
    "state_error_p99_rpm",
    "tick_us_median",
    "realtime_factor",
)


@dataclass(frozen=True)
class SweepSpec:
    controllers: tuple[str, ...] = ("dopc", "ddobc", "idobc", "pi")
    levels: tuple[float, ...] = (0.0, 10.0, 25.0, 50.0, 100.0)
    seeds: int = 3
    plants: tuple[str, ...] = ("thesis", "nonlinear")
    mismatch_pct: float = 0.0
    torque_signal_errors: tuple[float, ...] = (0.0,)
    duration: float | None = None
    scenario: str = "thesis"

    def tasks(self) -> list[dict[str, Any]]:
        out = []
        for plant in self.plants:
            tses = self.torque_signal_errors if plant == "nonlinear" else (0.0,)
            for c in self.controllers:
                for level in self.levels:
                    for tse in tses:
                        for seed in range(self.seeds):
                            out.append(
                                {
                                    "plant": plant,
                                    "controller": c,
                                    "level_pct": level,
                                    "seed": seed,
                                    "mismatch_pct": self.mismatch_pct if plant == "nonlinear" else 0.0,
                                    "torque_signal_error_pct": tse,
                                    "duration": self.duration,
                                    "scenario": self.scenario,
                                }
                            )
        return out


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One run; returns the metric row plus (for seed 0) a decimated slip trace for the figures."""
    keep = task["seed"] == 0
    if task["plant"] == "thesis":
        from tcc_tools.thesis_plant import run_thesis

        metrics, data = run_thesis(
            task["controller"], task["level_pct"], task["seed"], task["scenario"], task["duration"], keep_trace=keep
        )
    else:
        from tcc_tools.runner import RunSpec, run_closed_loop

        res = run_closed_loop(
            RunSpec(
                controller=task["controller"],
                level_pct=task["level_pct"],
                seed=task["seed"],
                scenario=task["scenario"],
                duration=task["duration"],
                mismatch_pct=task["mismatch_pct"],
                torque_signal_error_pct=task["torque_signal_error_pct"],
            )
        )
        metrics = res.metrics
        data = res.data if keep else None
    row = {k: metrics.get(k, math.nan) for k in CSV_FIELDS if k != "plant"}
    row["plant"] = task["plant"]
    row["mismatch_pct"] = task["mismatch_pct"]
    row["torque_signal_error_pct"] = task["torque_signal_error_pct"]
    trace = None
    if data is not None:
        step = 5
        trace = {k: np.asarray(data[k])[::step] for k in ("t", "pump_rpm", "turbine_rpm", "target_rpm")}
    return {"row": row, "trace": trace, "task": task}


def map_tasks(
    fn: Callable[[dict[str, Any]], dict[str, Any]],
    tasks: list[dict[str, Any]],
    workers: int = 0,
    scheduler: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """``fn`` over ``tasks`` (each a pure function of its task) in this process (``workers=1``), local
    processes (0: one per core) or on a Dask distributed ``scheduler``, with a progress bar; results in
    completion order."""
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), unit="run", disable=not progress, desc="sweep")
    results: list[dict[str, Any]] = []
    if scheduler:
        try:
            from dask.distributed import Client
            from dask.distributed import as_completed as dask_completed
        except ImportError as exc:
            raise ConfigError("--scheduler needs dask[distributed]: pip install 'tcc-hil[dist]'") from exc
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
        try:
            futures = client.map(fn, tasks, pure=True)
            for fut in dask_completed(futures):
                results.append(fut.result())
                bar.update()
        finally:
            client.close()
    elif workers == 1:
        for t in tasks:
            results.append(fn(t))
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
            for fut in as_completed([pool.submit(fn, t) for t in tasks]):
                results.append(fut.result())
                bar.update()
    bar.close()
    return results


def _execute(tasks: list[dict[str, Any]], workers: int, scheduler: str | None, progress: bool) -> list[dict[str, Any]]:
    results = map_tasks(run_task, tasks, workers, scheduler, progress)

    def key(r: dict[str, Any]) -> tuple[Any, ...]:
        return (
            r["task"]["plant"],
            r["task"]["controller"],
            r["task"]["level_pct"],
            r["task"]["torque_signal_error_pct"],
            r["task"]["seed"],
        )

    return sorted(results, key=key)


def _stats(rows: list[dict[str, Any]], key: str) -> tuple[float, float]:
    v = np.array([float(r[key]) for r in rows], dtype=float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std())


def _pm(mean: float, std: float, nd: int = 2) -> str:
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.{nd}f} ± {std:.{nd}f}"


def write_table(rows: list[dict[str, Any]], path: Path, command: str) -> None:
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["plant"], r["controller"], r["level_pct"], r["torque_signal_error_pct"]), []).append(r)
    lines = [
        "# Comparative study: per controller and level (mean ± std over seeds)",
        "",
        f"Regenerate: `{command}`",
        "",
        "| plant | controller | level % | torque err % | seeds | lock-ups | coupled s | RMS error RPM "
        "| tracking RMS RPM | max abs error RPM | min slip RPM |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (plant, c, level, tse), g in groups.items():
        lines.append(
            f"| {plant} | {c} | {level:g} | {tse:g} | {len(g)} | {_pm(*_stats(g, 'lockup_events'), 1)} "
            f"| {_pm(*_stats(g, 'coupled_time_s'), 2)} | {_pm(*_stats(g, 'rms_error_rpm'))} "
            f"| {_pm(*_stats(g, 'tracking_rms_rpm'))} | {_pm(*_stats(g, 'max_abs_error_rpm'), 1)} "
            f"| {_pm(*_stats(g, 'min_slip_rpm'), 1)} |"
        )
    path.write_text("\n".join(lines) + "\n")


def _group(rows: Iterable[dict[str, Any]], plant: str, c: str, level: float) -> list[dict[str, Any]]:
    return [
        r
        for r in rows
        if r["plant"] == plant
        and r["controller"] == c
        and r["level_pct"] == level
        and r["torque_signal_error_pct"] == 0.0
    ]


def write_figures(results: list[dict[str, Any]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    rows = [r["row"] for r in results]
    plants = sorted({r["plant"] for r in rows})
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    levels = sorted({r["level_pct"] for r in rows})
    for level in levels:
        fig, axs = plt.subplots(
            len(controllers),
            len(plants),
            figsize=(5.5 * len(plants), 2.4 * len(controllers)),
            sharex=True,
            squeeze=False,
        )
        for j, plant in enumerate(plants):
            for i, c in enumerate(controllers):
                ax = axs[i][j]
                tr = next(
                    (
                        r["trace"]
                        for r in results
                        if r["trace"] is not None
                        and r["task"]["plant"] == plant
                        and r["task"]["controller"] == c
                        and r["task"]["level_pct"] == level
                        and r["task"]["torque_signal_error_pct"] == 0.0
                    ),
                    None,
                )
                if tr is None:
                    continue
                ax.plot(tr["t"], tr["pump_rpm"] - tr["turbine_rpm"], lw=0.6, label="slip")
                ax.plot(tr["t"], tr["target_rpm"], color="k", lw=1.0, label="target")
                ax.axhline(5, color="C3", ls=":", lw=0.8)
                ax.set_ylim(-10, 120)
                ax.set_title(f"{c}, {plant} plant, {level:g} %", fontsize=9)
                ax.set_ylabel("slip [RPM]")
                ax.grid(alpha=0.3)
            axs[-1][j].set_xlabel("time [s]")
        axs[0][0].legend(fontsize=7, loc="upper right")
        fig.tight_layout()
        p = out / f"slip_level_{level:g}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    styles = {"nonlinear": "-", "thesis": ":"}
    for plant in plants:
        style = styles.get(plant, "-")
        for k, c in enumerate(controllers):
            means = [_stats(_group(rows, plant, c, lv), "tracking_rms_rpm")[0] for lv in levels]
            locks = [_stats(_group(rows, plant, c, lv), "lockup_events")[0] for lv in levels]
            axs[0].plot(levels, means, style, marker="o", color=f"C{k}", label=f"{c} ({plant})")
            axs[1].plot(levels, locks, style, marker="o", color=f"C{k}", label=f"{c} ({plant})")
    axs[0].set_ylabel("tracking RMS error [RPM], log scale")
    axs[0].set_yscale("log")
    axs[1].set_ylabel("lock-up events per run")
    for ax in axs:
        ax.set_xlabel("disturbance level [% of state RPM]")
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=7)
    fig.tight_layout()
    p = out / "summary.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths.append(p)
    return paths


def run_sweep(
    spec: SweepSpec,
    out_dir: str | Path,
    workers: int = 0,
    scheduler: str | None = None,
    progress: bool = True,
    command: str | None = None,
) -> list[dict[str, Any]]:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    tasks = spec.tasks()
    if not tasks:
        raise ConfigError("the sweep is empty")
    results = _execute(tasks, workers, scheduler, progress)
    rows = [r["row"] for r in results]
    with (out / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_FIELDS))
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in CSV_FIELDS})
    cmd = command or "tcc-study sweep --out DIR"
    write_table(rows, out / "table.md", cmd)
    write_figures(results, out)
    return rows

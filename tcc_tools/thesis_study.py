"""``tcc-study thesis``: the thesis' Chapter 3-6 study on its own setup (:mod:`tcc_tools.thesis_plant`).

Four parts, all on the linear thesis plant (B = I, C = I, noise-free states, no actuator limit):

1. **Calibration** -- the no-cancellation baselines (Figs 3.2b, 4.14a, 5.7) under every candidate
   reading of the disturbance level (:mod:`plant_emulator.disturbance`), judged against the thesis'
   no-cancellation statements (:data:`STATEMENTS`); the study then runs under one reading,
   :data:`CHOSEN_READING` (``--disturbance-reading`` selects another).
2. **Variants** -- every thesis controller as ``printed`` and as ``tuned``
   (:mod:`tcu.controllers.thesis`) at 0/10/25/50/100 %, plus the PI baseline.
3. **Tuning sensitivity** -- the parameter that decides each verdict swept over a range: D-DOBC observer
   bandwidth (full augmented gain), I-DOBC RLS forgetting lambda, DA-DOPC Q/R (printed structure).
4. **Statistics** -- >= 10 seeds per cell (the disturbance realisation is the seed's, the same for every
   controller, so comparisons are paired), 95 % t-intervals of the mean, and the thesis' rankings judged
   by a one-sided Wilcoxon signed-rank test over seeds (``scipy.stats.wilcoxon``).

Metrics (computed here from the run's arrays; slip = pump - turbine speed, RPM)
-------------------------------------------------------------------------------
Windows start when slip control starts (4 s): ``whole`` = the whole controlled window (4-10 s),
``engage`` = the engagement transient (its first second, 300 -> 50 RPM), ``steady`` = the rest.

* ``lockups_<window>`` -- entries into slip < 5 RPM (a run that starts the window locked counts one).
  One-sided, unlike :mod:`tcc_tools.metrics`: the linear thesis plant has no reverse flow and no
  clutch torque reversal, so its slip below zero is where a real clutch would have locked;
* ``tracking_rms_steady`` -- RMS of the slip error through a 5 Hz first-order low-pass started at
  engagement (the services' ``tracking_rms_rpm``), over the steady window;
* ``p95_error_steady`` -- 95th percentile of |slip - target| over the steady window, RPM;
* ``min_slip_<window>``; ``runaway_time_steady`` -- s with slip > 100 RPM;
* ``pump_pp_steady`` -- peak-to-peak of pump speed minus its reference, RPM (§2.7's "several hundred RPM");
* ``rejection_pct`` -- ``100 (1 - rms(d - d_hat) / rms(d))`` over the steady window and the three channels
  (Fig. 5.12's "rejected about 90 %"); ``est_err_p99`` -- p99 of |d - d_hat| on the pump, RPM/s.

Verdict rule: a cell **holds** when at most 10 % of its seeds have a lock-up in the whole window,
**fails** otherwise; "marginal" (D-DOBC at 50 %) is read as 0 < mean lock-ups <= 2.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.disturbance import READINGS, reading_gain
from tcc_shared.errors import ConfigError
from tcc_tools.metrics import LOCKUP_RPM

CHOSEN_READING = "rpm-number"
"""The reading the study runs under (the calibration decision; see :func:`write_calibration`)."""
CALIBRATION_READINGS: tuple[str, ...] = ("accel", "accel-x3", "accel-x6", "rpm-number", "per-sample", "speed")
LEVELS: tuple[float, ...] = (0.0, 10.0, 25.0, 50.0, 100.0)
CALIBRATION_LEVELS: tuple[float, ...] = (0.0, 10.0, 25.0, 100.0)
STUDY_CONTROLLERS: tuple[str, ...] = ("dopc", "dopc_fast", "ddobc", "idobc", "idobc_lms", "pi")
BASELINES: tuple[str, ...] = ("dopc", "dopc_fast", "ddobc", "idobc")
RUNAWAY_RPM = 100.0
ENGAGE_S = 1.0
LOWPASS_HZ = 5.0
DEFAULT_OUT = Path("docs/study/thesis")
DEFAULT_CLAIMS = Path("docs/study/thesis-claims.md")
LABEL = {
    "dopc": "DA-DOPC Q/R 3e4",
    "dopc_fast": "DA-DOPC Q/R 15e15",
    "ddobc": "D-DOBC",
    "idobc": "I-DOBC (RLS)",
    "idobc_lms": "I-DOBC (LMS)",
    "pi": "PI",
}

SENSITIVITY: dict[str, tuple[str, str, str, tuple[float, ...]]] = {
    # controller: (variant, config field, label, values)
    "ddobc": ("tuned", "observer_bandwidth", "observer bandwidth [rad/s]", (10.0, 20.0, 50.0, 100.0, 200.0, 400.0)),
    "idobc": ("tuned", "rls_forgetting", "RLS lambda per ms", (0.8, 0.95, 0.99, 0.999, 0.9999, 1.0)),
    "dopc": ("printed", "dopc_q_over_r", "Q/R", (1.5e4, 3e4, 1e5, 1e6, 1e9, 15e15)),
}
"""The parameter that decides each verdict.  D-DOBC: the six augmented observer poles at
``-w (1, 1.1, ..., 1.5)``; I-DOBC: lambda of the tuned RLS (1 = the printed value); DA-DOPC: Q/R of the
printed design (mu = 0.01, stable for Q/R > 1.0e4)."""
SENSITIVITY_LEVELS: tuple[float, ...] = (10.0, 25.0, 50.0, 100.0)


# ------------------------------------------------------------------------------------------- tasks


def _config(overrides: dict[str, float]) -> Any:
    from tcu.controllers.thesis import ThesisConfig

    kw: dict[str, Any] = {}
    for k, v in overrides.items():
        if k == "observer_bandwidth":
            kw["observer_poles"] = tuple(-v * (1.0 + 0.1 * i) for i in range(6))
        elif k in {f.name for f in fields(ThesisConfig)}:
            kw[k] = v
        else:
            raise ConfigError(f"unknown thesis config field {k!r}")
    return ThesisConfig(**kw) if kw else None


def task(
    controller: str,
    level: float,
    seed: int,
    variant: str,
    reading: str,
    cancel: bool = True,
    overrides: dict[str, float] | None = None,
    duration: float | None = None,
) -> dict[str, Any]:
    """One run's description (hashable by :func:`task_key`)."""
    return {
        "controller": controller,
        "level_pct": float(level),
        "seed": int(seed),
        "variant": variant if cancel else "none",
        "reading": reading,
        "cancel": cancel,
        "overrides": dict(overrides or {}),
        "duration": duration,
    }


def task_key(t: dict[str, Any]) -> tuple[Any, ...]:
    return (
        t["controller"],
        t["level_pct"],
        t["seed"],
        t["variant"],
        t["reading"],
        t["cancel"],
        tuple(sorted(t["overrides"].items())),
    )


def _lowpass(x: np.ndarray, dt: float, hz: float = LOWPASS_HZ) -> np.ndarray:
    from scipy.signal import lfilter

    a = math.exp(-2.0 * math.pi * hz * dt)
    if len(x) == 0:
        return x
    y, _ = lfilter([1.0 - a], [1.0, -a], x[1:], zi=[a * x[0]])
    return np.concatenate(([x[0]], y))


def _entries(low: np.ndarray) -> int:
    if len(low) == 0:
        return 0
    return int(low[0]) + int(np.count_nonzero(low[1:] & ~low[:-1]))


def window_metrics(data: dict[str, np.ndarray]) -> dict[str, float]:
    """The metrics of the module docstring from one run's arrays (:func:`run_thesis` keys)."""
    t = data["t"]
    slip = data["pump_rpm"] - data["turbine_rpm"]
    target = data["target_rpm"]
    on = np.isfinite(target)
    out: dict[str, float] = {}
    if not on.any():
        return out
    i0 = int(np.argmax(on))
    t_on = t[i0]
    dt = float(t[1] - t[0]) if len(t) > 1 else 1e-3
    err = np.where(on, slip - np.nan_to_num(target), 0.0)
    err_lp = np.full_like(err, np.nan)
    err_lp[i0:] = _lowpass(err[i0:], dt)
    whole = on & (t >= t_on)
    engage = whole & (t < t_on + ENGAGE_S)
    steady = whole & (t >= t_on + ENGAGE_S)
    for name, w in (("whole", whole), ("engage", engage), ("steady", steady)):
        s = slip[w]
        out[f"lockups_{name}"] = float(_entries(s < LOCKUP_RPM))
        out[f"min_slip_{name}"] = float(s.min()) if len(s) else math.nan
    out["lockup_time_whole"] = float(np.count_nonzero(slip[whole] < LOCKUP_RPM) * dt)
    out["runaway_time_steady"] = float(np.count_nonzero(slip[steady] > RUNAWAY_RPM) * dt)
    if steady.any():
        out["tracking_rms_steady"] = float(np.sqrt(np.mean(err_lp[steady] ** 2)))
        out["rms_error_steady"] = float(np.sqrt(np.mean(err[steady] ** 2)))
        out["p95_error_steady"] = float(np.percentile(np.abs(err[steady]), 95))
        mean = 1600.0
        pump_ref = mean + target[steady] / 2.0
        out["pump_pp_steady"] = float(np.ptp(data["pump_rpm"][steady] - pump_ref))
        d, dh = data["d"][steady], data["d_hat"][steady]
        if np.all(np.isfinite(dh)) and np.any(d != 0):
            out["rejection_pct"] = float(100.0 * (1.0 - np.sqrt(np.mean((d - dh) ** 2)) / np.sqrt(np.mean(d**2))))
            out["est_err_p99"] = float(np.percentile(np.abs(d[:, 0] - dh[:, 0]), 99))
        else:
            out["rejection_pct"] = math.nan
            out["est_err_p99"] = math.nan
    return out


def run_task(t: dict[str, Any], keep: bool = False) -> dict[str, Any]:
    """Run one task; the row carries the task, :func:`window_metrics` and the services' metrics."""
    from tcc_tools.thesis_plant import run_thesis

    metrics, data = run_thesis(
        t["controller"],
        t["level_pct"],
        t["seed"],
        duration=t["duration"],
        keep_trace=True,
        variant="printed" if not t["cancel"] else t["variant"],
        reading=t["reading"],
        cancel=t["cancel"],
        config=_config(t["overrides"]),
    )
    assert data is not None
    row: dict[str, Any] = {k: t[k] for k in ("controller", "level_pct", "seed", "variant", "reading", "cancel")}
    row["overrides"] = ";".join(f"{k}={v:g}" for k, v in sorted(t["overrides"].items()))
    row.update(window_metrics(data))
    if t["controller"] == "dopc":
        # at Q/R 3e4 the LMS (3.19) is an integral action on the tracking error: its d_hat also carries the
        # steady input the OSA's effort weight leaves out, so it is no estimate of d alone
        row["rejection_pct"] = row["est_err_p99"] = math.nan
    for k in ("lockup_events", "tracking_rms_rpm", "state_error_p99_rpm", "tick_us_median"):
        row[k] = metrics.get(k, math.nan)
    trace = None
    if keep:
        trace = {k: np.asarray(v)[::5] for k, v in data.items()}
    return {"key": task_key(t), "row": row, "trace": trace}


def _run_one(args: tuple[dict[str, Any], bool]) -> dict[str, Any]:
    return run_task(*args)


def execute(tasks: list[dict[str, Any]], workers: int, keep: Callable[[dict[str, Any]], bool]) -> dict[Any, Any]:
    """Run the distinct tasks (at most ``workers`` processes); results by :func:`task_key`."""
    unique: dict[Any, dict[str, Any]] = {}
    for t in tasks:
        unique.setdefault(task_key(t), t)
    jobs = [(t, keep(t)) for t in unique.values()]
    if workers <= 1:
        results = [_run_one(j) for j in jobs]
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(_run_one, jobs, chunksize=4))
    return {r["key"]: r for r in results}


# ------------------------------------------------------------------------------------ statistics


def ci95(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean and half-width of its 95 % t-interval over the finite values, and their count."""
    from scipy import stats

    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if len(v) == 0:
        return math.nan, math.nan, 0
    if len(v) == 1:
        return float(v[0]), math.nan, 1
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))
    return float(v.mean()), half, len(v)


def paired_test(a: list[float], b: list[float]) -> tuple[float, int, str]:
    """One-sided Wilcoxon signed-rank test of "a is smaller than b" over pairs; (p, pairs, note).

    All-zero differences give p = 1 ("identical"); ties are split (``zero_method="zsplit"``)."""
    from scipy import stats

    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(x) == 0:
        return math.nan, 0, "no pairs"
    if np.all(x == y):
        return 1.0, len(x), "identical"
    res = stats.wilcoxon(x, y, zero_method="zsplit", alternative="less")
    return float(res.pvalue), len(x), ""


def _fmt_ci(m: float, h: float, nd: int = 1) -> str:
    if math.isnan(m):
        return "n/a"
    if math.isnan(h):
        return f"{m:.{nd}f}"
    return f"{m:.{nd}f} ± {h:.{nd}f}"


class Results:
    """Rows of a finished study, with the lookups the writers need."""

    def __init__(self, by_key: dict[Any, Any], seeds: int, reading: str, variants: tuple[str, ...]) -> None:
        self.by_key = by_key
        self.seeds = seeds
        self.reading = reading
        self.variants = variants

    def rows(
        self,
        controller: str,
        level: float,
        variant: str,
        reading: str | None = None,
        cancel: bool = True,
        overrides: dict[str, float] | None = None,
    ) -> list[dict[str, Any]]:
        out = []
        for seed in range(self.seeds):
            k = task_key(task(controller, level, seed, variant, reading or self.reading, cancel, overrides))
            if k in self.by_key:
                out.append(self.by_key[k]["row"])
        return out

    def trace(
        self,
        controller: str,
        level: float,
        variant: str,
        reading: str | None = None,
        cancel: bool = True,
        overrides: dict[str, float] | None = None,
    ) -> dict[str, np.ndarray] | None:
        k = task_key(task(controller, level, 0, variant, reading or self.reading, cancel, overrides))
        r = self.by_key.get(k)
        return None if r is None else r["trace"]

    def stat(self, metric: str, *args: Any, **kw: Any) -> tuple[float, float, int]:
        return ci95(float(r.get(metric, math.nan)) for r in self.rows(*args, **kw))

    def verdict(self, *args: Any, **kw: Any) -> tuple[bool | None, str]:
        """(holds, text) of a cell: holds when <= 10 % of the seeds have a whole-window lock-up."""
        rows = self.rows(*args, **kw)
        if not rows:
            return None, "not run"
        locked = sum(1 for r in rows if r.get("lockups_whole", 0) > 0)
        m, h, n = ci95(float(r["lockups_whole"]) for r in rows)
        holds = locked <= 0.1 * n
        return holds, f"{_fmt_ci(m, h)} lock-ups ({locked}/{n} seeds)"


# ---------------------------------------------------------------------------------- calibration

STATEMENTS: tuple[tuple[str, str, str, Callable[[Results, str], tuple[bool | None, str]]], ...]


def _loses(res: Results, c: str, level: float, reading: str) -> tuple[bool | None, str]:
    """Baseline ``c`` "loses the target" at ``level``: mean lock-ups >= 1 or p95 |error| >= 25 RPM."""
    rows = res.rows(c, level, "none", reading, cancel=False)
    if not rows:
        return None, "not run"
    lk = ci95(float(r["lockups_whole"]) for r in rows)
    p95 = ci95(float(r["p95_error_steady"]) for r in rows)
    lost = lk[0] >= 1.0 or p95[0] >= 25.0
    return lost, f"{lk[0]:.1f} lock-ups, p95 err {p95[0]:.0f} RPM"


def _s_dopc10(res: Results, rd: str) -> tuple[bool | None, str]:
    a, ta = _loses(res, "dopc", 10.0, rd)
    b, tb = _loses(res, "dopc_fast", 10.0, rd)
    z, tz = _loses(res, "dopc", 0.0, rd)
    zf, tzf = _loses(res, "dopc_fast", 0.0, rd)
    if a is None or b is None:
        return None, "not run"
    ok = bool((a and not z) or (b and not zf))
    return ok, f"slow: {ta} (0 %: {tz}); fast: {tb} (0 %: {tzf})"


def _s_ddobc10(res: Results, rd: str) -> tuple[bool | None, str]:
    a, ta = _loses(res, "ddobc", 10.0, rd)
    z, tz = _loses(res, "ddobc", 0.0, rd)
    return (None if a is None else bool(a and not z)), f"{ta} (0 %: {tz})"


def _s_idobc25(res: Results, rd: str) -> tuple[bool | None, str]:
    rows = res.rows("idobc", 25.0, "none", rd, cancel=False)
    if not rows:
        return None, "not run"
    lk = ci95(float(r["lockups_whole"]) for r in rows)[0]
    frac = ci95(float(r["p95_error_steady"]) for r in rows)[0]
    return bool(lk >= 1.0 and frac > 25.0), f"{lk:.1f} lock-ups, p95 err {frac:.0f} RPM"


def _s_pump(res: Results, rd: str) -> tuple[bool | None, str]:
    rows = res.rows("idobc", 100.0, "none", rd, cancel=False)
    if not rows:
        return None, "not run"
    pp = ci95(float(r["pump_pp_steady"]) for r in rows)[0]
    return bool(200.0 <= pp <= 1600.0), f"pump p-p {pp:.0f} RPM at 100 %"


def _s_printed_idobc(res: Results, rd: str) -> tuple[bool | None, str]:
    ok, txt = res.verdict("idobc", 10.0, "printed", rd)
    return ok, txt


def _s_tuned_idobc(res: Results, rd: str) -> tuple[bool | None, str]:
    ok10, t10 = res.verdict("idobc", 10.0, "tuned", rd)
    ok100, t100 = res.verdict("idobc", 100.0, "tuned", rd)
    if ok10 is None or ok100 is None:
        return None, "not run"
    return bool(ok10 and ok100), f"10 %: {t10}; 100 %: {t100}"


def _s_tuned_ddobc(res: Results, rd: str) -> tuple[bool | None, str]:
    ok10, t10 = res.verdict("ddobc", 10.0, "tuned", rd)
    ok25, t25 = res.verdict("ddobc", 25.0, "tuned", rd)
    if ok10 is None or ok25 is None:
        return None, "not run"
    return bool(ok10 and ok25), f"10 %: {t10}; 25 %: {t25}"


STATEMENTS = (
    (
        "L542",
        "Fig. 3.2b",
        "DA-DOPC without canceller loses the target at 10 % (and not at 0 %), at either Q/R",
        _s_dopc10,
    ),
    ("L775", "Fig. 4.14a", "D-DOBC without cancelling is uncontrollable at 10 % (and not at 0 %)", _s_ddobc10),
    ("L1034", "Fig. 5.7", "without noise rejection at 25 % no slip mode: fluctuations often > 25 RPM", _s_idobc25),
    ("L391", "Fig. 2.4", "the impulses move pump speed by several hundred RPM (200-1600 at 100 %)", _s_pump),
    ("L1189", "Fig. 6.12", "cancelled printed I-DOBC (RLS lambda = 1) holds slip at 10 %", _s_printed_idobc),
    ("L1141", "Figs 6.6-6.7", "cancelled tuned D-DOBC holds slip at 10 % and 25 %", _s_tuned_ddobc),
    ("L1218", "Fig. 6.15", "cancelled tuned I-DOBC holds slip at 10 % and at 100 %", _s_tuned_idobc),
)
"""(seed line, figure, statement, judge): the first four are the no-cancellation statements the reading
is chosen on; the last three show what each reading leaves to the cancelling controllers."""
NO_CANCEL_STATEMENTS = 4


# ------------------------------------------------------------------------------------ the study


def build_tasks(
    seeds: int, variants: tuple[str, ...], reading: str, quick: bool, duration: float | None = None
) -> list[dict[str, Any]]:
    """Every run of the study."""
    out: list[dict[str, Any]] = []
    cal_levels = (0.0, 10.0, 25.0, 100.0)
    for rd in CALIBRATION_READINGS:
        for c in BASELINES:
            for lv in cal_levels:
                out += [task(c, lv, s, "none", rd, False, duration=duration) for s in range(seeds)]
        for c, v, lv in (
            ("idobc", "printed", 10.0),
            ("idobc", "tuned", 10.0),
            ("idobc", "tuned", 100.0),
            ("ddobc", "tuned", 10.0),
            ("ddobc", "tuned", 25.0),
        ):
            out += [task(c, lv, s, v, rd, duration=duration) for s in range(seeds)]
    for c in BASELINES:
        for lv in LEVELS:
            out += [task(c, lv, s, "none", reading, False, duration=duration) for s in range(seeds)]
    for v in variants:
        for c in STUDY_CONTROLLERS:
            for lv in LEVELS:
                out += [task(c, lv, s, v, reading, duration=duration) for s in range(seeds)]
    for c, (v, fld, _label, values) in SENSITIVITY.items():
        vals = values[::2] if quick else values
        for val in vals:
            for lv in SENSITIVITY_LEVELS:
                out += [task(c, lv, s, v, reading, True, {fld: val}, duration) for s in range(seeds)]
    return out


def _keep(reading: str) -> Callable[[dict[str, Any]], bool]:
    def keep(t: dict[str, Any]) -> bool:
        if t["seed"] != 0:
            return False
        if t["reading"] == reading and not t["overrides"]:
            return True
        ov = t["overrides"]
        return t["reading"] == reading and t["level_pct"] == 10.0 and ov.get("observer_bandwidth") in (10.0, 200.0)

    return keep


def run_study(
    out: Path,
    seeds: int,
    variants: tuple[str, ...],
    reading: str,
    quick: bool,
    workers: int,
    claims: Path | None,
    command: str,
    duration: float | None = None,
) -> Results:
    """Run and write everything into ``out`` (and the claims file)."""
    reading_gain(reading)
    if seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    if workers < 1:
        raise ConfigError("--workers must be >= 1")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tasks = build_tasks(seeds, variants, reading, quick, duration)
    by_key = execute(tasks, workers, _keep(reading))
    wall = time.perf_counter() - t0
    res = Results(by_key, seeds, reading, variants)
    write_csv(res, out / "results.csv")
    write_calibration(res, out / "calibration.md", command)
    write_table(res, out / "table.md", command)
    write_rankings(res, out / "rankings.md", command)
    write_sensitivity(res, out / "sensitivity.md", command, quick)
    write_figures(res, out, quick)
    if claims is not None:
        write_claims(res, claims, command, out)
    write_readme_section(res, out / "README-section.md", command)
    (out / "run-info.md").write_text(
        f"# Run\n\n`{command}`: {len(by_key)} runs, {seeds} seeds per cell, reading `{reading}`, "
        f"variants {', '.join(variants)}, {workers} worker(s), simulation {wall:.0f} s wall.\n"
    )
    return res


def _results_from_csv(path: Path, seeds: int, reading: str, variants: tuple[str, ...]) -> Results:
    """Rows of a finished study read back from its ``results.csv`` (no traces)."""
    by_key: dict[Any, Any] = {}
    with path.open() as fh:
        for raw in csv.DictReader(fh):
            row: dict[str, Any] = {}
            for k, v in raw.items():
                if k in ("controller", "variant", "reading", "overrides"):
                    row[k] = v
                elif k == "cancel":
                    row[k] = v == "True"
                elif k == "seed":
                    row[k] = int(v)
                else:
                    row[k] = float(v) if v not in ("", "nan") else math.nan
            ov = {a: float(b) for a, b in (p.split("=") for p in row["overrides"].split(";") if p)}
            t = task(
                row["controller"], row["level_pct"], row["seed"], row["variant"], row["reading"], row["cancel"], ov
            )
            by_key[task_key(t)] = {"key": task_key(t), "row": row, "trace": None}
    return Results(by_key, seeds, reading, variants)


def rewrite_tables(out: Path, claims: Path | None, command: str, seeds: int, quick: bool = False) -> None:
    """Rewrite the tables, claims and README section of a finished study from its ``results.csv``
    (figures need the traces and are not rewritten)."""
    res = _results_from_csv(out / "results.csv", seeds, CHOSEN_READING, VARIANT_ORDER)
    write_calibration(res, out / "calibration.md", command)
    write_table(res, out / "table.md", command)
    write_rankings(res, out / "rankings.md", command)
    write_sensitivity(res, out / "sensitivity.md", command, quick)
    if claims is not None:
        write_claims(res, claims, command, out)
    write_readme_section(res, out / "README-section.md", command)


VARIANT_ORDER: tuple[str, ...] = ("printed", "tuned")


# -------------------------------------------------------------------------------------- writers


def write_csv(res: Results, path: Path) -> None:
    rows = [r["row"] for r in res.by_key.values()]
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    rows.sort(key=lambda r: (r["reading"], r["variant"], r["controller"], r["overrides"], r["level_pct"], r["seed"]))
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def _header(title: str, command: str) -> list[str]:
    return [f"# {title}", "", f"Regenerate: `{command}` (thesis plant, {_SEEDS_NOTE})", ""]


_SEEDS_NOTE = "seeds 0..N-1 per cell, mean ± 95 % t-interval"


def write_calibration(res: Results, path: Path, command: str) -> None:
    """Which thesis statement each reading of the level satisfies (module docstring of
    :mod:`plant_emulator.disturbance` for the readings)."""
    lines = _header("Calibration: which reading of the disturbance level reproduces which statement", command)
    lines += [
        "Judged on the no-cancellation baselines (the printed designs with the cancellation term removed,",
        "constant torques balanced) and, for the last two rows, on the cancelled I-DOBC. A baseline *loses the",
        "target* when it has >= 1 lock-up per run on average or its p95 |slip error| in steady slip is",
        ">= 25 RPM (the 25 RPM target). A cell *holds* when <= 10 % of its seeds lock up (slip < 5 RPM).",
        "",
        "| reading | meaning of L % | " + " | ".join(f"{s[0]} ({s[1]}): {s[2]}" for s in STATEMENTS) + " |",
        "|---|---|" + "---|" * len(STATEMENTS),
    ]
    meaning = {
        "accel": "3σ(d) = L % of the state per second (rad/s²)",
        "accel-x3": "3x accel",
        "accel-x6": "6x accel",
        "rpm-number": "3σ(d) = L % of the state's RPM number, in rad/s² (9.55x accel)",
        "per-sample": "d(k) of (2.49): 3σ = L % of the state added per 1 ms sample",
        "speed": "d a speed offset on the state ([x + d], L1030), 3σ = L % of the state",
    }
    for rd in CALIBRATION_READINGS:
        cells = []
        n_ok = 0
        for _line, _fig, _text, judge in STATEMENTS:
            ok, txt = judge(res, rd)
            mark = "n/a" if ok is None else ("**yes**" if ok else "no")
            n_ok += bool(ok)
            cells.append(f"{mark}: {txt}")
        chosen = " **(chosen)**" if rd == CHOSEN_READING else ""
        lines.append(
            f"| `{rd}`{chosen} ({n_ok}/{len(STATEMENTS)}) | {meaning.get(rd, rd)} | " + " | ".join(cells) + " |"
        )
    scores = {rd: [bool(judge(res, rd)[0]) for *_x, judge in STATEMENTS] for rd in CALIBRATION_READINGS}
    best = max(sum(v[:NO_CANCEL_STATEMENTS]) for v in scores.values())
    tied = [rd for rd, v in scores.items() if sum(v[:NO_CANCEL_STATEMENTS]) == best]
    lines += [
        "",
        f"Most no-cancellation statements satisfied (of the first {NO_CANCEL_STATEMENTS}): {best}, by "
        + ", ".join(f"`{rd}`" for rd in tied)
        + ". Among those, measured:",
        "",
    ]
    for rd in tied:
        pp = ci95(float(r["pump_pp_steady"]) for r in res.rows("idobc", 100.0, "none", rd, cancel=False))[0]
        t10, txt10 = res.verdict("idobc", 10.0, "tuned", rd)
        lines.append(
            f"* `{rd}`: pump speed p-p {pp:.0f} RPM at 100 % without cancellation; cancelled tuned I-DOBC at"
            f" 10 %: {'holds' if t10 else 'fails'} ({txt10})."
        )
    lines += [
        "",
        f"The study runs under `{res.reading}`. Decision rule for the default (`{CHOSEN_READING}`): of the",
        "readings that satisfy the most no-cancellation statements, keep one under which the pump-speed",
        "fluctuation stays below the engine speed itself (L391: several hundred RPM; L1003: momentarily as high",
        "as the engine RPM) and a cancelling design can still hold slip at 10 % -- otherwise nothing of the",
        "thesis' comparison is left to judge. The others stay selectable:",
        "`tcc-study thesis --disturbance-reading NAME`.",
    ]
    path.write_text("\n".join(lines) + "\n")


def _cell(res: Results, c: str, lv: float, v: str, cancel: bool = True, ov: dict[str, float] | None = None) -> str:
    kw = {"cancel": cancel, "overrides": ov}
    lw = res.stat("lockups_whole", c, lv, v, **kw)
    le = res.stat("lockups_engage", c, lv, v, **kw)
    ls = res.stat("lockups_steady", c, lv, v, **kw)
    tr = res.stat("tracking_rms_steady", c, lv, v, **kw)
    p95 = res.stat("p95_error_steady", c, lv, v, **kw)
    ms = res.stat("min_slip_whole", c, lv, v, **kw)
    rj = res.stat("rejection_pct", c, lv, v, **kw)
    return (
        f"| {lw[2]} | {_fmt_ci(lw[0], lw[1])} | {_fmt_ci(le[0], le[1])} | {_fmt_ci(ls[0], ls[1])} "
        f"| {_fmt_ci(tr[0], tr[1], 2)} | {_fmt_ci(p95[0], p95[1])} | {_fmt_ci(ms[0], ms[1])} "
        f"| {_fmt_ci(rj[0], rj[1])} |"
    )


_TABLE_HEAD = (
    "| seeds | lock-ups whole | lock-ups engagement | lock-ups steady | tracking RMS steady [RPM] "
    "| p95 error [RPM] | min slip [RPM] | d rejected [%] |"
)


def write_table(res: Results, path: Path, command: str) -> None:
    lines = _header(f"Thesis setup, reading `{res.reading}`: variants and baselines", command)
    lines += [
        "Lock-ups: entries into slip < 5 RPM over the whole controlled window (4-10 s), its first second",
        "(engagement, 300 -> 50 RPM) and the rest (steady). Tracking RMS: slip error through a 5 Hz",
        "low-pass, steady window. d rejected: 100 (1 - rms(d - d_hat)/rms(d)).",
        "",
        "| variant | controller | level % " + _TABLE_HEAD,
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v in (*res.variants, "none"):
        for c in STUDY_CONTROLLERS if v != "none" else BASELINES:
            for lv in LEVELS:
                lines.append(
                    f"| {v if v != 'none' else 'no cancellation'} | {c} | {lv:g} " + _cell(res, c, lv, v, v != "none")
                )
    path.write_text("\n".join(lines) + "\n")


RANKINGS: tuple[tuple[str, str, str], ...] = (
    ("idobc", "ddobc", "I-DOBC more robust than D-DOBC (L1218; Ch. 5 conclusion)"),
    ("ddobc", "dopc", "D-DOBC more robust than DA-DOPC, slow Q/R (L1141 vs L1103)"),
    ("ddobc", "dopc_fast", "D-DOBC more robust than DA-DOPC, fast Q/R (L1141 vs L1103)"),
    ("idobc", "idobc_lms", "I-DOBC with RLS tracks better than with LMS (L1053, L1160)"),
)


def ranking_tests(res: Results, variant: str) -> list[dict[str, Any]]:
    """Paired one-sided Wilcoxon tests of each ranking per level (25/50/100 %) and pooled."""
    out = []
    for a, b, text in RANKINGS:
        for metric in ("lockups_whole", "tracking_rms_steady"):
            pooled_a: list[float] = []
            pooled_b: list[float] = []
            per: dict[float, tuple[float, int, str, float, float]] = {}
            for lv in (25.0, 50.0, 100.0):
                ra = {r["seed"]: r for r in res.rows(a, lv, variant)}
                rb = {r["seed"]: r for r in res.rows(b, lv, variant)}
                seeds = sorted(set(ra) & set(rb))
                xa = [float(ra[s][metric]) for s in seeds]
                xb = [float(rb[s][metric]) for s in seeds]
                pooled_a += xa
                pooled_b += xb
                p, n, note = paired_test(xa, xb)
                per[lv] = (p, n, note, float(np.mean(xa)) if xa else math.nan, float(np.mean(xb)) if xb else math.nan)
            p, n, note = paired_test(pooled_a, pooled_b)
            out.append({"a": a, "b": b, "text": text, "metric": metric, "per": per, "pooled": (p, n, note)})
    return out


def _p(p: float, note: str) -> str:
    if math.isnan(p):
        return "n/a"
    s = f"{p:.3g}"
    if note:
        s += f" ({note})"
    return f"**{s}**" if p < 0.05 else s


def write_rankings(res: Results, path: Path, command: str) -> None:
    lines = _header("The thesis' rankings, judged by a paired test", command)
    lines += [
        "One-sided Wilcoxon signed-rank test (`scipy.stats.wilcoxon`, `alternative='less'`, ties split)",
        'of "A has fewer lock-ups (whole window) / lower steady tracking RMS than B", paired over seeds (a',
        "seed is the same disturbance realisation for every controller). Per level: mean A vs mean B and p;",
        "pooled: all pairs of 25/50/100 %. Bold: p < 0.05.",
        "",
        "| variant | ranking (A better than B) | metric | 25 %: A / B, p | 50 %: A / B, p | 100 %: A / B, p "
        "| pooled p (pairs) |",
        "|---|---|---|---|---|---|---|",
    ]
    for v in res.variants:
        for r in ranking_tests(res, v):
            cells = []
            for lv in (25.0, 50.0, 100.0):
                p, _n, note, ma, mb = r["per"][lv]
                cells.append(f"{ma:.2f} / {mb:.2f}, {_p(p, note)}")
            pp, pn, pnote = r["pooled"]
            lines.append(f"| {v} | {r['text']} | {r['metric']} | " + " | ".join(cells) + f" | {_p(pp, pnote)} ({pn}) |")
    path.write_text("\n".join(lines) + "\n")


def _sens_values(c: str, quick: bool) -> tuple[float, ...]:
    vals = SENSITIVITY[c][3]
    return vals[::2] if quick else vals


def write_sensitivity(res: Results, path: Path, command: str, quick: bool) -> None:
    lines = _header(f"Tuning sensitivity, reading `{res.reading}`", command)
    lines += [
        "D-DOBC: the six augmented observer poles at -w (1, 1.1, ..., 1.5) rad/s (tuned structure, full gain);",
        "I-DOBC: RLS forgetting lambda per ms (tuned structure; lambda = 1 is the printed value); DA-DOPC:",
        "Q/R of the printed design (mu = 0.01). Figures: `sensitivity_<controller>.png`.",
        "",
        "| controller | parameter | value | level % " + _TABLE_HEAD,
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c, (v, fld, label, _values) in SENSITIVITY.items():
        for val in _sens_values(c, quick):
            for lv in SENSITIVITY_LEVELS:
                lines.append(f"| {c} | {label} | {val:g} | {lv:g} " + _cell(res, c, lv, v, True, {fld: val}))
    path.write_text("\n".join(lines) + "\n")


# -------------------------------------------------------------------------------------- figures


def _slip_ax(ax: Any, tr: dict[str, np.ndarray], title: str) -> None:
    slip = tr["pump_rpm"] - tr["turbine_rpm"]
    ax.plot(tr["t"], slip, lw=0.6, label="slip")
    ax.plot(tr["t"], tr["target_rpm"], color="k", lw=1.0, label="target")
    ax.axhline(LOCKUP_RPM, color="C3", ls=":", lw=0.8, label="lock-up (5 RPM)")
    w = tr["t"] >= 3.5
    lo = min(-10.0, float(np.nanmin(slip[w])) * 1.05)
    hi = max(120.0, min(float(np.nanmax(slip[w])) * 1.05, 400.0))
    ax.set_ylim(lo, hi)
    ax.set_xlim(3.5, float(tr["t"][-1]))
    ax.set_title(title, fontsize=8)
    ax.set_ylabel("slip [RPM]", fontsize=8)
    ax.grid(alpha=0.3)


def write_figures(res: Results, out: Path, quick: bool) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    rd = res.reading

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)

    # Fig. 2.4: the disturbance and what it does without cancellation
    tr = res.trace("idobc", 25.0, "none", cancel=False)
    if tr is not None:
        fig, axs = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
        for i, name in enumerate(("pump", "turbine", "stator")):
            axs[0].plot(tr["t"], tr["d"][:, i] / 1000.0, lw=0.5, label=f"d {name}")
        axs[0].set_ylabel("d [1000 RPM/s]")
        axs[0].legend(fontsize=7, loc="upper right")
        axs[0].set_title(f"Fig. 2.4 analogue: 25 % disturbance, reading {rd}, seed 0", fontsize=9)
        axs[1].plot(tr["t"], tr["pump_rpm"] - (1600.0 + np.nan_to_num(tr["target_rpm"], nan=300.0) / 2), lw=0.6)
        axs[1].set_ylabel("pump - reference [RPM]")
        axs[1].set_xlabel("time [s]")
        axs[1].set_title("pump speed error, I-DOBC without cancellation (Fig. 5.7)", fontsize=9)
        for ax in axs:
            ax.grid(alpha=0.3)
        save(fig, "fig2_4_disturbance.png")

    # no-cancellation baselines (Figs 3.2b, 4.14a, 5.7)
    fig, axs = plt.subplots(len(BASELINES), len(LEVELS), figsize=(3.2 * len(LEVELS), 2.2 * len(BASELINES)), sharex=True)
    for i, c in enumerate(BASELINES):
        for j, lv in enumerate(LEVELS):
            tr = res.trace(c, lv, "none", cancel=False)
            if tr is not None:
                _slip_ax(axs[i][j], tr, f"{LABEL[c]} no cancel, {lv:g} %, {rd}, seed 0")
    axs[0][0].legend(fontsize=6)
    save(fig, "baselines.png")

    # disturbance vs estimate (Figs 3.3, 4.5, 5.8-5.11, 6.10-6.11)
    for v in res.variants:
        cs = [c for c in STUDY_CONTROLLERS if c != "pi"]
        fig, axs = plt.subplots(len(cs), 2, figsize=(12, 2.2 * len(cs)), squeeze=False)
        for i, c in enumerate(cs):
            tr = res.trace(c, 25.0, v)
            if tr is None:
                continue
            w = (tr["t"] >= 7.5) & (tr["t"] <= 9.5)
            ax = axs[i][0]
            ax.plot(tr["t"][w], tr["d"][w, 0] / 1000, "--", lw=0.7, label="d pump")
            ax.plot(tr["t"][w], tr["d_hat"][w, 0] / 1000, lw=0.7, label="estimate")
            ax.set_ylabel("[1000 RPM/s]", fontsize=8)
            ax.set_title(f"{LABEL[c]} {v}: pump disturbance and estimate, 25 %, {rd}, seed 0", fontsize=8)
            ax.grid(alpha=0.3)
            ax = axs[i][1]
            ax.plot(tr["t"][w], (tr["d"][w, 0] - tr["d_hat"][w, 0]) / 1000, lw=0.7, color="C2")
            ax.set_title(f"{LABEL[c]} {v}: estimate error (Figs 4.6, 5.12)", fontsize=8)
            ax.grid(alpha=0.3)
        axs[0][0].legend(fontsize=7)
        save(fig, f"estimates_{v}.png")

    # weak vs fast observer (Figs 4.5-4.9)
    fast = res.trace("ddobc", 10.0, "tuned", overrides={"observer_bandwidth": 200.0})
    weak = res.trace("ddobc", 10.0, "tuned", overrides={"observer_bandwidth": 10.0})
    if fast is not None and weak is not None:
        fig, axs = plt.subplots(3, 2, figsize=(12, 7), sharex="col")
        for j, (name, tr) in enumerate((("fast observer, 200 rad/s", fast), ("weak observer, 10 rad/s", weak))):
            axs[0][j].plot(tr["t"], tr["d"][:, 0] / 1000, "--", lw=0.5, label="d pump")
            axs[0][j].plot(tr["t"], tr["d_hat"][:, 0] / 1000, lw=0.6, label="estimate")
            axs[0][j].set_title(f"D-DOBC {name}: disturbance and estimate, 10 %, {rd}, seed 0", fontsize=8)
            axs[0][j].set_ylabel("[1000 RPM/s]", fontsize=8)
            axs[1][j].plot(tr["t"], (tr["d"][:, 0] - tr["d_hat"][:, 0]) / 1000, lw=0.5, color="C2")
            axs[1][j].set_title("estimate error (Figs 4.6 / 4.8)", fontsize=8)
            axs[1][j].set_ylabel("[1000 RPM/s]", fontsize=8)
            _slip_ax(axs[2][j], tr, f"slip (Fig. 4.9), {name}")
            axs[2][j].set_xlabel("time [s]")
            for ax in axs[:2, j]:
                ax.grid(alpha=0.3)
                ax.set_xlim(0.0, float(tr["t"][-1]))
                ax.set_ylim(np.percentile(tr["d"][:, 0] / 1000, [0.1, 99.9]) * 1.6)
        axs[0][0].legend(fontsize=7)
        save(fig, "observer_weak_fast.png")

    # Chapter 6 per-level figures
    for v in res.variants:
        for lv in LEVELS:
            fig, axs = plt.subplots(len(STUDY_CONTROLLERS), 1, figsize=(9, 1.9 * len(STUDY_CONTROLLERS)), sharex=True)
            for i, c in enumerate(STUDY_CONTROLLERS):
                tr = res.trace(c, lv, v)
                if tr is not None:
                    _slip_ax(axs[i], tr, f"{LABEL[c]}, {v}, {lv:g} %, reading {rd}, seed 0")
            axs[-1].set_xlabel("time [s]")
            axs[0].legend(fontsize=6, loc="upper right")
            save(fig, f"slip_{v}_level_{lv:g}.png")

    # summary with error bars
    fig, axs = plt.subplots(1, 2, figsize=(13, 4.8))
    styles = {"printed": "-", "tuned": "--", "none": ":"}
    for v in (*res.variants, "none"):
        for k, c in enumerate(STUDY_CONTROLLERS):
            if v == "none" and c not in BASELINES:
                continue
            lk = [res.stat("lockups_whole", c, lv, v, cancel=v != "none") for lv in LEVELS]
            trk = [res.stat("tracking_rms_steady", c, lv, v, cancel=v != "none") for lv in LEVELS]
            x = np.array(LEVELS) + (k - 2.5) * 0.8
            lab = f"{LABEL[c]} ({v if v != 'none' else 'no cancel'})"
            for ax, s in ((axs[0], lk), (axs[1], trk)):
                ax.errorbar(
                    x,
                    [m for m, _h, _n in s],
                    yerr=[0.0 if math.isnan(h) else h for _m, h, _n in s],
                    fmt=styles[v],
                    marker="o",
                    ms=3,
                    color=f"C{k}",
                    capsize=2,
                    lw=1,
                    label=lab,
                )
    axs[0].set_ylabel("lock-ups per run, whole window (mean ± 95 % CI)")
    axs[1].set_ylabel("steady tracking RMS [RPM] (mean ± 95 % CI), log")
    axs[1].set_yscale("log")
    for ax in axs:
        ax.set_xlabel("disturbance level [%]")
        ax.grid(alpha=0.3)
    axs[0].set_title(f"reading {rd}, {res.seeds} seeds; solid printed, dashed tuned, dotted no cancel", fontsize=9)
    axs[1].legend(fontsize=6, ncol=2)
    save(fig, "summary.png")

    # sensitivity, one figure per controller
    for c, (v, fld, label, _values) in SENSITIVITY.items():
        fig, axs = plt.subplots(1, 2, figsize=(12, 4.3))
        for k, val in enumerate(_sens_values(c, quick)):
            ov = {fld: val}
            lk = [res.stat("lockups_whole", c, lv, v, overrides=ov) for lv in SENSITIVITY_LEVELS]
            trk = [res.stat("tracking_rms_steady", c, lv, v, overrides=ov) for lv in SENSITIVITY_LEVELS]
            x = np.array(SENSITIVITY_LEVELS) + (k - 2.5) * 0.8
            for ax, s in ((axs[0], lk), (axs[1], trk)):
                ax.errorbar(
                    x,
                    [m for m, _h, _n in s],
                    yerr=[0.0 if math.isnan(h) else h for _m, h, _n in s],
                    marker="o",
                    ms=3,
                    capsize=2,
                    lw=1,
                    color=f"C{k}",
                    label=f"{label} = {val:g}",
                )
        axs[0].set_ylabel("lock-ups per run, whole window")
        axs[1].set_ylabel("steady tracking RMS [RPM], log")
        axs[1].set_yscale("log")
        for ax in axs:
            ax.set_xlabel("disturbance level [%]")
            ax.grid(alpha=0.3)
        axs[0].set_title(f"{LABEL[c]} ({v}) sensitivity, reading {rd}, {res.seeds} seeds, 95 % CI", fontsize=9)
        axs[0].legend(fontsize=7)
        save(fig, f"sensitivity_{c}.png")
    return paths


# --------------------------------------------------------------------------------------- claims


def write_claims(res: Results, path: Path, command: str, out: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(claims_markdown(res, command, out))


def write_readme_section(res: Results, path: Path, command: str) -> None:
    path.write_text(readme_section(res, command))


Judge = Callable[[Results, str], tuple[bool | None, str]]


def _hold_all(c: str, hold: tuple[float, ...], fail: tuple[float, ...] = ()) -> Judge:
    """Holds at every level of ``hold`` and fails at every level of ``fail``."""

    def judge(res: Results, v: str) -> tuple[bool | None, str]:
        ok = True
        parts = []
        for lv, want in [(lv, True) for lv in hold] + [(lv, False) for lv in fail]:
            h, txt = res.verdict(c, lv, v)
            if h is None:
                return None, "not run"
            ok = ok and (h == want)
            parts.append(f"{lv:g} %: {txt}")
        return ok, "; ".join(parts)

    return judge


def _baseline_loses(c: str, level: float) -> Judge:
    def judge(res: Results, v: str) -> tuple[bool | None, str]:
        lost, txt = _loses(res, c, level, res.reading)
        z, tz = _loses(res, c, 0.0, res.reading)
        if lost is None:
            return None, "not run"
        return bool(lost and not z), f"no cancel {level:g} %: {txt}; 0 %: {tz}"

    return judge


def _both(a: Judge, b: Judge) -> Judge:
    def judge(res: Results, v: str) -> tuple[bool | None, str]:
        x, tx = a(res, v)
        y, ty = b(res, v)
        if x is None or y is None:
            return None, f"{tx}; {ty}"
        return bool(x and y), f"{tx}; {ty}"

    return judge


def _ringing(res: Results, v: str) -> tuple[bool | None, str]:
    slow = res.stat("min_slip_engage", "dopc", 0.0, v)
    fast = res.stat("min_slip_engage", "dopc_fast", 0.0, v)
    if math.isnan(slow[0]) or math.isnan(fast[0]):
        return None, "not run"
    ok = slow[0] < 40.0 and fast[0] >= 45.0
    return ok, f"min slip in the engagement at 0 % (target 50): slow {slow[0]:.1f}, fast {fast[0]:.1f} RPM"


def _marginal_50(res: Results, v: str) -> tuple[bool | None, str]:
    lw = res.stat("lockups_whole", "ddobc", 50.0, v)
    le = res.stat("lockups_engage", "ddobc", 50.0, v)
    if math.isnan(lw[0]):
        return None, "not run"
    ok = 0.0 < lw[0] <= 2.0 and le[0] > 0.0
    return ok, f"50 %: {_fmt_ci(lw[0], lw[1])} lock-ups, {_fmt_ci(le[0], le[1])} of them in the engagement"


def _weak_fast(res: Results, v: str) -> tuple[bool | None, str]:
    if v == "printed":
        r = res.stat("rejection_pct", "ddobc", 10.0, "printed")
        return False, f"printed d_hat never moves (L0 = [L; 0]): {r[0]:.0f} % of d rejected at any observer speed"
    f = res.stat("est_err_p99", "ddobc", 10.0, "tuned", overrides={"observer_bandwidth": 200.0})
    w = res.stat("est_err_p99", "ddobc", 10.0, "tuned", overrides={"observer_bandwidth": 10.0})
    tf = res.stat("tracking_rms_steady", "ddobc", 10.0, "tuned", overrides={"observer_bandwidth": 200.0})
    tw = res.stat("tracking_rms_steady", "ddobc", 10.0, "tuned", overrides={"observer_bandwidth": 10.0})
    if math.isnan(f[0]) or math.isnan(w[0]):
        return None, "not run"
    ok = w[0] >= 3.0 * f[0] and tw[0] > tf[0]
    return ok, (
        f"p99 pump estimate error {f[0]:.0f} (200 rad/s) vs {w[0]:.0f} RPM/s (10 rad/s); "
        f"tracking RMS {tf[0]:.2f} vs {tw[0]:.2f} RPM"
    )


def _rls_vs_lms(res: Results, v: str) -> tuple[bool | None, str]:
    ra = {r["seed"]: r for r in res.rows("idobc", 25.0, v)}
    rb = {r["seed"]: r for r in res.rows("idobc_lms", 25.0, v)}
    seeds = sorted(set(ra) & set(rb))
    if not seeds:
        return None, "not run"
    # "RLS tracks better": its estimate error is smaller -> test -rejection
    p, _n, note = paired_test(
        [-float(ra[s]["rejection_pct"]) for s in seeds], [-float(rb[s]["rejection_pct"]) for s in seeds]
    )
    a = np.mean([ra[s]["rejection_pct"] for s in seeds])
    b = np.mean([rb[s]["rejection_pct"] for s in seeds])
    return bool(p < 0.05), f"25 %: d rejected {a:.1f} % (RLS) vs {b:.1f} % (LMS), Wilcoxon p = {_p(p, note)}"


def _rejects_90(res: Results, v: str) -> tuple[bool | None, str]:
    r = res.stat("rejection_pct", "idobc", 25.0, v)
    if math.isnan(r[0]):
        return None, "not run"
    return bool(r[0] >= 80.0), f"25 %: {_fmt_ci(r[0], r[1])} % of d rejected"


def _idobc_100(res: Results, v: str) -> tuple[bool | None, str]:
    h, txt = res.verdict("idobc", 100.0, v)
    err = ci95(float(r["state_error_p99_rpm"]) for r in res.rows("idobc", 100.0, v))
    if h is None:
        return None, "not run"
    return bool(h and err[0] <= 10.0), f"100 %: {txt}; p99 per-state error {err[0]:.1f} RPM"


def _ranking(a: str, b: str) -> Judge:
    def judge(res: Results, v: str) -> tuple[bool | None, str]:
        for r in ranking_tests(res, v):
            if r["a"] == a and r["b"] == b and r["metric"] == "lockups_whole":
                p, n, note = r["pooled"]
                per = r["per"]
                means = ", ".join(f"{lv:g} %: {per[lv][3]:.1f} vs {per[lv][4]:.1f}" for lv in (25.0, 50.0, 100.0))
                return (None if math.isnan(p) else bool(p < 0.05)), f"lock-ups {means}; pooled p = {_p(p, note)} ({n})"
        return None, "not run"

    return judge


CLAIMS: tuple[tuple[str, str, str, Judge], ...] = (
    (
        "L542",
        "3.2b",
        "With 10 % and no canceller DA-DOPC loses the reference (slow Q/R)",
        _baseline_loses("dopc", 10.0),
    ),
    ("L542", "3.2b", "... the same at the fast Q/R", _baseline_loses("dopc_fast", 10.0)),
    (
        "L543-545",
        "3.4-3.5",
        "DA-DOPC (fast Q/R) stays in slip up to 25-50 %; 50 % is the most",
        _hold_all("dopc_fast", (25.0, 50.0), (100.0,)),
    ),
    (
        "L1103",
        "6.2-6.5 a",
        "DA-DOPC, slow Q/R 3e4: rejects 10 % and 25 %, locks up at 50 % and 100 %",
        _hold_all("dopc", (10.0, 25.0), (50.0, 100.0)),
    ),
    (
        "L1103",
        "6.2-6.5 b",
        "DA-DOPC, fast Q/R 15e15: rejects 10 % and 25 %, locks up at 50 % and 100 %",
        _hold_all("dopc_fast", (10.0, 25.0), (50.0, 100.0)),
    ),
    ("L1103", "6.2-6.5", "Slow Q/R rings after steps (overshoot), fast Q/R almost none", _ringing),
    (
        "L775",
        "4.14",
        "D-DOBC: without cancelling 10 % is uncontrollable, with cancelling tracking is kept",
        _both(_baseline_loses("ddobc", 10.0), _hold_all("ddobc", (10.0,))),
    ),
    (
        "L722-733",
        "4.5-4.9",
        "A weaker D-DOBC observer: estimate error ~10x larger (±100 vs ±10), slower tracking",
        _weak_fast,
    ),
    ("L771", "4.13", "D-DOBC at 50 %: the TCC closes several times", _hold_all("ddobc", (), (50.0,))),
    ("L1141", "6.6-6.9", "D-DOBC robust to 10 % and 25 %, fails at 100 %", _hold_all("ddobc", (10.0, 25.0), (100.0,))),
    ("L1141", "6.8", "D-DOBC marginal at 50 %: a lock-up at 4.5 s from the step overshoot", _marginal_50),
    (
        "L1034",
        "5.7",
        "Without noise rejection at 25 % slip mode is impossible (I-DOBC)",
        _baseline_loses("idobc", 25.0),
    ),
    ("L1053, L1160", "5.10-5.11, 6.10-6.11", "RLS tracks the disturbance better than LMS", _rls_vs_lms),
    ("L1066", "5.12", "The RLS cancellation rejects about 90 % of the disturbance (>= 80 % here)", _rejects_90),
    ("L1189", "6.15", "I-DOBC at 100 %: no lock-up, ~±5 RPM per-state cancellation error (<= 10 here)", _idobc_100),
    ("L1218", "6.12-6.15", "I-DOBC most robust: fewer lock-ups than D-DOBC (paired test)", _ranking("idobc", "ddobc")),
    ("L1218", "6.6-6.9", "... and D-DOBC fewer than DA-DOPC, slow Q/R", _ranking("ddobc", "dopc")),
    ("L1218", "6.6-6.9", "... and D-DOBC fewer than DA-DOPC, fast Q/R", _ranking("ddobc", "dopc_fast")),
)
"""(seed line, thesis figure, claim, judge(res, variant) -> (reproduced, measured numbers))."""


def _mark(ok: bool | None) -> str:
    return "not run" if ok is None else ("reproduced" if ok else "**not reproduced**")


def claims_markdown(res: Results, command: str, out: Path) -> str:
    """docs/study/thesis-claims.md: each claim of Chapters 3-7 judged under each variant."""
    from tcu.controllers.thesis import printed_rls_overflow_step

    lines = [
        "# The thesis' claims, reproduced on its own setup",
        "",
        f"Regenerate: `{command}` (tables and figures in `{out}`).",
        "",
        "Setup: the thesis' linear model (2.31) with B = I, C = I, every state measured without noise, no",
        "actuator limit, the scenario of Section 3.3 (300 RPM slip, slip control from 4 s: 50 -> 40 -> 25 RPM),",
        f"disturbance reading `{res.reading}` (`{out}/calibration.md`), {res.seeds} seeds per cell, each seed the",
        "same disturbance realisation for every controller. A cell *holds* when at most 10 % of its seeds have a",
        "lock-up (slip < 5 RPM) anywhere in the controlled window, engagement transient included; numbers are",
        "mean ± 95 % t-interval of lock-ups per run. `printed` = the designs as the thesis prints them,",
        "`tuned` = the project's designs (deviation table in `README-section.md`); the no-cancellation",
        "baselines are one design (printed, cancellation removed) and are listed under both.",
        "",
        "| seed line | thesis fig. | claim | printed: measured | printed | tuned: measured | tuned |",
        "|---|---|---|---|---|---|---|",
    ]
    for line, fig, text, judge in CLAIMS:
        cells = []
        for v in ("printed", "tuned"):
            if v not in res.variants:
                cells += ["not run", "not run"]
                continue
            ok, txt = judge(res, v)
            cells += [txt, _mark(ok)]
        lines.append(f"| {line} | {fig} | {text} | " + " | ".join(cells) + " |")
    lines += ["", "## Calibration statements (all readings)", ""]
    for line, fig, text, judge in STATEMENTS[:NO_CANCEL_STATEMENTS]:
        ok, txt = judge(res, res.reading)
        lines.append(f"* {line} ({fig}), {text}: {_mark(ok)} under `{res.reading}` -- {txt}.")
    n = printed_rls_overflow_step()
    lines += [
        "",
        "## What cannot run as printed, and what runs instead",
        "",
        f"* RLS covariance (5.33) as printed (`+`): with P(-1) = 1e9 it overflows to inf at step {n} "
        "(measured, regressor 1_f = 1/p), after which the estimate is NaN. The printed variant runs the",
        "  textbook sign with lambda = 1.",
        "* D-DOBC observer (4.5) with L0 = [L; 0] runs, but its disturbance estimate is driven by nothing",
        "  (the d-row of (4.15) is autonomous): the printed D-DOBC is its own no-cancellation baseline.",
        "* UIO (5.2)-(5.15) in the thesis form is degenerate (C = I: G = I, Y = 0, x_bar = y).",
        "* DA-DOPC (3.14) is printed with (R - B^T C^T Q C B)^-1; the minimum of (3.3) needs `+`; (3.15)'s B^+",
        "  is read as B_bar^+ so that (3.17) holds. The printed LMS gain must stay below dt²/(R + dt²) (0.029 at",
        "  Q/R 3e4) for the slow design to be stable; mu = 0.01 is used for both Q/R.",
        "",
        "Not claims of ours: the nonlinear emulator's rows of the older sweep applied d to the vehicle (our",
        "choice); they are not evidence for or against the thesis and are not repeated here.",
    ]
    return "\n".join(lines) + "\n"


def readme_section(res: Results, command: str) -> str:
    """The README section the lead pastes: deviations of ``tuned`` from ``printed``, the calibration
    decision and the regenerate commands."""
    lines = [
        "### The thesis study (`tcc-study thesis`)",
        "",
        "The thesis' Chapter 3-6 study on its own setup (linear model, B = I, C = I), with every controller",
        "as printed and as tuned here. Regenerate docs/study/thesis and docs/study/thesis-claims.md:",
        "",
        "    tcc-study thesis            # 10 seeds per cell, 2 workers",
        "    tcc-study thesis --quick    # 2 seeds, half the sensitivity grid (CI)",
        "",
        f"**Calibration.** The disturbance level runs under the reading `{CHOSEN_READING}`: 3σ of each channel",
        "of d in (2.47) is L % of that state's RPM number, in the model's rad/s² (9.55x the earlier `accel`",
        "reading, where 3σ was L % of the state per second). It is chosen on the thesis' no-cancellation",
        "statements (docs/study/thesis/calibration.md lists each candidate reading against each statement,",
        "measured); `--disturbance-reading accel|rpm-number|per-sample|speed|accel-x<K>` selects another.",
        "",
        "**Deviations of `tuned` from `printed`** (tcu/controllers/thesis.py):",
        "",
        "| controller | printed (thesis) | tuned (project) | why |",
        "|---|---|---|---|",
        "| D-DOBC | observer (4.5) with L0 = [L; 0], state poles -200/-220/-240 rad/s | full augmented gain, six"
        " poles -200...-300 rad/s | with L0 = [L; 0] nothing drives d_hat: the printed design cannot cancel |",
        "| D-DOBC, I-DOBC | model with E (engine/load torques), d_hat(0) = 0 | fluid-only e, torques estimated"
        " as part of d, d_hat(0) = lumped equilibrium | the tuned cores are the project's shared cores |",
        "| I-DOBC | RLS with lambda = 1 ((5.33) with the sign corrected) | RLS lambda = 0.8 per ms |"
        " lambda = 1 converges to the mean of d and cancels nothing time-varying; (5.33) as printed overflows |",
        "| I-DOBC (LMS) | theta += mu e, mu = 20 (per-step gain mu/p = 0.02) | normalised LMS, mu = 0.2 per ms"
        " | tuned mu = 1 - lambda makes it the same estimator as the tuned RLS (by construction) |",
        "| DA-DOPC | OSA (3.14) on the disturbance-free model + full cancellation (3.15) u - B_bar^+ d_hat,"
        " LMS on the tracking error, mu = 0.01 | d_hat inside the prediction of (3.14), mu = 0.05 |"
        " the tuned form has no (3.15) term; the printed form needs mu < 0.029 to be stable at Q/R 3e4 |",
        "| DA-DOPC | Q/R 3e4 and 15e15 (both run: `dopc`, `dopc_fast`) | same two | - |",
        "| I-DOBC UIO | degenerate with C = I (x_bar = y) | same | stated, not changed |",
        "| PI | not in the thesis | bandwidth 20 rad/s, damping 0.9 | industry baseline, same in both |",
        "",
        "Poles the thesis does not print are the tuned ones in both variants (feedback -20/-25/-30 rad/s,"
        " SVF pole 1000 rad/s).",
    ]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ CLI


def add_thesis_parser(subparsers: Any) -> None:
    """Add the ``thesis`` subcommand to ``tcc-study``'s subparsers."""
    p = subparsers.add_parser("thesis", help="the thesis' Chapter 3-6 study on its own setup (docs/study/thesis)")
    p.add_argument("--quick", action="store_true", help="2 seeds, half the sensitivity grid (CI, < 5 min)")
    p.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"folder for tables and figures (default {DEFAULT_OUT})"
    )
    p.add_argument("--claims", type=Path, help=f"claims file (default {DEFAULT_CLAIMS} with the default --out)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--seeds", type=int, help="seeds per cell (default 10, 2 with --quick)")
    p.add_argument("--variant", choices=("printed", "tuned", "both"), default="both")
    p.add_argument(
        "--disturbance-reading",
        default=CHOSEN_READING,
        metavar="NAME",
        help=f"{', '.join(READINGS)} or accel-x<K> (default {CHOSEN_READING})",
    )
    p.set_defaults(func=cmd_thesis)


def cmd_thesis(args: argparse.Namespace) -> int:
    seeds = args.seeds if args.seeds is not None else (2 if args.quick else 10)
    variants: tuple[str, ...] = ("printed", "tuned") if args.variant == "both" else (args.variant,)
    claims = args.claims
    if claims is None:
        claims = DEFAULT_CLAIMS if Path(args.out) == DEFAULT_OUT else Path(args.out) / "thesis-claims.md"
    parts = ["tcc-study thesis"]
    if args.quick:
        parts.append("--quick")
    if Path(args.out) != DEFAULT_OUT:
        parts.append(f"--out {args.out}")
    if args.seeds is not None:
        parts.append(f"--seeds {args.seeds}")
    if args.variant != "both":
        parts.append(f"--variant {args.variant}")
    if args.disturbance_reading != CHOSEN_READING:
        parts.append(f"--disturbance-reading {args.disturbance_reading}")
    t0 = time.perf_counter()
    workers = max(1, min(args.workers, os.cpu_count() or 1)) if args.workers >= 1 else args.workers
    run_study(
        Path(args.out), seeds, variants, args.disturbance_reading, args.quick, workers, Path(claims), " ".join(parts)
    )
    print(f"tcc-study thesis: {time.perf_counter() - t0:.0f} s -> {args.out}, {claims}")
    return 0

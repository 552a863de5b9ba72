"""Print the control-quality figures the README quotes, measured afresh (lockstep, seeded).

    python tools/readme_figures.py            # ~2 min on 2 cores
    python tools/readme_figures.py --study docs/study/physical/results.csv   # + the study summary

Sections: the loop margins of every design; the steady hold's low-passed error split into the firing
band and the control band (why a 0.5 RPM target is out of reach for the metric as defined); the
tip-in with a 30 %-weak clutch on the first drive, from a stored calibration and without learning;
an unknown load against the same load reported at once; the lock-up budget of the unknown-torque
events (how much of the slip's dip lies above every loop's crossover); the measurement issue #13 opened
with, on the project's K-factor plant; the tipout recovery; the firing notch at low engine speed; the
summary of the
physical-disturbance study per condition and controller.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import defaultdict
from unittest.mock import patch

import numpy as np

from tcc_shared.physics.params import ClutchParams
from tcc_tools.metrics import lowpass
from tcc_tools.runner import RunSpec, run_closed_loop
from tcu.controllers.slip import CONTROLLERS

NOMINAL_GAIN = ClutchParams().torque_per_newton * ClutchParams().piston_area
"""N·m/Pa above the kiss point: the TCU's nominal clutch."""


def margins() -> None:
    from tcc_tools.margins import margins as loop_margins

    print("## margins (nominal model + actuator + driveline compliance)")
    for c in CONTROLLERS:
        m = loop_margins(c)
        print(
            f"{c:6s} crossover {m.crossover_rad_s:5.1f} rad/s  PM {m.phase_margin_deg:5.1f} deg  "
            f"GM {m.gain_margin_db:5.1f} dB"
        )


def _lp_error_after_entry(d: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The 5 Hz low-passed slip error from the TCU's first SLIP tick on, and the mask of its samples from
    2 s after that entry (the metric set's steady window, without its end at an event)."""
    t = d["t"]
    start = int(np.flatnonzero(d["mode"] == 2)[0])
    lp = lowpass((d["pump_rpm"] - d["turbine_rpm"] - d["target_rpm"])[start:], t[start:])
    return lp, t[start:] >= t[start] + 2.0


def steady_floor() -> None:
    """Steady hold, no event: how much of the 5 Hz low-passed error is firing ripple let through."""
    print("## steady hold (scenario hold, no event, seed 0): 5 Hz LP error from 2 s after entry to 8 s")
    for c in CONTROLLERS:
        r = run_closed_loop(RunSpec(controller=c, scenario="hold"))
        lp, w = _lp_error_after_entry(r.data)
        x = lp[w] - lp[w].mean()
        spec = np.fft.rfft(x)
        f = np.fft.rfftfreq(len(x), 1e-3)
        low = np.fft.irfft(np.where(f < 20.0, spec, 0.0), len(x))
        high = np.fft.irfft(np.where(f >= 20.0, spec, 0.0), len(x))
        rms = float(np.sqrt(np.mean(lp[w] ** 2)))
        print(
            f"{c:6s} LP RMS {rms:.2f} RPM, mean {lp[w].mean():+.2f}; of it below 20 Hz {np.sqrt(np.mean(low**2)):.2f}, "
            f"firing band >= 20 Hz {np.sqrt(np.mean(high**2)):.2f} RPM"
        )


def _with_adaptation(learn: bool) -> type:
    import dataclasses

    from tcu.service import TcuCore

    class Tcu(TcuCore):
        def __init__(self, config, contract):  # type: ignore[no-untyped-def]
            control = dataclasses.replace(config.control, adaptation=learn)
            super().__init__(dataclasses.replace(config, control=control), contract)

    return Tcu


def tipin_weak_clutch() -> None:
    """The tip-in on a 30 %-weak clutch: on the first drive (the slope is not identifiable in a held slip,
    only the level is learned before the event), from the calibration a previous drive with a tip-in and a
    tip-out stored, and without adaptation; the same tip-in over 0.8 s from the stored calibration; and on
    the nominal clutch, with and without the ECM's lag on ENGINE_TORQUE (what the latency costs)."""
    import tcc_tools.runner as runner

    print("## tip-in 30 N m / 0.2 s at 4 s, clutch 30 % weak from t = 0 (hold, seed 0): 5 Hz LP peak, RPM")
    weak = "friction:start=0,end=0.001,scale=0.7"
    events = (weak, "tipin")
    for c in CONTROLLERS:
        learning = RunSpec(
            controller=c, scenario="hold", duration=10.0, disturbances=(weak, "tipin:at=4", "tipout:at=7")
        )
        stored = run_closed_loop(learning, keep_nodes=True).tcu
        assert stored is not None
        cal = stored.calibration
        first = run_closed_loop(RunSpec(controller=c, scenario="hold", disturbances=events)).metrics
        after = run_closed_loop(RunSpec(controller=c, scenario="hold", disturbances=events, calibration=cal)).metrics
        slow = (weak, "tipin:rise=0.8")
        ramp = run_closed_loop(RunSpec(controller=c, scenario="hold", disturbances=slow, calibration=cal)).metrics
        with patch.object(runner, "TcuCore", _with_adaptation(False)):
            off = run_closed_loop(RunSpec(controller=c, scenario="hold", disturbances=events)).metrics
        print(
            f"{c:6s} first drive {first['event_peak_dev_lp_rpm']:.1f}, from the stored calibration "
            f"{after['event_peak_dev_lp_rpm']:.1f} (gain {100 * (cal.torque_per_pa / NOMINAL_GAIN - 1):+.0f} %, "
            f"kiss {cal.kiss_pa / 1e3:.1f} kPa), without adaptation {off['event_peak_dev_lp_rpm']:.1f}; "
            f"over 0.8 s from the stored calibration {ramp['event_peak_dev_lp_rpm']:.1f}"
        )
    print("## the same tip-in on the nominal clutch: with ENGINE_TORQUE's ECM lag, and reported without it")
    for c in CONTROLLERS:
        lagged = run_closed_loop(RunSpec(controller=c, scenario="hold", disturbances=("tipin",))).metrics
        with patch.object(runner, "EmulatorCore", _ecm_lag(0.0)):
            prompt = run_closed_loop(RunSpec(controller=c, scenario="hold", disturbances=("tipin",))).metrics
        print(
            f"{c:6s} nominal clutch {lagged['event_peak_dev_lp_rpm']:.1f}, "
            f"ENGINE_TORQUE without the ECM lag {prompt['event_peak_dev_lp_rpm']:.1f}"
        )


def _ecm_lag(lag: float) -> type:
    import dataclasses

    from plant_emulator.service import EmulatorCore

    class Emulator(EmulatorCore):
        def __init__(self, config, contract):  # type: ignore[no-untyped-def]
            super().__init__(dataclasses.replace(config, ecm_lag=lag), contract)

    return Emulator


def unknown_against_told() -> None:
    """The A/C load (15 N m on the pump shaft in 20 ms, unreported) against the same torque change told to
    the TCU at once (a -15 N m tip-out in 20 ms, ENGINE_TORQUE without lag): what knowing the torque is
    worth, and so what is left to gain on an unknown one."""
    import tcc_tools.runner as runner

    print("## unknown 15 N m load vs the same change reported at once (hold, seed 0): 5 Hz LP / raw peak, RPM")
    for c in CONTROLLERS:
        unknown = run_closed_loop(RunSpec(controller=c, scenario="hold", disturbances=("accessory",))).metrics
        with patch.object(runner, "EmulatorCore", _ecm_lag(0.0)):
            told = run_closed_loop(
                RunSpec(controller=c, scenario="hold", disturbances=("tipout:delta=-15,rise=0.02",))
            ).metrics
        print(
            f"{c:6s} unknown {unknown['event_peak_dev_lp_rpm']:.1f} / {unknown['event_peak_dev_rpm']:.1f}, "
            f"told {told['event_peak_dev_lp_rpm']:.1f} / {told['event_peak_dev_rpm']:.1f}"
        )


def lockup_budget() -> None:
    """Why the unknown-torque events lock up at a 40 RPM target: the true slip error split, zero-phase,
    at the fastest design's crossover -- above it no loop attenuates anything (|S| >= 1), so that part's
    dip is spent before control acts.  An in-band deviation within what is left of the target minus the
    5 RPM lock-up band cannot lock up whatever the two parts' phase (sufficient, not necessary: their
    dips need not coincide)."""
    from tcc_tools.margins import margins as loop_margins
    from tcc_tools.metrics import LOCKUP_RPM

    split_hz = max(loop_margins(c).crossover_rad_s for c in CONTROLLERS) / (2 * math.pi)
    print(f"## lock-up budget (hold, nominal plant, seed 0; split at the fastest crossover, {split_hz:.1f} Hz)")
    for dist in ("accessory", "misfire"):
        for c in CONTROLLERS:
            r = run_closed_loop(RunSpec(controller=c, scenario="hold", disturbances=(dist,)))
            d = r.data
            t = d["t"]
            err = d["pump_rpm"] - d["turbine_rpm"] - d["target_rpm"]
            spec = np.fft.rfft(err)
            f = np.fft.rfftfreq(len(err), 1e-3)
            low = np.fft.irfft(np.where(f < split_hz, spec, 0.0), len(err))
            high = err - low
            before, during = (t >= 3.0) & (t < 4.0), (t >= 4.0) & (t < 6.5)
            target = float(np.median(d["target_rpm"][during]))
            allowed = target - LOCKUP_RPM + float(high[during].min())
            print(
                f"{dist:9s} {c:6s} above-band dip {high[before].min():6.1f} before, {high[during].min():6.1f} in the "
                f"event; in-band deviation safe at any phase {allowed:5.1f}, reached {low[during].min():6.1f} RPM; "
                f"lock-ups {r.metrics['lockup_events']}"
            )


def supplier_table() -> None:
    """The measurement issue #13 opened with (an outside K-factor plant, the thesis slip profile 50 -> 40
    -> 25 RPM, no event; tracking RMS of the 5 Hz low-passed error from take-over + 2 s, per gas pulse
    ratio), repeated on the project's K-factor plant with its engine's gas pulse ratio set."""
    import dataclasses

    import plant_emulator.kfactor as kfactor

    print("## thesis profile on the K-factor plant (seeds 0-1): 5 Hz LP RMS from take-over + 2 s, RPM")
    base = kfactor.PARAMS
    for ratio in (0.3, 0.6, 1.0):
        engine = dataclasses.replace(base.engine, gas_pulse_ratio=ratio)
        cells = []
        with patch.object(kfactor, "PARAMS", dataclasses.replace(base, engine=engine)):
            for c in CONTROLLERS:
                rms, lockups = [], 0
                for seed in (0, 1):
                    r = run_closed_loop(RunSpec(controller=c, scenario="thesis", plant="kfactor", seed=seed))
                    lp, w = _lp_error_after_entry(r.data)
                    rms.append(float(np.sqrt(np.mean(lp[w] ** 2))))
                    lockups += r.metrics["lockup_events"] + r.metrics["failsafe_entries"]
                cells.append(f"{c} {np.mean(rms):.2f}" + (f" ({lockups} lock-ups/fail-safe)" if lockups else ""))
        print(f"gas pulse ratio {ratio}: " + ", ".join(cells))


def tipout() -> None:
    print("## tipout scenario (10 %, seed 0): slip (50 ms mean) back within 20 RPM of target after the tip-in")
    for c in CONTROLLERS:
        r = run_closed_loop(RunSpec(controller=c, level_pct=10.0, seed=0, scenario="tipout"))
        d = r.data
        n = 50
        slip = np.convolve(d["pump_rpm"] - d["turbine_rpm"], np.ones(n) / n, mode="valid")
        t = d["t"][n - 1 :]
        off = np.flatnonzero((t >= 5.0) & (np.abs(slip - 50.0) >= 20.0))
        coast = (d["t"] > 3.3) & (d["t"] < 5.0)
        back = t[off[-1]] if off.size else 5.0
        print(
            f"{c:6s} coast at {d['pump_rpm'][coast].min():.0f} RPM, back at {back:.2f} s, "
            f"fail-safe {r.metrics['failsafe_entries']}"
        )


def _without_notch() -> object:
    """A patch of the TCU's controller factory that builds every controller with the firing notch off."""
    import dataclasses

    import tcu.service as service
    from tcu.controllers.slip import ControllerConfig

    original = service.make_slip_controller

    def without(name, nominal=None, config=None, calibration=None):
        cfg = dataclasses.replace(config or ControllerConfig(), firing_notch_max_hz=0.0)
        return original(name, nominal, cfg, calibration)

    return patch.object(service, "make_slip_controller", without)


def _off_and_on(spec: RunSpec) -> tuple[dict, dict]:
    """The metric set of ``spec`` without and with the firing notch."""
    with _without_notch():  # type: ignore[attr-defined]
        m0 = run_closed_loop(spec).metrics
    return m0, run_closed_loop(spec).metrics


def low_rpm() -> None:
    """The firing notch: a held slip at ~690 RPM (``low_rpm``), each controller with and without it, the
    nominal loops' sensitivity there, and lock-ups summed over more low-speed conditions."""
    import json
    import tempfile
    from pathlib import Path

    from tcc_tools.margins import sensitivity
    from tcu.controllers.slip import ControllerConfig

    print("## low_rpm scenario (engine ~690 RPM, firing ~23 Hz): without -> with the firing notch")
    print("   lock-ups, 5 Hz LP steady RMS and mean (RPM); nominal seed 0, A/C load at 4 s, mismatch30 seeds 1-3")
    off = ControllerConfig(firing_notch_max_hz=0.0)
    f = np.linspace(1.0, 150.0, 450)
    for c in CONTROLLERS:
        cells = []
        for label, spec in (
            ("nominal", RunSpec(controller=c, scenario="low_rpm")),
            ("A/C", RunSpec(controller=c, scenario="low_rpm", disturbances=("accessory",))),
            *((f"mm30 s{k}", RunSpec(controller=c, scenario="low_rpm", mismatch_pct=30.0, seed=k)) for k in (1, 2, 3)),
        ):
            m0, m1 = _off_and_on(spec)
            cells.append(
                f"{label} {m0['lockup_events']}->{m1['lockup_events']} "
                f"{m0['steady_rms_lp_rpm']:.2f}->{m1['steady_rms_lp_rpm']:.2f} "
                f"({m0['steady_mean_rpm']:+.2f}->{m1['steady_mean_rpm']:+.2f})"
            )
        s0 = sensitivity(c, np.append(f, 23.0), config=off, pump_rpm=690.0)
        s1 = sensitivity(c, np.append(f, 23.0), pump_rpm=690.0)
        print(
            f"{c:6s} |S| at 23 Hz {s0[-1]:.2f}->{s1[-1]:.2f}, peak {s0[:-1].max():.2f}->{s1[:-1].max():.2f}; "
            + "; ".join(cells)
        )
    print("   more low-speed conditions: targets 20 and 80 RPM at ~690 RPM, 40 RPM at ~790 RPM; tip-in, misfire,")
    print("   tip-out at ~690 RPM; mismatch30 seeds 5, 6, 8, 9; lock-ups summed, worst LP RMS without -> with")
    with tempfile.TemporaryDirectory() as tmp:
        files = {}
        for name, rpm, target in (("lr20", 900, 20), ("lr80", 900, 80), ("lr790", 1000, 40)):
            scenario = json.loads((Path(__file__).parents[1] / "plant_emulator/scenarios/low_rpm.json").read_text())
            scenario.update(name=name, initial_pump_rpm=rpm, slip_target=[[0.0, target]])
            files[name] = str(Path(tmp) / f"{name}.json")
            Path(files[name]).write_text(json.dumps(scenario))
        for c in CONTROLLERS:
            specs = [RunSpec(controller=c, scenario=path) for path in files.values()]
            specs += [
                RunSpec(controller=c, scenario="low_rpm", disturbances=(d,)) for d in ("tipin", "misfire", "tipout")
            ]
            specs += [RunSpec(controller=c, scenario="low_rpm", mismatch_pct=30.0, seed=k) for k in (5, 6, 8, 9)]
            pairs = [_off_and_on(spec) for spec in specs]
            locks = [sum(m[i]["lockup_events"] for m in pairs) for i in (0, 1)]
            worst = [max(m[i]["steady_rms_lp_rpm"] for m in pairs) for i in (0, 1)]
            worse = sum(m[1]["lockup_events"] > m[0]["lockup_events"] for m in pairs)
            print(
                f"{c:6s} {len(specs)} runs: lock-ups {locks[0]} -> {locks[1]}, worst LP RMS {worst[0]:.2f} -> "
                f"{worst[1]:.2f}, runs with more lock-ups {worse}"
            )


def _finite_mean(values: list[float]) -> float:
    x = np.array(values)
    return float(x[np.isfinite(x)].mean())


def study(path: str) -> None:
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    keys = ("event_peak_dev_lp_rpm", "event_recovery_s", "lockup_events", "steady_mean_rpm", "steady_rms_lp_rpm")
    print(f"## study summary ({path}): mean over disturbances and seeds; lock-ups summed")
    agg: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        for k in keys:
            v = float(r[k]) if r[k] not in ("", "nan") else math.nan
            agg[(r["condition"], r["controller"])][k].append(v)
    for (cond, c), vals in agg.items():
        cells = []
        for k in keys:
            v = np.array(vals[k])
            v = v[np.isfinite(v)]
            cells.append(f"{k} {(v.sum() if k == 'lockup_events' else v.mean()) if len(v) else math.nan:.2f}")
        print(f"{cond:11s} {c:6s} " + ", ".join(cells))
    print("## the README's table: lock-ups summed · mean LP peak, RPM · mean recovery, s · mean steady error, RPM")
    print("| plant | I-DOBC | D-DOBC | DA-DOPC | PI |\n|---|---|---|---|---|")
    for cond in dict.fromkeys(r["condition"] for r in rows):
        cells = []
        for c in CONTROLLERS:
            vals = agg[(cond, c)]
            locks = int(np.nansum(vals["lockup_events"]))
            cells.append(
                f"{locks} · {_finite_mean(vals['event_peak_dev_lp_rpm']):.1f} · "
                f"{_finite_mean(vals['event_recovery_s']):.2f} · {_finite_mean(vals['steady_mean_rpm']):+.2f}"
            )
        print(f"| {cond} | " + " | ".join(cells) + " |")
    print("## unknown-torque events: I-DOBC / PI ratio of peak LP deviation and recovery, per condition")
    for cond in dict.fromkeys(r["condition"] for r in rows):
        for dist in ("accessory", "misfire"):
            sel = {
                c: [r for r in rows if r["condition"] == cond and r["disturbance"] == dist and r["controller"] == c]
                for c in ("idobc", "pi")
            }
            if not all(sel.values()):
                continue
            peak = {c: np.mean([float(r["event_peak_dev_lp_rpm"]) for r in v]) for c, v in sel.items()}
            rec = {c: np.mean([float(r["event_recovery_s"]) for r in v]) for c, v in sel.items()}
            print(
                f"{cond:11s} {dist:9s} peak {peak['idobc']:.1f}/{peak['pi']:.1f} = {peak['idobc'] / peak['pi']:.2f}, "
                f"recovery {rec['idobc']:.2f}/{rec['pi']:.2f} s"
            )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--study", metavar="CSV", help="summarise a physical-study results.csv too")
    p.add_argument(
        "--only",
        choices=("margins", "steady", "tipin", "unknown", "lockup", "supplier", "tipout", "low_rpm", "study"),
        help="one section",
    )
    args = p.parse_args(argv)
    sections = {
        "margins": margins,
        "steady": steady_floor,
        "tipin": tipin_weak_clutch,
        "unknown": unknown_against_told,
        "lockup": lockup_budget,
        "supplier": supplier_table,
        "tipout": tipout,
        "low_rpm": low_rpm,
    }
    for name, fn in sections.items():
        if args.only in (None, name):
            fn()
    if args.study and args.only in (None, "study"):
        study(args.study)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``tcc-study`` -- closed-loop runs and controller studies.

    tcc-study run --controller NAME [--disturbance NAME[:k=v,...]]... [--plant nominal|kfactor] [--json]
    tcc-study sweep [--controllers ...] [--disturbances ...] [--conditions ...] [--seeds N] --out DIR
    tcc-study levels [--levels ...] [--plants thesis,nonlinear] --out DIR   (the thesis' abstract level)
    tcc-study disturbances --list
    tcc-study margins [--design]
    tcc-study thesis [--quick] [--variant printed|tuned|both]
    tcc-study faults --list

``run`` is the TCU and the plant emulator on an in-process bus in lockstep (the same service code as
the two console commands, through the DBC and the bus; ``--bus virtual`` for python-can's own).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import Any

from tcc_shared.errors import ConfigError, TccError
from tcc_tools.metrics import EVENT_METRICS, PHASE_METRICS
from tcu.controllers.slip import CONTROLLERS

METRIC_ORDER = (*PHASE_METRICS, "pressure_max_kpa", "tick_us_median", "realtime_factor")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def _check_output(path: str | None, what: str, suffixes: tuple[str, ...] | None = None) -> None:
    """Refuse an output path before the run: a missing folder or an unknown extension."""
    if path is None:
        return
    from pathlib import Path

    p = Path(path)
    if not p.parent.is_dir():
        raise ConfigError(f"{what} {path}: folder {p.parent} does not exist")
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise ConfigError(f"{what} {path}: unknown extension; use one of {', '.join(suffixes)}")


def cmd_run(args: argparse.Namespace) -> int:
    from tcc_tools.runner import RunSpec, run_closed_loop
    from tcu.cli import load_calibration

    _check_output(args.plot, "--plot", (".png", ".pdf", ".svg"))
    _check_output(args.trace, "--trace")
    calibration = load_calibration(args.calibration, args.controller)
    spec = RunSpec(
        controller=args.controller,
        level_pct=args.level,
        seed=args.seed,
        scenario=args.scenario,
        duration=args.duration,
        mismatch_pct=args.mismatch,
        torque_signal_error_pct=args.torque_signal_error,
        cancellation=args.cancellation,
        faults=args.faults,
        disturbances=tuple(args.disturbance or ()),
        plant=args.plant,
        calibration=calibration,
        uds=args.uds,
    )
    result = run_closed_loop(spec, trace=args.trace, keep_nodes=True, bus=args.bus)
    m = result.metrics
    if result.tcu is not None:
        cal = result.tcu.calibration
        m["clutch_calibration"] = {
            "torque_per_pa": cal.torque_per_pa,
            "kiss_kpa": cal.kiss_pa / 1e3,
            "updates": cal.updates,
            "reference_lag_s": cal.reference_lag,
        }
        if args.calibration:
            cal.save(args.calibration)
    if args.plot:
        from tcc_tools.plots import plot_run

        plot_run(result.data, args.plot, title=f"{args.controller}, {args.level:g} % disturbance, seed {args.seed}")
    if args.json:
        print(json.dumps(m, sort_keys=False, default=float))
    else:
        print(
            f"{m['controller']}  level {m['level_pct']:g} %  seed {m['seed']}  scenario {m['scenario']}  "
            f"{m['duration_s']:g} s simulated, engaged at {_fmt(m['engaged_at_s'])} s"
        )
        for k in METRIC_ORDER:
            print(f"  {k:<20} {_fmt(m[k])}")
        for k in ("steady_mean_rpm", "steady_rms_lp_rpm", "clutch_energy_kj"):
            print(f"  {k:<20} {_fmt(m[k])}")
        if m.get("clutch_overloads"):
            print(f"  clutch_overloads     {m['clutch_overloads']} (thermal protection opened the clutch)")
        if m.get("failsafe_entries"):
            causes = ", ".join(f"{name} {n}" for name, n in m.get("failsafe_causes", {}).items())
            print(f"  failsafe_entries     {m['failsafe_entries']} (clutch released; causes: {causes})")
        for i, ev in enumerate(m.get("events", [])):
            print(f"  event {i} at {ev['onset_s']:g} s: " + ", ".join(f"{k} {_fmt(ev[k])}" for k in EVENT_METRICS))
        size = m.get("level_size_nm_rms")
        if size:
            print(
                f"  abstract level       {args.level:g} % = {size['pump_nm_rms']:.1f} N·m RMS on the pump shaft, "
                f"{size['turbine_and_vehicle_nm_rms']:.0f} N·m RMS on turbine + vehicle (not a physical disturbance)"
            )
        if m.get("disturbances"):
            print(f"  disturbances         {', '.join(m['disturbances'])}")
        learned = m.get("clutch_calibration")
        if learned:
            print(
                f"  clutch calibration   {learned['torque_per_pa'] * 1e4:.3f}e-4 N·m/Pa, kiss "
                f"{learned['kiss_kpa']:.1f} kPa ({learned['updates']} updates)"
                + (
                    f", target-ramp lag {learned['reference_lag_s'] * 1e3:.0f} ms"
                    if learned.get("reference_lag_s") is not None
                    else ""
                )
                + (f" -> {args.calibration}" if args.calibration else "")
            )
        if m.get("rejected_frames"):
            print(f"  rejected frames      {m['rejected_frames']}")
        if m.get("uds"):
            u = m["uds"]
            print(f"  uds session          {u['requests']} requests, {u['positive']} positive, {u['negative']} neg.")
        if args.trace:
            print(f"  trace                {args.trace}")
        if args.plot:
            print(f"  plot                 {args.plot}")
    return 0


def _csv_floats(text: str, what: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{what}: expected finite numbers, got {text!r}")
    return vals


def _names(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def cmd_sweep(args: argparse.Namespace) -> int:
    from tcc_tools.physical_study import StudySpec, run_study
    from tcu.controllers.registry import resolve

    controllers = _names(args.controllers)
    if not controllers:
        raise ConfigError(f"--controllers: none given; choose from {', '.join(CONTROLLERS)}")
    for c in controllers:  # built-ins, registered plug-ins and MODULE:CLASS; one-line error otherwise
        if c not in CONTROLLERS:
            try:
                resolve(c)
            except ConfigError as exc:
                raise ConfigError(f"--controllers: {exc}") from None
    spec = StudySpec(
        controllers=controllers,
        disturbances=_names(args.disturbances),
        conditions=_names(args.conditions),
        seeds=args.seeds,
        duration=args.duration or 7.0,
    )
    if args.figures_only:
        from tcc_tools.physical_study import write_study_figures

        paths = write_study_figures(spec, args.out, workers=args.workers)
        print(f"tcc-study: {len(paths)} figures -> {args.out}")
        return 0
    command = "tcc-study sweep " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["sweep"] else None
    rows = run_study(spec, args.out, workers=args.workers, progress=not args.no_progress, command=command)
    print(f"tcc-study: {len(rows)} runs -> {args.out}/results.csv, table.md, event_*.png")
    return 0


def cmd_margins(args: argparse.Namespace) -> int:
    import numpy as np

    from tcc_tools.margins import GM_TARGET, KNOBS, PM_RULE, PM_TARGET, design_bandwidth, margins, sensitivity
    from tcu.controllers.slip import ControllerConfig

    rpm = args.pump_rpm
    if not (math.isfinite(rpm) and 300.0 <= rpm <= 7000.0):
        raise ConfigError(f"--pump-rpm must be within 300..7000 RPM, got {rpm:g}")
    f_fire = ControllerConfig().firings_per_rev * rpm / 60.0
    grid = np.append(np.linspace(1.0, 150.0, 450), f_fire)
    print(
        f"at {rpm:g} RPM (firing {f_fire:.1f} Hz); nominal model + actuator + driveline\n"
        "controller  crossover rad/s  phase margin deg  gain margin dB  peak |S| (Hz)  |S| at firing"
    )
    for name in CONTROLLERS:
        m = margins(name, pump_rpm=rpm)
        s = sensitivity(name, grid, pump_rpm=rpm)
        i = int(np.argmax(s[:-1]))
        print(
            f"{name:<11} {m.crossover_rad_s:>15.1f} {m.phase_margin_deg:>17.1f} {m.gain_margin_db:>15.1f}"
            f" {s[i]:>8.2f} ({grid[i]:4.1f}) {s[-1]:>13.2f}"
        )
    if args.design:
        print(f"design rule: the fastest loop with >= {GM_TARGET:g} dB and >= {PM_TARGET:g} deg (DA-DOPC: gain only)")
        for design in KNOBS:
            value, m = design_bandwidth(design)
            knob = ", ".join(f"{k} = {_rounded(v)}" for k, v in KNOBS[design][0](round(value, 2)).items())
            pm = PM_RULE.get(design, PM_TARGET)
            print(
                f"  {design:<6} {knob}: crossover {m.crossover_rad_s:.1f} rad/s, PM {m.phase_margin_deg:.1f} deg "
                f"(rule {pm:g}), GM {m.gain_margin_db:.1f} dB"
            )
    return 0


def cmd_disturbances(args: argparse.Namespace) -> int:
    from plant_emulator.events import catalogue_lines

    for line in catalogue_lines():
        print(line)
    return 0


def cmd_levels(args: argparse.Namespace) -> int:
    from tcc_tools.sweep import SweepSpec, run_sweep

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad or not controllers:
        raise ConfigError(f"--controllers: unknown {bad}; choose from {', '.join(CONTROLLERS)}")
    plants = [p.strip() for p in args.plants.split(",") if p.strip()]
    if not plants or any(p not in ("thesis", "nonlinear") for p in plants):
        raise ConfigError("--plants: choose from thesis, nonlinear")
    if args.seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    spec = SweepSpec(
        controllers=tuple(controllers),
        levels=tuple(_csv_floats(args.levels, "--levels")),
        seeds=args.seeds,
        plants=tuple(plants),
        mismatch_pct=args.mismatch,
        torque_signal_errors=tuple(_csv_floats(args.torque_signal_errors, "--torque-signal-errors")),
        duration=args.duration,
    )
    if args.workers < 0:
        raise ConfigError("--workers must be >= 0 (0: one per core)")
    command = "tcc-study levels " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["levels"] else None
    rows = run_sweep(
        spec, args.out, workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress, command=command
    )
    print(f"tcc-study: {len(rows)} runs -> {args.out}/results.csv, table.md, figures")
    return 0


def cmd_inject(args: argparse.Namespace) -> int:
    from plant_emulator.faults import run_injector_node
    from tcc_shared.contract.codec import Contract
    from tcc_shared.node.bus import open_bus

    contract = Contract(args.dbc)
    bus = open_bus(args.interface, args.channel, args.bitrate)
    try:
        counts = run_injector_node(args.faults, bus, contract, args.seed, args.duration)
    finally:
        bus.shutdown()
    print(json.dumps(dict(counts)))
    return 0


def cmd_faults(args: argparse.Namespace) -> int:
    from plant_emulator.faults import FAULT_SETS

    for name, fs in FAULT_SETS.items():
        print(f"{name:<14} {fs.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from tcc_shared.node.cli import add_version_option

    p = argparse.ArgumentParser(prog="tcc-study", description=__doc__.split("\n\n")[0])
    add_version_option(p)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="one closed-loop run on an in-process bus, lockstep")
    r.add_argument(
        "--controller",
        default="idobc",
        metavar="NAME",
        help=f"{', '.join(CONTROLLERS)} (default idobc), a registered plug-in or MODULE:CLASS",
    )
    r.add_argument("--level", type=float, default=0.0, metavar="PCT", help="thesis disturbance, %% of state RPM")
    r.add_argument("--seed", type=int, default=0, help="seeds the disturbance, sensor noise and mismatch")
    r.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
    r.add_argument(
        "--scenario",
        default="thesis",
        help="a built-in name (thesis, cruise, step, tipout, hold, low_rpm) or a JSON file",
    )
    r.add_argument(
        "--mismatch", type=float, default=0.0, metavar="PCT", help="scale each plant parameter by 1 + U(-PCT, PCT)/100"
    )
    r.add_argument(
        "--torque-signal-error", type=float, default=0.0, metavar="PCT", help="bias of the engine-torque signal, %%"
    )
    r.add_argument(
        "--cancellation",
        choices=("steady", "pinv"),
        default="steady",
        help="disturbance cancellation gain: slip-steady-state (default) or the thesis' B+",
    )
    r.add_argument("--faults", metavar="NAME", help="a built-in fault set (tcc-study faults --list)")
    r.add_argument(
        "--disturbance",
        action="append",
        metavar="NAME[:k=v,...]",
        help="a physical disturbance, repeatable (tcc-study disturbances --list), e.g. tipin:delta=40",
    )
    r.add_argument(
        "--plant", choices=("nominal", "kfactor"), default="nominal", help="emulated driveline (default: nominal)"
    )
    r.add_argument(
        "--calibration", metavar="FILE", help="clutch calibration JSON: read at start if present, written at the end"
    )
    r.add_argument("--trace", metavar="FILE", help="write every frame (.log = candump -L, .asc, .blf, ...)")
    r.add_argument("--plot", metavar="PNG", help="write a figure of the run")
    r.add_argument("--json", action="store_true", help="print the metric set as one JSON object")
    r.add_argument(
        "--uds",
        action="store_true",
        help="command slip control over UDS (extended session, RoutineControl 0x0301, WriteDataByIdentifier "
        "0x0102) instead of TESTER_REQUEST",
    )
    from tcc_tools.runner import BUSES, DEFAULT_BUS

    r.add_argument(
        "--bus",
        choices=BUSES,
        default=DEFAULT_BUS,
        help=f"in-process python-can interface of the loop (default {DEFAULT_BUS}; virtual: python-can's own)",
    )
    r.set_defaults(func=cmd_run)
    from tcc_tools.physical_study import CONDITIONS, STUDY_SET

    ps = sub.add_parser("sweep", help="controllers x physical disturbances x plants x seeds")
    ps.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma list")
    ps.add_argument("--disturbances", default=",".join(STUDY_SET), help=f"comma list of {', '.join(STUDY_SET)}")
    ps.add_argument("--conditions", default=",".join(CONDITIONS), help=f"comma list of {', '.join(CONDITIONS)}")
    ps.add_argument("--seeds", type=int, default=5, metavar="N", help="seeds 0..N-1 per cell (default 5)")
    ps.add_argument("--duration", type=float, help="seconds per run (default 7)")
    ps.add_argument("--workers", type=int, default=0, help="local processes (default: one per core)")
    ps.add_argument("--no-progress", action="store_true", help="no progress bar")
    ps.add_argument("--out", required=True, metavar="DIR", help="results.csv, table.md, figures")
    ps.add_argument("--figures-only", action="store_true", help="only the seed-0 nominal-plant figures (no table)")
    ps.set_defaults(func=cmd_sweep)
    mg = sub.add_parser("margins", help="each controller's loop bandwidth and margins on the nominal model")
    mg.add_argument("--design", action="store_true", help="re-run the design rule the defaults come from")
    mg.add_argument(
        "--pump-rpm",
        type=float,
        default=1450.0,
        metavar="RPM",
        help="operating pump speed (default 1450: the design's)",
    )
    mg.set_defaults(func=cmd_margins)
    d = sub.add_parser("disturbances", help="list the physical disturbances with units and ranges")
    d.add_argument("--list", action="store_true", help="the default; kept for the documented spelling")
    d.set_defaults(func=cmd_disturbances)
    s = sub.add_parser("levels", help="the thesis' abstract level: controllers x levels x seeds x plants")
    s.add_argument("--controllers", default=",".join(("dopc", "ddobc", "idobc", "pi")), help="comma list")
    s.add_argument("--levels", default="0,10,25,50,100", metavar="PCTS", help="disturbance levels, comma list")
    s.add_argument("--seeds", type=int, default=3, metavar="N", help="seeds 0..N-1 per cell (default 3)")
    s.add_argument("--plants", default="thesis,nonlinear", help="comma list of thesis, nonlinear")
    s.add_argument(
        "--mismatch", type=float, default=0.0, metavar="PCT", help="plant parameter mismatch (nonlinear plant)"
    )
    s.add_argument(
        "--torque-signal-errors", default="0", metavar="PCTS", help="engine-torque signal biases, comma list"
    )
    s.add_argument("--duration", type=float, help="seconds per run (default: the scenario's)")
    s.add_argument("--workers", type=int, default=0, help="local processes (default: one per core)")
    s.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask distributed scheduler")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--out", required=True, metavar="DIR", help="results.csv, summary, figures")
    s.set_defaults(func=cmd_levels)
    from tcc_shared.node.cli import add_bus_options

    inj = sub.add_parser("inject", help="standalone injector node on a live bus (additive fault sets)")
    add_bus_options(inj)
    inj.add_argument("--faults", required=True, metavar="NAME", help="an additive built-in fault set")
    inj.add_argument("--duration", type=float, help="seconds (default: until interrupted)")
    inj.add_argument("--seed", type=int, default=0)
    inj.add_argument("--dbc", metavar="FILE", help="the CAN contract (default: the embedded one)")
    inj.set_defaults(func=cmd_inject)
    from tcc_tools.thesis_study import add_thesis_parser

    add_thesis_parser(sub)
    f = sub.add_parser("faults", help="list the built-in fault sets")
    f.add_argument("--list", action="store_true", help="the default; kept for the documented spelling")
    f.set_defaults(func=cmd_faults)
    return p


def _rounded(value: object) -> object:
    """A knob's value for print: a tuple of poles to 4 significant digits (no float noise), else as is."""
    if isinstance(value, tuple):
        return tuple(float(f"{v:.4g}") for v in value)
    return value


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        for name in ("level", "mismatch", "torque_signal_error", "duration"):
            v = getattr(args, name, None)
            if v is not None and not math.isfinite(v):
                raise ConfigError(f"--{name.replace('_', '-')} must be a finite number")
        return int(args.func(args))
    except TccError as exc:
        print(f"tcc-study: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

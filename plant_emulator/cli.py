"""``plant-emulator`` -- torque converter + clutch + engine + vehicle emulator that closes the loop with
a TCU over CAN (SocketCAN, any python-can adapter, or python-can's virtual bus).

    plant-emulator [run] [bus options] [--scenario NAME|FILE] [--level PCT] [--seed N] ...
    plant-emulator figures --out DIR      # the thesis' Figure 2.4 (its disturbance) from this model
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence

import can

from plant_emulator.events import parse_event
from plant_emulator.faults import SPEED_FRAME_REMOVERS, fault_set
from plant_emulator.scenario import BUILTIN, load_scenario
from plant_emulator.service import EmulatorConfig, EmulatorCore
from tcc_shared.contract.codec import Contract
from tcc_shared.errors import ConfigError, TccError
from tcc_shared.node.bus import check_log_path, open_bus, open_logger
from tcc_shared.node.cli import add_bus_options, add_run_options, close_quietly, run_node, secoc_setup
from tcc_shared.node.scheduler import deliver, send_all


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plant-emulator", description=__doc__.split("\n\n")[0])
    add_bus_options(p)
    p.add_argument("--dbc", help="CAN database (default: the packaged dbc/tcc.dbc)")
    p.add_argument("--scenario", default="thesis", help=f"built-in ({', '.join(BUILTIN)}) or a JSON file")
    p.add_argument("--level", type=float, default=0.0, metavar="PCT", help="thesis disturbance level, %% of state RPM")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--mismatch",
        type=float,
        default=0.0,
        metavar="PCT",
        help="perturb the plant parameters by up to +-PCT %% from the TCU's nominal model (seeded)",
    )
    p.add_argument(
        "--torque-signal-error",
        type=float,
        default=0.0,
        metavar="PCT",
        help="bias of the engine torque the ECM broadcasts, %%",
    )
    p.add_argument(
        "--faults",
        metavar="NAME",
        help="inject a named fault set (`tcc-study faults --list`) on top of the scenario's own faults",
    )
    p.add_argument(
        "--disturbance",
        action="append",
        metavar="NAME[:k=v,...]",
        help="a physical disturbance, repeatable (`tcc-study disturbances --list`), e.g. accessory:torque=12",
    )
    p.add_argument(
        "--plant",
        choices=("nominal", "kfactor"),
        default="nominal",
        help="nominal: the thesis converter (default); kfactor: a K-factor driveline the TCU model did not come from",
    )
    p.add_argument("--no-tester", action="store_true", help="do not play the tester (no slip requests)")
    p.add_argument("--no-truth", action="store_true", help="do not send the debug truth frames")
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=2.0,
        help="lockstep: seconds to wait for the TCU's command before giving up waiting",
    )
    add_run_options(p)
    return p


def run_lockstep(
    bus: can.BusABC,
    emu: EmulatorCore,
    contract: Contract,
    timeout: float,
    listeners: list[can.Listener],
    first_timeout: float = 30.0,
    stop: threading.Event | None = None,
) -> tuple[int, int]:
    """Master of a two-process lockstep: tick, send, wait for the TCU's command, repeat.

    "TCU gone" is judged from the TCU's own command frames only: any other traffic on the bus (a tester,
    a logger, a third node) neither keeps the loop waiting nor counts as the TCU.  Once the TCU missed a
    command for ``timeout`` s the scenario plays out without waiting.  ``stop`` ends the loop early."""
    tcu_ids = contract.tx_ids("TCU")
    cmd_id = contract.spec("TCC_COMMAND").frame_id
    heard = [False]

    def from_tcu(m: can.Message) -> bool:
        hit = m.arbitration_id in tcu_ids and not m.is_error_frame
        heard[0] |= hit
        return hit

    def is_command(m: can.Message) -> bool:
        hit = m.arbitration_id == cmd_id and not m.is_error_frame and not m.is_extended_id
        heard[0] |= hit
        return hit

    # wait for the TCU in slices, so that a stop request is seen within one slice even if the
    # KeyboardInterrupt it raised was swallowed (one raised inside a finaliser is only printed)
    waited = 0.0
    try:
        while not heard[0] and waited < first_timeout and not (stop is not None and stop.is_set()):
            slice_s = min(FIRST_WAIT_SLICE, first_timeout - waited)
            deliver(bus, emu, 0.0, listeners, timestamp=0.0, until=from_tcu, timeout=slice_s)
            waited += slice_s
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM (see main) before the TCU appeared
        return 0, 0
    if stop is not None and stop.is_set():
        return 0, 0
    if not heard[0]:
        raise ConfigError(
            f"lockstep: no TCU frame within {first_timeout:.0f} s -- start `tcu --mode lockstep` on the same bus"
        )
    period = emu.config.tick
    waiting = True
    late = 0
    k = 0
    try:
        while not emu.finished and not (stop is not None and stop.is_set()):
            now = k * period
            frames = emu.tick(now)
            send_all(bus, emu, frames, now, listeners)
            if waiting:
                heard[0] = False
                deliver(bus, emu, now, listeners, timestamp=now, until=is_command, timeout=timeout)
                if not heard[0]:
                    waiting = False  # the TCU went quiet: play out the scenario without it
                    late += 1
            else:
                deliver(bus, emu, now, listeners, timestamp=now)
            k += 1
    except KeyboardInterrupt:  # an orderly stop: the caller closes the log and the bus
        pass
    return k, late


FIRST_WAIT_SLICE = 0.25
"""s, the slice in which the lockstep master waits for the TCU's first frame."""

_stopping = threading.Event()
"""Set by SIGINT and SIGTERM: the lockstep loops also check it."""


def _interrupt(_signum: int, _frame: object) -> None:
    _stopping.set()
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "figures":
        from plant_emulator.validation import figures_main

        return figures_main(argv[1:])
    if argv and argv[0] == "run":
        argv = argv[1:]
    args = build_parser().parse_args(argv)
    try:
        for name in ("level", "mismatch", "torque_signal_error", "lockstep_timeout"):
            if not math.isfinite(getattr(args, name)):
                raise ConfigError(f"--{name.replace('_', '-')} must be a finite number")
        contract = Contract(args.dbc)
        keys, fd_option = secoc_setup(args, contract)
        scenario = load_scenario(args.scenario, args.duration)
        faults = fault_set(args.faults).specs if args.faults else ()
        if args.mode == "lockstep":
            withheld = sorted({str(f.get("kind")) for f in (*scenario.faults, *faults)} & SPEED_FRAME_REMOVERS)
            if withheld:
                raise ConfigError(
                    f"faults {', '.join(withheld)} withhold speed frames, which clock a lockstep TCU in another "
                    "process; run them with `tcc-study run` (one process) or --mode realtime"
                )
        config = EmulatorConfig(
            scenario=scenario,
            level_pct=args.level,
            seed=args.seed,
            mismatch_pct=args.mismatch,
            torque_signal_error_pct=args.torque_signal_error,
            play_tester=not args.no_tester,
            send_truth=not args.no_truth,
            faults=faults,
            disturbances=tuple(parse_event(d) for d in args.disturbance or ()),
            plant=args.plant,
            secoc_keys=keys,
        )
        emu = EmulatorCore(config, contract)
        if args.log:
            check_log_path(args.log)
        bus = open_bus(args.interface, args.channel, args.bitrate, **fd_option)
        if args.mode == "lockstep":
            # simulated time, written from the stated start epoch (tcc_shared.node.bus.SIM_START_EPOCH)
            listeners: list[can.Listener] = [open_logger(args.log, simulated=True)] if args.log else []
            t0 = time.perf_counter()
            _stopping.clear()
            old_term = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM stops as Ctrl-C does
            old_int = signal.getsignal(signal.SIGINT) or signal.SIG_DFL
            if old_int is not signal.SIG_IGN:  # a background job started with SIGINT ignored keeps it so
                signal.signal(signal.SIGINT, _interrupt)
            try:
                ticks, late = run_lockstep(bus, emu, contract, args.lockstep_timeout, listeners, stop=_stopping)
            finally:
                signal.signal(signal.SIGTERM, old_term)
                if old_int is not signal.SIG_IGN:
                    signal.signal(signal.SIGINT, old_int)
                close_quietly(bus, listeners)
            if args.verbose:
                wall = time.perf_counter() - t0
                print(
                    f"plant-emulator: {ticks} lockstep ticks in {wall:.2f} s "
                    f"(realtime factor {ticks * config.tick / wall:.1f}); TCU went quiet: {bool(late)}; "
                    f"command timeouts {emu.command_timeouts}",
                    file=sys.stderr,
                )
            return 0
        args.duration = scenario.duration
        return run_node(
            "plant-emulator", args, bus, emu, None, None, lambda: f"command timeouts {emu.command_timeouts}"
        )
    except TccError as exc:
        print(f"plant-emulator: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

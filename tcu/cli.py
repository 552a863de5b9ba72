"""``tcu`` -- the TCU process: reads pump/turbine speed frames, runs the slip controller on a 1 ms tick,
sends clutch pressure commands.

Bus options follow python-can: ``--interface``, ``--channel``, ``--bitrate``; when not given, python-can's
own config file and ``CAN_INTERFACE`` / ``CAN_CHANNEL`` apply.  Exit status 2 with a one-line message on
bad input; 0 after an orderly stop (SIGINT/SIGTERM: pressure to zero, final status frame, log flushed).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

import can

from tcu.bus import check_log_path, open_bus, open_logger
from tcu.codec import Contract
from tcu.controllers.slip import CONTROLLERS
from tcu.errors import ConfigError, TccError
from tcu.scheduler import LockstepScheduler, RealtimeScheduler, send_all
from tcu.service import TcuConfig, TcuCore
from tcu.units import RAD_S_PER_RPM


def add_bus_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bus (python-can)")
    g.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan, virtual, pcan, kvaser")
    g.add_argument("-c", "--channel", help="channel, e.g. vcan0, can0, PCAN_USBBUS1")
    g.add_argument("-b", "--bitrate", type=int, help="bit/s (ignored by socketcan: set it with ip link)")


def add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mode",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="realtime: 1 ms wall-clock tick; lockstep: one tick per received sensor sample",
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until stopped)")
    p.add_argument(
        "--log",
        metavar="FILE",
        help="log every frame sent and received (.log = candump -L, "
        ".asc, .blf, .trc, .csv: any format python-can writes)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="print state changes and a summary")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tcu", description=__doc__.split("\n\n")[0])
    add_bus_options(p)
    p.add_argument("--controller", choices=CONTROLLERS, default="idobc", help="slip controller (default idobc)")
    p.add_argument("--dbc", help="CAN database (default: the packaged dbc/tcc.dbc)")
    p.add_argument("--slip-target", type=float, metavar="RPM", help="fixed slip target, overrides the tester's")
    p.add_argument(
        "--no-tester",
        action="store_true",
        help="enable slip control without a tester request (uses --slip-target, default 50 RPM)",
    )
    add_run_options(p)
    return p


def run_node(
    prog: str,
    args: argparse.Namespace,
    bus: can.BusABC,
    node: Any,
    trigger_id: int | None,
    shutdown: Callable[[float], list[can.Message]] | None,
    summary: Callable[[], str],
    announce: Callable[[float], list[can.Message]] | None = None,
) -> int:
    """Run ``node`` on ``bus`` with the scheduler ``args.mode`` asks for; orderly stop on signals."""
    listeners: list[can.Listener] = []
    if args.log:
        listeners.append(open_logger(args.log))
    if args.mode == "lockstep":
        if trigger_id is None:
            raise ConfigError("lockstep needs a trigger frame")
        sched: RealtimeScheduler | LockstepScheduler = LockstepScheduler(
            bus, node, trigger_id, listeners=listeners, announce=announce
        )
    else:
        sched = RealtimeScheduler(bus, node, listeners=listeners)

    def stop(_signum: int, _frame: object) -> None:
        sched.stop.set()

    old = signal.signal(signal.SIGTERM, stop)
    try:
        try:
            stats = sched.run(args.duration)
        except KeyboardInterrupt:
            stats = sched.stats
        now = sched.sim_time if isinstance(sched, LockstepScheduler) else sched.now()
        if shutdown is not None:
            send_all(bus, node, shutdown(now), now, listeners)
    finally:
        signal.signal(signal.SIGTERM, old)
        for listener in listeners:
            with contextlib.suppress(Exception):
                listener.stop()
        with contextlib.suppress(Exception):
            bus.shutdown()
    if args.verbose:
        print(
            f"{prog}: {stats.ticks} ticks, {stats.missed} missed, step median {stats.median_us():.1f} us, "
            f"p99 {stats.p99_us():.1f} us; {summary()}",
            file=sys.stderr,
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.slip_target is not None and not (math.isfinite(args.slip_target) and 0 < args.slip_target <= 500):
            raise ConfigError(f"--slip-target must be in (0, 500] RPM, got {args.slip_target}")
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
        contract = Contract(args.dbc)
        config = TcuConfig(
            controller=args.controller,
            slip_target=None if args.slip_target is None else args.slip_target * RAD_S_PER_RPM,
            always_enabled=args.no_tester,
        )
        core = TcuCore(config, contract)
        if args.log:
            check_log_path(args.log)
        bus = open_bus(args.interface, args.channel, args.bitrate)

        def summary() -> str:
            c = core.counters
            return (
                f"state {core.state.name}, fail-safe entries {c.failsafe_entries}"
                + (f" {c.failsafe_causes}" if c.failsafe_causes else "")
                + f", implausible samples {c.implausible_samples}, frames received "
                f"{sum(core.rx.counts.values())}, rejected {core.rx.rejected_total}, overruns {c.overruns}, "
                f"send failures {c.tx_failures}"
            )

        return run_node(
            "tcu",
            args,
            bus,
            core,
            contract.spec("SPEED_SENSORS").frame_id,
            core.shutdown_frames,
            summary,
            # in lockstep, a status frame every 0.2 s tells a waiting emulator that the TCU is listening
            announce=lambda now: [core.status_frame(now)],
        )
    except TccError as exc:
        print(f"tcu: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""Command-line options and the run loop every node shares (``tcu``, ``plant-emulator``, the tools):
python-can bus options, the scheduler mode, the frame log, SecOC keys, ``--version``."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from collections.abc import Callable
from typing import Any

import can

from tcc_shared.contract.codec import Contract
from tcc_shared.errors import ConfigError
from tcc_shared.node.bus import open_logger
from tcc_shared.node.scheduler import LockstepScheduler, RealtimeScheduler, send_all


def package_version() -> str:
    """The installed distribution's version (``importlib.metadata``), as ``--version`` prints it."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tcc-hil")
    except PackageNotFoundError:
        return "unknown (tcc-hil is not installed: pip install -e .)"


def add_version_option(p: argparse.ArgumentParser) -> None:
    """``--version`` printing ``PROG tcc-hil VERSION`` (every console script has it)."""
    p.add_argument("--version", action="version", version=f"%(prog)s (tcc-hil) {package_version()}")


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
    p.add_argument("-v", "--verbose", action="store_true", help="print each state change (time, cause) and a summary")
    p.add_argument(
        "--secoc-keys",
        metavar="FILE",
        help="SecOC: authenticate the messages the DBC marks (SecOCKeyId) with the AES-128 keys in FILE "
        "('KEY_ID HEX' per line; never logged); the 12-byte SPEED_SENSORS then needs a CAN FD bus",
    )
    add_version_option(p)


def secoc_setup(args: argparse.Namespace, contract: Contract) -> tuple[Any, dict[str, Any]]:
    """``(keys, bus options)`` for ``--secoc-keys``: the key ring (None without the option) and ``fd=True``
    when an authenticated frame is longer than 8 bytes."""
    path = getattr(args, "secoc_keys", None)
    if not path:
        return None, {}
    from tcc_shared.contract.secoc import load_keys

    keys = load_keys(path)
    contract.check_keys(keys)
    return keys, ({"fd": True} if contract.secoc_needs_fd() else {})


def close_quietly(bus: can.BusABC, listeners: list[can.Listener]) -> None:
    """Stop every listener (closing its log) and shut the bus down, each failure ignored: an orderly
    stop must not be turned into a traceback by a peer that already went away."""
    for listener in listeners:
        with contextlib.suppress(Exception):
            listener.stop()
    with contextlib.suppress(Exception):
        bus.shutdown()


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
        # lockstep frames carry simulated time: the log writes it from the stated start epoch
        listeners.append(open_logger(args.log, simulated=args.mode == "lockstep"))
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
        if isinstance(sched, LockstepScheduler):
            now, stamp = sched.sim_time, sched.sim_time
        else:
            now = sched.now()
            stamp = sched.epoch0 + now
        if shutdown is not None:
            send_all(bus, node, shutdown(now), now, listeners, timestamp=stamp)
    finally:
        signal.signal(signal.SIGTERM, old)
        close_quietly(bus, listeners)
    if args.verbose:
        print(
            f"{prog}: {stats.ticks} ticks, {stats.missed} missed, step median {stats.median_us():.1f} us, "
            f"p99 {stats.p99_us():.1f} us; {summary()}",
            file=sys.stderr,
        )
    return 0

"""``tcu`` -- the TCU process: reads pump/turbine speed frames, runs the slip controller on a 1 ms tick,
sends clutch pressure commands.

Bus options follow python-can: ``--interface``, ``--channel``, ``--bitrate``; when not given, python-can's
own config file and ``CAN_INTERFACE`` / ``CAN_CHANNEL`` apply.  Exit status 2 with a one-line message on
bad input; 0 after an orderly stop (SIGINT/SIGTERM: pressure to zero, final status frame, log flushed).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can

from tcc_shared.contract.codec import Contract
from tcc_shared.errors import ConfigError, TccError
from tcc_shared.node.bus import check_log_path, open_bus
from tcc_shared.node.cli import add_bus_options, add_run_options, package_version, run_node, secoc_setup
from tcc_shared.units import RAD_S_PER_RPM, RPM_PER_RAD_S
from tcu.controllers.adaptation import Calibration
from tcu.controllers.slip import CONTROLLERS, ControllerConfig, make_slip_controller
from tcu.faults import FAILSAFE_CAUSES, Fault
from tcu.service import TccState, TcuConfig, TcuCore

log = logging.getLogger("tcu")


def setup_logging(verbose: bool) -> None:
    """Messages of the ``tcu`` logger on stderr: warnings always, state changes with ``-v``."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
    root = logging.getLogger("tcu")
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO if verbose else logging.WARNING)
    root.propagate = False


def _names(faults: Fault) -> str:
    return "|".join(f.name or "" for f in Fault if f and f in faults) or "none"


class WatchedTcu:
    """The shell around a :class:`TcuCore` (the core itself logs nothing): after each tick it compares
    ``state`` and ``faults`` with those before and logs every state transition with its time and cause
    (``-v``), and -- on python-can's in-process ``virtual`` bus -- warns once when no sensor frame has
    arrived for ``silent_after`` s."""

    def __init__(self, core: TcuCore, warn_virtual: bool = False, silent_after: float = 2.0) -> None:
        self.core = core
        self.warn_virtual = warn_virtual
        self.silent_after = silent_after
        self._speed_id = core.contract.spec("SPEED_SENSORS").frame_id
        self._sensor_seen = False
        self._start: float | None = None
        self.transitions: list[tuple[float, str, str, str]] = []

    def on_frame(self, msg: can.Message, now: float) -> Any:
        if msg.arbitration_id == self._speed_id and not msg.is_error_frame:
            self._sensor_seen = True
        return self.core.on_frame(msg, now)

    def report_bus_error(self, now: float) -> None:
        self.core.report_bus_error(now)

    def report_overruns(self, missed: int) -> None:
        self.core.report_overruns(missed)

    def set_frame_epoch(self, epoch0: float) -> None:
        self.core.set_frame_epoch(epoch0)

    def tick(self, now: float) -> list[can.Message]:
        core = self.core
        before, faults_before = core.state, core.faults
        frames = core.tick(now)
        if core.state != before:
            self._transition(now, before, faults_before)
        if self.warn_virtual and not self._sensor_seen:
            if self._start is None:
                self._start = now
            elif now - self._start >= self.silent_after:
                self.warn_virtual = False
                log.warning(
                    "no sensor frames for %.0f s on python-can's 'virtual' bus: it connects only buses in the same "
                    "process; across processes use --interface udp_multicast (pip install 'tcc-hil[multicast]') "
                    "or socketcan",
                    self.silent_after,
                )
        return frames

    def _transition(self, now: float, before: TccState, faults_before: Fault) -> None:
        core = self.core
        after = core.state
        if after == TccState.FAIL_SAFE:
            cause = f"fault {_names(core.faults & FAILSAFE_CAUSES)}"
        elif before == TccState.FAIL_SAFE:
            cause = f"inputs valid and plausible for {core.config.recovery_time * 1e3:.0f} ms"
        elif after == TccState.ENGAGING:
            cause = "slip control requested, inputs healthy"
        elif after == TccState.SLIP:
            cause = (
                f"slip {(core.omega_p - core.omega_t) * RPM_PER_RAD_S:.0f} RPM near the target "
                f"{core.slip_target * RPM_PER_RAD_S:.0f} RPM (pressure {core.pressure / 1e3:.0f} kPa)"
            )
        elif after == TccState.OPEN and core.faults & Fault.CLUTCH_OVERLOAD and core.thermal is not None:
            rise = core.thermal.temperature_rise
            cause = f"clutch over temperature: estimated rise {rise:.0f} K, open until it has cooled"
        elif after == TccState.OPEN:
            cause = "slip control no longer requested" + (
                " (tester request timed out)" if core.faults & Fault.TESTER_TIMEOUT else ""
            )
        else:
            cause = f"faults {_names(core.faults)}"
        self.transitions.append((now, before.name, after.name, cause))
        log.info("t=%.3f s %s -> %s: %s", now, before.name, after.name, cause)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tcu", description=__doc__.split("\n\n")[0])
    add_bus_options(p)
    p.add_argument(
        "--controller",
        default="idobc",
        metavar="NAME",
        help=f"slip controller: {', '.join(CONTROLLERS)} (default idobc), a plug-in registered in the entry-point "
        "group tcc_hil.controllers, or MODULE:CLASS (tcu.controllers.registry)",
    )
    p.add_argument("--dbc", help="CAN database (default: the packaged dbc/tcc.dbc)")
    p.add_argument("--slip-target", type=float, metavar="RPM", help="fixed slip target, overrides the tester's")
    p.add_argument(
        "--no-tester",
        action="store_true",
        help="enable slip control without a tester request (uses --slip-target, default 50 RPM)",
    )
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="clutch calibration JSON: read at start if it exists, written with what was learned at the stop",
    )
    p.add_argument(
        "--cylinders",
        type=int,
        default=4,
        metavar="N",
        help="cylinders of the (four-stroke) engine: the firing notch's frequency (default 4)",
    )
    p.add_argument(
        "--uds",
        action="store_true",
        help="serve UDS (ISO 14229) diagnostics over ISO-TP on UDS_REQUEST 0x7E1 / UDS_RESPONSE 0x7E9 "
        "(sessions, DIDs, DTCs, slip-control routine: docs/contract.md section 7)",
    )
    add_run_options(p)
    return p


def load_calibration(path: str | None, controller: str) -> Calibration | None:
    """The stored clutch calibration at ``path`` (None without a path or file); refuses a folder that
    does not exist, before the run, so the learned values are not lost at the stop."""
    if path is None:
        return None
    p = Path(path)
    if not p.parent.is_dir():
        raise ConfigError(f"--calibration {path}: folder {p.parent} does not exist")
    stage = make_slip_controller(controller).stage
    nominal = Calibration(stage.nominal_gain, stage.nominal_stroke)
    return Calibration.load(p, nominal) if p.exists() else None


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        if args.slip_target is not None and not (math.isfinite(args.slip_target) and 0 < args.slip_target <= 500):
            raise ConfigError(f"--slip-target must be in (0, 500] RPM, got {args.slip_target}")
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
        contract = Contract(args.dbc)
        keys, fd_option = secoc_setup(args, contract)
        calibration = load_calibration(args.calibration, args.controller)
        if not 1 <= args.cylinders <= 16:
            raise ConfigError(f"--cylinders must be within 1..16, got {args.cylinders}")
        config = TcuConfig(
            controller=args.controller,
            control=ControllerConfig(firings_per_rev=args.cylinders / 2.0),
            slip_target=None if args.slip_target is None else args.slip_target * RAD_S_PER_RPM,
            always_enabled=args.no_tester,
            secoc_keys=keys,
            calibration=calibration,
        )
        core = TcuCore(config, contract)
        if args.log:
            check_log_path(args.log)
        # acceptance filter from the DBC: kernel-side on SocketCAN, so a flood on other IDs costs no tick time
        bus = open_bus(args.interface, args.channel, args.bitrate, can_filters=contract.can_filters("TCU"), **fd_option)

        def rejected_by_class() -> str:
            by_class = {k.name: n for k, n in core.rx.counts.items() if k.rejected and n}
            return f" {by_class}" if by_class else ""

        def summary() -> str:
            c = core.counters
            return (
                f"state {core.state.name}, fail-safe entries {c.failsafe_entries}"
                + (f" {c.failsafe_causes}" if c.failsafe_causes else "")
                + f", implausible samples {c.implausible_samples}, frames received "
                f"{sum(core.rx.counts.values())}, rejected {core.rx.rejected_total}{rejected_by_class()}, "
                f"overruns {c.overruns}, send failures {c.tx_failures}, clutch overloads {c.clutch_overloads}"
            )

        watched = WatchedTcu(core, warn_virtual=args.mode == "realtime" and type(bus).__name__ == "VirtualBus")
        node: Any = watched if args.verbose or watched.warn_virtual else core
        if args.uds:  # the UDS server around the core: UDS_REQUEST frames to it, the rest to the node
            from tcu.uds import DiagnosticTcu, UdsConfig

            node = DiagnosticTcu(core, UdsConfig(software_version=package_version()), inner=node)
        status = run_node(
            "tcu",
            args,
            bus,
            node,
            contract.spec("SPEED_SENSORS").frame_id,
            core.shutdown_frames,
            summary,
            # in lockstep, a status frame every 0.2 s tells a waiting emulator that the TCU is listening
            announce=lambda now: [core.status_frame(now)],
        )
        if args.calibration:
            core.calibration.save(args.calibration)
        return status
    except TccError as exc:
        print(f"tcu: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

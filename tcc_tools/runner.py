"""One closed-loop run: the TCU and the emulator services on an in-process CAN bus, in lockstep.

Both nodes are the same :class:`~tcu.service.TcuCore` and :class:`~plant_emulator.service.EmulatorCore`
the two console commands run; every frame goes through the DBC codec and the bus.  The bus is the
``tcc-lockstep`` python-can interface (:mod:`tcc_tools.lockstep_bus`) by default, python-can's
``virtual`` on request (``bus="virtual"``, ``tcc-study run --bus virtual``); both give the same run.
Every frame sent is recorded (the trace and the metrics are computed from the truth frames).
``tcc-study run`` and ``tcc-study sweep`` both call :func:`run_closed_loop`.
"""

from __future__ import annotations

import gc
import itertools
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from plant_emulator.events import parse_event
from plant_emulator.faults import fault_set
from plant_emulator.plant import Plant, PlantDivergedError
from plant_emulator.scenario import load_scenario
from plant_emulator.service import EmulatorConfig, EmulatorCore
from tcc_shared.contract.codec import Contract
from tcc_shared.errors import ConfigError
from tcc_shared.node.bus import open_logger
from tcc_shared.node.scheduler import TickStats, deliver_in_process, send_in_process
from tcc_tools.metrics import EVENT_METRICS, event_metrics, slip_metrics, steady_metrics
from tcc_tools.recorder import Recorder
from tcu.controllers.adaptation import Calibration
from tcu.controllers.design import Cancellation
from tcu.controllers.slip import ControllerConfig
from tcu.service import TcuConfig, TcuCore

_run_ids = itertools.count()

BUSES = ("tcc-lockstep", "virtual")
"""python-can interfaces a run can close its loop on (in-process, one channel per run)."""
DEFAULT_BUS = "tcc-lockstep"


@dataclass(frozen=True)
class RunSpec:
    """What one run is: controller x disturbance level x seed x plant perturbation x scenario."""

    controller: str = "idobc"
    level_pct: float = 0.0
    seed: int = 0
    scenario: str = "thesis"
    duration: float | None = None
    mismatch_pct: float = 0.0
    torque_signal_error_pct: float = 0.0
    cancellation: str = "steady"
    faults: str | None = None
    disturbances: tuple[str, ...] = ()
    """Physical disturbances, each ``NAME[:key=value,...]`` (:mod:`plant_emulator.events`)."""
    plant: str = "nominal"
    """The emulated driveline: ``nominal`` or ``kfactor``."""
    calibration: Calibration | None = None
    """The TCU's stored clutch calibration to start from (None: nominal)."""
    uds: bool = False
    """Command slip control over UDS (RoutineControl / WriteDataByIdentifier from a scripted tester,
    :class:`tcu.uds.ScenarioTester`) instead of TESTER_REQUEST; the emulator's TESTER_REQUEST frames stay
    on the bus as the scenario's reference for the metrics, and the TCU drops them."""
    kernels: bool = True
    """The controller cores' plain-float kernels (:attr:`ControllerConfig.kernels`); False: their numpy
    reference path."""

    def __post_init__(self) -> None:
        for name in ("level_pct", "mismatch_pct", "torque_signal_error_pct"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{name} must be finite")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"duration must be a positive number of seconds, got {self.duration}")


@dataclass
class RunResult:
    metrics: dict[str, Any]
    data: dict[str, Any] = field(repr=False, default_factory=dict)
    tcu: TcuCore | None = field(repr=False, default=None)
    emulator: EmulatorCore | None = field(repr=False, default=None)


def build_nodes(spec: RunSpec, contract: Contract) -> tuple[TcuCore, EmulatorCore]:
    scenario = load_scenario(spec.scenario, spec.duration)
    faults = fault_set(spec.faults).specs if spec.faults is not None else ()
    cancellation: Cancellation = "pinv" if spec.cancellation == "pinv" else "steady"
    tcu = TcuCore(
        TcuConfig(
            controller=spec.controller,
            control=ControllerConfig(cancellation=cancellation, kernels=spec.kernels),
            calibration=spec.calibration,
        ),
        contract,
    )
    emu = EmulatorCore(
        EmulatorConfig(
            scenario=scenario,
            level_pct=spec.level_pct,
            seed=spec.seed,
            mismatch_pct=spec.mismatch_pct,
            torque_signal_error_pct=spec.torque_signal_error_pct,
            faults=faults,
            disturbances=tuple(parse_event(d) for d in spec.disturbances),
            plant=spec.plant,
        ),
        contract,
    )
    return tcu, emu


def run_closed_loop(
    spec: RunSpec,
    trace: str | Path | None = None,
    contract: Contract | None = None,
    keep_nodes: bool = False,
    bus: str = DEFAULT_BUS,
) -> RunResult:
    """Run ``spec`` to the end of its scenario; return the metric set (and the recorded arrays).

    Parameters
    ----------
    spec
        What to run.
    trace
        Write every frame to this log file (any python-can writer's extension).
    contract
        The CAN contract (default: the packaged DBC).
    keep_nodes
        Return the two nodes in the result.
    bus
        The python-can interface of the loop, one of :data:`BUSES`; the results do not depend on it.
    """
    if bus not in BUSES:
        raise ConfigError(f"bus {bus!r}: use one of {', '.join(BUSES)}")
    contract = contract or Contract()
    tcu, emu = build_nodes(spec, contract)
    node: Any = tcu
    tester = None
    if spec.uds:
        from tcu.uds import DiagnosticTcu, ScenarioTester, UdsConfig

        node = DiagnosticTcu(tcu, UdsConfig(ignore_tester_request=True))
        tester = ScenarioTester(contract, emu.config.scenario.slip_control, emu.config.scenario.slip_target)
    channel = f"tcc-run-{os.getpid()}-{next(_run_ids)}"
    buses = [can.Bus(interface=bus, channel=channel, preserve_timestamps=True) for _ in range(2)]
    tcu_bus, emu_bus = buses
    if tester is not None:  # no can_filters: python-can's recv(timeout=0) returns None at the first filtered frame
        buses.append(can.Bus(interface=bus, channel=channel, preserve_timestamps=True))
    recorder = Recorder(contract)
    writer = open_logger(trace, simulated=True) if trace is not None else None
    # every frame that reaches the bus is sent here: keep it (decoded into the recorder after the loop,
    # inside the timed window) and write it to the trace as it goes
    sent: list[can.Message] = []
    record: Callable[[can.Message], Any] = sent.append
    if writer is not None:
        write = writer.on_message_received

        def record(msg: can.Message) -> None:
            sent.append(msg)
            write(msg)

    stats = TickStats()
    add_tick = stats.add
    period = emu.config.tick
    n_ticks = round(emu.config.scenario.duration / period)
    perf = time.perf_counter
    diverged_at = math.nan
    gc.freeze()  # what exists now (nodes, contract, DBC) lives through the run: no collection scans it again
    wall0 = perf()
    try:
        for k in range(n_ticks):
            now = k * period
            deliver_in_process(emu_bus, emu, now)
            try:
                frames = emu.tick(now)
            except PlantDivergedError:
                diverged_at = now  # the metrics then cover the run up to here
                n_ticks = k
                break
            send_in_process(emu_bus, frames, now, record)
            if tester is not None:
                deliver_in_process(buses[2], tester, now)
                send_in_process(buses[2], tester.tick(now), now, record)
            deliver_in_process(tcu_bus, node, now)
            t0 = perf()
            out = node.tick(now)
            add_tick(perf() - t0)
            send_in_process(tcu_bus, out, now, record)
        final = tcu.shutdown_frames(n_ticks * period)
        send_in_process(tcu_bus, final, n_ticks * period, record)
        recorder.feed_all(sent)
    finally:
        wall = perf() - wall0
        gc.unfreeze()
        for b in buses:
            b.shutdown()
        if writer is not None:
            writer.stop()
    data = recorder.arrays()
    metrics: dict[str, Any] = {
        "controller": spec.controller,
        "level_pct": spec.level_pct,
        "seed": spec.seed,
        "scenario": spec.scenario,
        "duration_s": n_ticks * period,
        "mismatch_pct": spec.mismatch_pct,
        "torque_signal_error_pct": spec.torque_signal_error_pct,
    }
    metrics.update(slip_metrics(data))
    # events that start before the TCU reaches SLIP (a plant condition from t = 0) are conditions, not events
    engaged = metrics["engaged_at_s"]
    onsets = sorted({e.onset for e in emu.events if math.isfinite(engaged) and e.onset > engaged})
    metrics.update(steady_metrics(data, min(onsets, default=math.inf)))
    if emu.events:
        metrics["plant"] = spec.plant
        metrics["disturbances"] = [e.label() for e in emu.events]
        per_event = event_metrics(data, onsets)
        metrics["events"] = per_event
        for name in EVENT_METRICS:  # the last event's, flat, for tables (a study lists the condition first)
            metrics[f"event_{name}"] = per_event[-1][name] if per_event else math.nan
    metrics["tick_us_median"] = stats.median_us()
    metrics["tick_us_p99"] = stats.p99_us()
    metrics["realtime_factor"] = (n_ticks * period) / wall if wall > 0 else math.nan
    metrics["failsafe_entries"] = tcu.counters.failsafe_entries
    metrics["failsafe_causes"] = dict(tcu.counters.failsafe_causes)
    metrics["clutch_overloads"] = tcu.counters.clutch_overloads
    metrics["plant_diverged_at_s"] = diverged_at
    if spec.faults is not None or emu.fault_specs:
        expected = spec.faults is not None and fault_set(spec.faults).failsafe_expected
        metrics["faults"] = spec.faults
        metrics["injected_faults"] = dict(emu.injected)
        entries = tcu.counters.failsafe_entries
        metrics["false_failsafe_events"] = max(0, entries - 1) if expected else entries
        onset = min((float(f.get("start", 0.0)) for f in emu.fault_specs), default=None) if expected else None
        metrics["failsafe_reaction_ms"] = _reaction_ms(data, onset)
        metrics["frames_received_by_tcu"] = sum(tcu.rx.counts.values())
        metrics["implausible_samples"] = tcu.counters.implausible_samples
    if spec.level_pct > 0 and isinstance(emu.plant, Plant):
        metrics["level_size_nm_rms"] = emu.plant.level_size()
    metrics["rejected_frames"] = {c.name: n for c, n in tcu.rx.counts.items() if c.rejected and n}
    if tester is not None:
        metrics["uds"] = tester.summary()
    return RunResult(metrics, data, tcu if keep_nodes else None, emu if keep_nodes else None)


def _reaction_ms(data: dict[str, Any], stop_at: float | None) -> float:
    """Fault onset (sensor loss, for ``sensor-stop``) to zero commanded pressure, ms; NaN for fault sets
    that should not drive the safe state, or without a reaction."""
    if stop_at is None:
        return math.nan
    t, p = data["t"], data["pressure_cmd_kpa"]
    after = (t > stop_at) & (p == 0.0)
    if not after.any():
        return math.nan
    return float((t[after][0] - stop_at) * 1e3)

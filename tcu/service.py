"""The TCU core: one slip controller between the receive path and the transmit schedule.  Pure object --
frames and timestamps come in, frames go out; the scheduler owns the clock and the bus.

:class:`TcuCore` wires the pieces, each one idea, once per tick in this order:

* :mod:`tcu.rx_checks` -- the received signals read out and judged: the plausibility rules on the speeds,
  bus errors, the input fault flags;
* :mod:`tcu.modes` -- the mode state machine OPEN -> ENGAGING -> SLIP -> FAIL_SAFE (pure, time passed in),
  which turns the fault flags and the tester's request into this tick's action;
* :mod:`tcu.handover` -- the action on the controller and its output stage: the pressure ramps, the
  hand-over from ENGAGING to SLIP, the controller step;
* :mod:`tcu.frames` -- TCC_COMMAND, TCU_STATUS, TCU_DIAG and TCU_DIAG2 on their DBC cycles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import can

from tcu.codec import Classification, Contract, Receiver, ValidityPolicy
from tcu.controllers.adaptation import Calibration
from tcu.controllers.slip import CONTROLLERS, ControllerConfig, SlipController, make_slip_controller
from tcu.errors import ConfigError
from tcu.faults import FAILSAFE_CAUSES, Fault
from tcu.frames import TcuFrames
from tcu.handover import Handover
from tcu.modes import ENGAGE, RELEASE, SLIP, START, TRIP, ModeMachine, TccState
from tcu.params import NominalModel
from tcu.plausibility import ResidualConfig
from tcu.rx_checks import Inputs
from tcu.secoc import KeyRing
from tcu.units import RAD_S_PER_RPM, RPM_PER_RAD_S

__all__ = ["TccState", "TcuConfig", "TcuCore", "TcuCounters"]

_FOREIGN_TX, _ERROR_FRAME = Classification.FOREIGN_TX, Classification.ERROR_FRAME


@dataclass(frozen=True)
class TcuConfig:
    """Everything the TCU core needs, validated once at the entry point.  SI inside."""

    controller: str = "idobc"
    slip_target: float | None = None
    """rad/s; when set it overrides the tester's target."""
    always_enabled: bool = False
    """Slip control without a tester request (``--no-tester``)."""
    tick: float = 1e-3
    engage_rate: float = 5e5
    """ENGAGING pressure ramp, Pa/s (5 bar/s)."""
    release_rate: float = 60e5
    """OPEN / FAIL_SAFE pressure ramp to zero, Pa/s (60 bar/s: 1.7 bar lock pressure gone in 28 ms)."""
    entry_margin: float = 100.0 * RAD_S_PER_RPM
    """ENGAGING hands over to SLIP once the predicted slip < target + this, rad/s."""
    entry_lead: float = 0.05
    """ENGAGING predicts the slip this far ahead (s) from its filtered rate of change, to hand over before
    the apply pressure, which lags its command by the circuit's response time, pulls the slip through the
    target.  A calibration of the TCU's own hydraulics, not of the plant: about twice the apply circuit's
    lag plus dead time."""
    entry_target_rate: float = 400.0 * RAD_S_PER_RPM
    """On entering SLIP the controller's target starts at the measured slip and moves to the tester's at
    this rate, rad/s^2 (400 RPM/s): a reference ramp instead of a step of up to ``entry_margin``, which
    drives a controller's proportional action into a pressure jump and the slip through its target."""
    entry_pressure_max: float = 4e5
    """ENGAGING also hands over at this pressure, Pa, whatever the slip."""
    recovery_time: float = 0.1
    """Valid, plausible input needed before leaving FAIL_SAFE, s."""
    max_reverse_slip_rpm: float = 200.0
    """Turbine faster than pump by more than this (RPM) is implausible in drive (:mod:`tcu.rx_checks`)."""
    drive_torque_min: float = 40.0
    """Engine torque (N·m) at and above which the engine drives the pump."""
    reverse_slip_settle: float = 0.5
    """Drive lasting this long (s) before a reverse slip counts as implausible: a tip-in's settling time."""
    max_accel: float = 5000.0
    """Largest plausible shaft acceleration, rad/s^2 (firing pulses reach ~500 rad/s^2)."""
    implausible_after: int = 3
    dropout_rpm: float = 300.0
    stale_after: float = 0.04
    """A speed value unchanged this long (s) or longer may be frozen (see ``stale_moved_rpm``)."""
    stale_min_rpm: float = 300.0
    """... above this speed (RPM); a shaft at rest reads a constant 0."""
    stale_moved_rpm: float = 2.0
    """... and is frozen once the model says the shaft moved this far (RPM: 8 steps of 0.25) since the value
    last changed; the bound grows with time (:class:`~tcu.plausibility.FreezeMonitor`)."""
    learn_after: float = 1.0
    """The clutch adaptation learns from this long (s) after entering SLIP, in a held slip only."""
    learn_band_rpm: float = 30.0
    """... while the measured slip is within this of the target (RPM: the firing ripple is ~+-15)."""
    nominal: NominalModel = field(default_factory=NominalModel)
    control: ControllerConfig = field(default_factory=ControllerConfig)
    policy: ValidityPolicy = field(default_factory=ValidityPolicy)
    calibration: Calibration | None = None
    """The stored clutch calibration to start from (``--calibration FILE``); None: the nominal clutch."""
    secoc_keys: KeyRing | None = field(default=None, repr=False)
    """SecOC keys (``--secoc-keys FILE``): authenticate the messages the DBC marks; None: E2E only."""
    residual: ResidualConfig | None = field(default_factory=ResidualConfig)
    """Residual-based plausibility (:mod:`tcu.plausibility`), judged in SLIP; on by default, its bounds
    calibrated on the fault-free study (BENCHMARKS.md, "Reliability and security"); None: off."""

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:  # a registered or MODULE:CLASS plug-in, or a one-line error
            from tcu.controllers.registry import resolve

            resolve(self.controller)
        for name in (
            "tick",
            "engage_rate",
            "release_rate",
            "entry_margin",
            "entry_lead",
            "entry_target_rate",
            "entry_pressure_max",
            "recovery_time",
            "max_reverse_slip_rpm",
            "drive_torque_min",
            "reverse_slip_settle",
            "max_accel",
            "dropout_rpm",
            "stale_after",
            "stale_min_rpm",
            "stale_moved_rpm",
            "learn_after",
            "learn_band_rpm",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"TCU config: {name} must be a finite positive number, got {v!r}")
        if self.slip_target is not None and not (
            math.isfinite(self.slip_target) and 0 < self.slip_target <= 500 * RAD_S_PER_RPM
        ):
            raise ConfigError(f"slip target must be in (0, 500] RPM, got {self.slip_target * RPM_PER_RAD_S!r}")


@dataclass
class TcuCounters:
    ticks: int = 0
    overruns: int = 0
    failsafe_entries: int = 0
    failsafe_causes: dict[str, int] = field(default_factory=dict)
    """Fail-safe entries by the fault flag(s) that caused them."""
    implausible_samples: int = 0
    stale_samples: int = 0
    """Samples rejected because a speed value stayed put while the model says its shaft moved (frozen; a
    subset of ``implausible_samples``)."""
    foreign_commands: int = 0
    tx_failures: int = 0
    output_gaps: int = 0
    """Ticks that came later than the actuator's command timeout (a stall): the clutch had released."""
    flood_windows: int = 0
    """Receive windows in which one of the TCU's receive IDs was flooded with rejected frames."""
    residual_alarms: int = 0
    """Samples whose model residual exceeded its bound (a subset of ``implausible_samples``)."""

    def count_failsafe(self, causes: Fault) -> None:
        """One fail-safe entry, by the fault flag(s) that caused it."""
        self.failsafe_entries += 1
        key = "|".join(f.name or "" for f in Fault if f and f in causes)
        self.failsafe_causes[key] = self.failsafe_causes.get(key, 0) + 1


class TcuCore:
    """One TCU.  ``on_frame(msg, now)`` for every received frame, ``tick(now)`` once per control period;
    ``tick`` returns the frames to send.  Never raises on received data."""

    ENTRY_FILTER_POLE = Handover.FILTER_POLE
    DIAG2_ROLLING = TcuFrames.DIAG2_ROLLING

    def __init__(self, config: TcuConfig, contract: Contract) -> None:
        self.config = config
        self.contract = contract
        self.rx = Receiver(contract, "TCU", config.policy, config.secoc_keys)
        self.inputs = Inputs(config, self.rx)
        self.residual = self.inputs.checks.residual
        self.freeze = self.inputs.checks.freeze
        self.modes = ModeMachine(config.recovery_time)
        self.controller: SlipController = make_slip_controller(
            config.controller, config.nominal, config.control, config.calibration
        )
        self.controller.torque_cycle = contract.spec("ENGINE_TORQUE").cycle_time
        self.handover = Handover(config, self.controller)
        self.out = TcuFrames(contract, config.tick, self.controller, self.rx, config.secoc_keys)
        self.tx = self.out.tx
        self._actuator_timeout = contract.spec("TCC_COMMAND").timeout
        self.reset()

    def reset(self) -> None:
        self.rx.reset()
        self.tx.reset()
        self.inputs.reset()
        self.modes.reset()
        self.handover.reset()
        self.controller.stage.reset(0.0)
        self.counters = TcuCounters()
        self.faults = Fault.NONE
        self.pressure = 0.0
        self.last_time: float | None = None
        self.slip_target = self.config.slip_target or 0.0

    @property
    def state(self) -> TccState:
        """The mode (:class:`tcu.modes.ModeMachine`)."""
        return self.modes.state

    @state.setter
    def state(self, value: TccState) -> None:
        self.modes.state = TccState(value)

    @property
    def omega_p(self) -> float:
        """The last accepted pump speed, rad/s."""
        return self.inputs.omega_p

    @property
    def omega_t(self) -> float:
        """The last accepted turbine speed, rad/s."""
        return self.inputs.omega_t

    @property
    def residual_latched(self) -> bool:
        """A residual alarm qualified (``implausible_after`` in a row): IMPLAUSIBLE_SENSOR until reset."""
        return self.inputs.checks.residual_latched

    def set_frame_epoch(self, epoch0: float) -> None:
        """Frames carry epoch time ``epoch0 + now``: judge each frame's age from it (STALE after a stall)."""
        self.rx.time_base = epoch0

    def on_frame(self, msg: can.Message, now: float) -> Classification:
        c = self.rx.receive(msg, now)
        if c == _FOREIGN_TX:
            self.counters.foreign_commands += 1
            self.faults |= Fault.FOREIGN_COMMAND
        elif c == _ERROR_FRAME:
            self.inputs.bus.error_frame(now)
        return c

    def report_bus_error(self, now: float) -> None:
        """The scheduler reports a failed send or receive (:class:`tcu.rx_checks.BusErrors`)."""
        self.counters.tx_failures += 1
        self.inputs.bus.send_failed(now)

    def report_overruns(self, missed: int) -> None:
        self.counters.overruns += missed

    def tick(self, now: float) -> list[can.Message]:
        """One control period at time ``now`` (s).  Returns frames to send."""
        last = self.last_time
        dt = self.config.tick if last is None or now <= last else now - last
        self.last_time = now
        counters = self.counters
        counters.ticks += 1
        self.rx.update(now)
        stage = self.controller.stage
        modes = self.modes
        inputs = self.inputs
        if last is not None and dt > self._actuator_timeout + 1e-9:
            # the actuator released on its own (ModeMachine.output_gap); the controller never sees one long dt
            counters.output_gaps += 1
            stage.reset(0.0)
            modes.output_gap()
            inputs.checks.restart_models()
        faults, enabled, target = inputs.read(
            now, modes.state is SLIP, self.pressure, stage, counters, self.slip_target
        )
        faults |= self.faults & Fault.FOREIGN_COMMAND
        counters.flood_windows = self.rx.floods
        self.slip_target = target
        causes = faults & FAILSAFE_CAUSES
        action = modes.step(now, bool(causes), enabled)
        drive = self.handover
        wp, wt, torque = inputs.omega_p, inputs.omega_t, inputs.torque
        if action is RELEASE:
            drive.release(dt)
        elif action is TRIP:
            counters.count_failsafe(causes)
            drive.release(dt)
        elif action is START:
            drive.start(dt)
        elif action is ENGAGE:
            if drive.engage(now, dt, wp, wt, target, torque):
                modes.hand_over()
        else:  # CONTROL
            quiet = self.residual is None or self.residual.quiet()
            ctrl_faults = drive.control(now, dt, wp, wt, target, torque, faults, quiet)
            faults |= ctrl_faults
            if ctrl_faults & Fault.CONTROLLER_NONFINITE and modes.controller_fault():
                counters.count_failsafe(Fault.CONTROLLER_NONFINITE)
        self.pressure = stage.pressure  # the command in force, after the action's ramp or controller step
        self.faults = faults
        return self.out.due(counters.ticks - 1, now, modes.state, self.pressure, faults, target, wp - wt, counters)

    def status_frame(self, now: float, slip: float | None = None) -> can.Message:
        """TCU_STATUS now; ``slip`` (rad/s) defaults to the measured one."""
        slip = self.inputs.omega_p - self.inputs.omega_t if slip is None else slip
        return self.out.status(self.modes.state, self.faults, self.slip_target, slip, now)

    def diag_frame(self, now: float) -> can.Message:
        return self.out.diag(self.counters, now)

    def diag2_counts(self) -> dict[str, int]:
        """The full counts TCU_DIAG2 reports (before the modulus), by signal name."""
        return self.out.diag2_counts(self.counters)

    def diag2_frame(self, now: float) -> can.Message:
        return self.out.diag2(self.counters, now)

    @property
    def calibration(self) -> Calibration:
        """The clutch calibration in use (learned or stored), to save across runs."""
        ad = self.controller.adaptation
        if ad is not None:
            return ad.calibration
        st = self.controller.stage
        return Calibration(st.torque_per_pa, st.p_stroke)

    def shutdown_frames(self, now: float) -> list[can.Message]:
        """Frames for an orderly stop: pressure 0 in OPEN mode and a final status frame."""
        self.modes.stop()
        self.pressure = 0.0
        self.controller.stage.reset(0.0)
        return [self.out.command(TccState.OPEN, 0.0, now), self.status_frame(now)]

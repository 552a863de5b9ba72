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

import dataclasses

import can

from tcc_shared.contract.codec import Classification, Contract, Receiver
from tcu.config import TcuConfig, TcuCounters
from tcu.controllers.adaptation import Calibration
from tcu.controllers.slip import SlipController, make_slip_controller
from tcu.faults import FAILSAFE_CAUSES, Fault
from tcu.frames import TcuFrames
from tcu.handover import Handover
from tcu.modes import ENGAGE, RELEASE, SLIP, START, TRIP, ModeMachine, TccState
from tcu.rx_checks import Inputs
from tcu.thermal import ClutchThermalModel

__all__ = ["TccState", "TcuConfig", "TcuCore", "TcuCounters"]

_FOREIGN_TX, _ERROR_FRAME = Classification.FOREIGN_TX, Classification.ERROR_FRAME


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
        if self.controller.reference_lead is not None:
            self.controller.reference_lead.staircase.cycle = contract.spec("TESTER_REQUEST").cycle_time
        self.handover = Handover(config, self.controller)
        self.out = TcuFrames(contract, config.tick, self.controller, self.rx, config.secoc_keys)
        self.tx = self.out.tx
        self._actuator_timeout = contract.spec("TCC_COMMAND").timeout
        self.thermal = ClutchThermalModel(config.thermal) if config.thermal is not None else None
        self.reset()

    def reset(self) -> None:
        self.rx.reset()
        self.tx.reset()
        self.inputs.reset()
        self.modes.reset()
        self.handover.reset()
        self.controller.stage.reset(0.0)
        if self.thermal is not None:
            self.thermal.reset()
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
        thermal = self.thermal
        # the torque the clutch line gives at the pressure in force (never below 0), at the measured slip: its heat
        if thermal is not None and thermal.step(
            max(stage.capacity(self.pressure), 0.0), inputs.omega_p - inputs.omega_t, dt
        ):
            faults |= Fault.CLUTCH_OVERLOAD
            enabled = False
            counters.clutch_overloads = thermal.overloads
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
        """The clutch calibration in use (learned or stored) with the reference lead's lag, to save across
        runs."""
        ctrl = self.controller
        lag = ctrl.reference_lag
        if ctrl.adaptation is not None:
            return dataclasses.replace(ctrl.adaptation.calibration, reference_lag=lag)
        st = ctrl.stage
        return Calibration(st.torque_per_pa, st.p_stroke, reference_lag=lag)

    def shutdown_frames(self, now: float) -> list[can.Message]:
        """Frames for an orderly stop: pressure 0 in OPEN mode and a final status frame."""
        self.modes.stop()
        self.pressure = 0.0
        self.controller.stage.reset(0.0)
        return [self.out.command(TccState.OPEN, 0.0, now), self.status_frame(now)]

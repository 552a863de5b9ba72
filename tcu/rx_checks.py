"""The TCU's inputs, judged: the received signals read out, the rule-based plausibility of the speeds,
bus errors, and the input fault flags they raise (:class:`Inputs`).  Pure -- values and timestamps come
in; no bus, clock or logging.

Plausibility rules (constants in :class:`~tcu.config.TcuConfig`):

* turbine faster than pump by more than ``max_reverse_slip_rpm`` *in drive*: while the engine-torque
  signal has reported at least ``drive_torque_min`` without a break for ``reverse_slip_settle``.  In
  coast (tip-out, overrun, engine at idle) the turbine drives the pump and a reverse slip of hundreds of
  RPM is physics, not a sensor fault.  In drive the engine torque and the fluid torque both pull the pump
  up to the turbine: with the nominal engine + pump inertia (0.19 kg m^2) 40 N·m closes ~1000 RPM of
  reverse slip in 0.5 s, so a tip-in from coast has passed by the time the rule applies;
* a speed step larger than ``max_accel`` x the time since the last accepted sample (at least one tick):
  a tooth-count glitch or a missing tooth.  The sample is replaced by the previous one and counted;
  ``implausible_after`` in a row latch the fault;
* a speed of 0 while the other shaft turns faster than ``dropout_rpm`` (sensor dropout);
* a frozen speed value inside fresh frames (valid counter and CRC, which E2E cannot see): unchanged to
  the bit for at least ``stale_after`` above ``stale_min_rpm`` *while the nominal model, driven by the
  changes of the TCU's own clutch command and of the reported engine torque since the value last changed,
  says that shaft moved* ``stale_moved_rpm`` or more (:class:`tcu.plausibility.FreezeMonitor`).  A flat
  value alone is no fault: an ideal, noise-free sender on a steady shaft repeats its value for seconds.
  A frozen *sender* repeats its alive counter: those frames are REPEATED, rejected, and the speed message
  times out (SENSOR_INVALID).  ``stale_after`` covers a capture unit holding its last tooth period between
  edges (a wheel with N teeth gives a new period every 60/(N n) s: 12 teeth at 300 RPM, 17 ms);
* in SLIP, a speed the nominal model cannot explain (:class:`tcu.plausibility.ResidualMonitor`);
  ``implausible_after`` alarms in a row latch IMPLAUSIBLE_SENSOR until restart.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING, Any

from tcc_shared.units import RAD_S_PER_RPM, RPM_PER_RAD_S
from tcu.faults import Fault
from tcu.plausibility import FreezeMonitor, ResidualMonitor

if TYPE_CHECKING:
    from tcc_shared.contract.codec import Receiver, RxState
    from tcu.config import TcuConfig, TcuCounters
    from tcu.controllers.output_stage import OutputStage


def engine_torque(st: RxState) -> float:
    """``ENGINE_TORQUE.EngineTorque`` (N·m) while valid and flagged valid by its sender, else NaN."""
    if st.valid and st.values.get("EngineTorqueValid", 0) > 0.5:
        return float(st.values["EngineTorque"])
    return math.nan


def tester_request(st: RxState, config: TcuConfig, previous: float) -> tuple[bool, float]:
    """(slip control enabled, slip target in rad/s) from ``TESTER_REQUEST``; ``config.slip_target``
    overrides the tester's target, and without a valid request the ``previous`` target stays."""
    if config.always_enabled:
        return True, config.slip_target or 50.0 * RAD_S_PER_RPM
    if not st.valid:
        return False, previous
    enabled = st.values.get("SlipControlEnable", 0) > 0.5
    if config.slip_target is not None:
        return enabled, config.slip_target
    return enabled, st.values["SlipTargetRequest"] * RAD_S_PER_RPM


class SpeedChecks:
    """The plausibility rules of the module doc on each fresh ``SPEED_SENSORS`` sample."""

    def __init__(self, config: TcuConfig) -> None:
        self.config = config
        self.freeze = FreezeMonitor(
            config.nominal, config.tick, config.stale_after, config.stale_min_rpm, config.stale_moved_rpm
        )
        self.residual = (
            ResidualMonitor(config.residual, config.nominal, config.tick) if config.residual is not None else None
        )
        self.reset()

    def reset(self) -> None:
        self._drive_since: float | None = None
        self.last_speeds: tuple[float, float] | None = None
        """The last accepted (pump, turbine) speeds, rad/s."""
        self._last_speeds_time = 0.0
        self.implausible_run = 0
        """Samples rejected in a row; ``implausible_after`` of them are IMPLAUSIBLE_SENSOR."""
        self._residual_run = 0
        self.residual_latched = False
        """A residual alarm qualified (``implausible_after`` in a row): IMPLAUSIBLE_SENSOR until reset."""
        self._last_rejected: tuple[float, float] | None = None
        self.freeze.reset()
        if self.residual is not None:
            self.residual.reset()

    def restart_models(self) -> None:
        """After an output gap: the models start again from the next sample."""
        self.freeze.reset()
        if self.residual is not None:
            self.residual.reset()

    def in_drive(self, engine_torque: float, now: float) -> bool:
        """Whether the engine has driven (torque >= ``drive_torque_min``) for ``reverse_slip_settle``."""
        cfg = self.config
        if not engine_torque >= cfg.drive_torque_min:  # NaN (invalid signal) is not drive either
            self._drive_since = None
            return False
        if self._drive_since is None:
            self._drive_since = now
        return now - self._drive_since >= cfg.reverse_slip_settle - 1e-9

    def judge(
        self,
        v: dict[str, Any],
        now: float,
        in_drive: bool,
        in_slip: bool,
        pressure: float,
        torque: float,
        stage: OutputStage,
        counters: TcuCounters,
    ) -> bool:
        """Judge one sample ``v`` (the decoded ``SPEED_SENSORS``, RPM) at ``now`` (s), with the clutch
        ``pressure`` (Pa) commanded last, the engine ``torque`` (N·m, NaN if invalid) and the output ``stage``
        whose calibration the residual model follows.  True: accepted, in :attr:`last_speeds`."""
        wp = v["PumpSpeed"] * RAD_S_PER_RPM
        wt = v["TurbineSpeed"] * RAD_S_PER_RPM
        cfg = self.config
        ok = True
        if v.get("PumpSpeedValid", 1) < 0.5 or v.get("TurbineSpeedValid", 1) < 0.5:
            ok = False
        if in_drive and (wt - wp) * RPM_PER_RAD_S > cfg.max_reverse_slip_rpm:
            ok = False
        dropout = cfg.dropout_rpm * RAD_S_PER_RPM
        if (wp <= 0.0 and wt > dropout) or (wt <= 0.0 and wp > dropout):
            ok = False
        frozen_p, frozen_t = self.freeze.update(v["PumpSpeed"], v["TurbineSpeed"], pressure, torque, now)
        if frozen_p or frozen_t:
            ok = False
            counters.stale_samples += 1
        if self.last_speeds is not None:
            # the step allowed grows with the time since the sample it is compared with: after lost or
            # late frames the shafts have had that long to accelerate
            limit = cfg.max_accel * max(now - self._last_speeds_time, cfg.tick)
            lp, lt = self.last_speeds
            step_p, step_t = abs(wp - lp) > limit, abs(wt - lt) > limit
        else:
            step_p = step_t = False
        # a capture unit repeats its last period until the next tooth edge (2.4 ms across a 60-2 wheel's
        # gap at 1200 RPM): the same glitched reading again is no new evidence of a fault
        rej_p, rej_t = self._last_rejected or (math.nan, math.nan)
        repeated_glitch = ok and (step_p or step_t) and (not step_p or wp == rej_p) and (not step_t or wt == rej_t)
        if step_p or step_t:
            ok = False
        res = self.residual
        if res is not None:
            if not in_slip:
                res.reset()
                self._residual_run = 0
            elif ok:
                res.follow_calibration(stage.torque_per_pa, stage.p_stroke)
                if res.plausible(wp, wt, pressure, torque, now):
                    self._residual_run = 0
                else:
                    ok = False
                    counters.residual_alarms += 1
                    self._residual_run += 1
                    if self._residual_run >= cfg.implausible_after:
                        # speeds the driveline cannot produce, and that the monitor, which judges only in
                        # SLIP, could never see healed: latched until restart, so the TCU does not
                        # re-engage into the same forged speeds
                        self.residual_latched = True
        if ok:
            self.implausible_run = 0
            self.last_speeds, self._last_speeds_time = (wp, wt), now
            self._last_rejected = None
        else:
            if not repeated_glitch:
                self.implausible_run += 1
            self._last_rejected = (wp, wt)
            counters.implausible_samples += 1
            if self.implausible_run >= cfg.implausible_after:
                # re-anchor so a genuine level change can recover
                self.last_speeds, self._last_speeds_time = (wp, wt), now
        return ok


class BusErrors:
    """Bus trouble from error frames and failed sends: BUS_ERROR for ``hold`` s after it is seen.

    One failed send is counted, not acted on: SocketCAN returns ENOBUFS at once when its transmit queue is
    momentarily full (python-can #2004).  ``burst`` failures within ``window`` s are bus trouble (bus-off
    itself is only visible through error frames)."""

    def __init__(self, hold: float = 0.05, burst: int = 20, window: float = 0.1) -> None:
        self.hold = hold
        self.window = window
        self._failures: deque[float] = deque(maxlen=burst)
        self.until = -math.inf
        """BUS_ERROR is active while ``now`` is before this, s."""

    def reset(self) -> None:
        self._failures.clear()
        self.until = -math.inf

    def error_frame(self, now: float) -> None:
        self.until = now + self.hold

    def send_failed(self, now: float) -> None:
        fails = self._failures
        fails.append(now)
        if len(fails) == fails.maxlen and now - fails[0] <= self.window:
            self.until = now + self.hold


class Inputs:
    """What the TCU reads from its receive states ``rx`` each tick: the speeds that passed the
    :class:`SpeedChecks` (``omega_p``, ``omega_t``, rad/s), the engine torque (N·m, NaN if invalid), the
    tester's request, and the input fault flags."""

    def __init__(self, config: TcuConfig, rx: Receiver) -> None:
        self.config = config
        self.checks = SpeedChecks(config)
        self.bus = BusErrors()
        self._speed = rx.state("SPEED_SENSORS")
        self._torque = rx.state("ENGINE_TORQUE")
        self._tester = rx.state("TESTER_REQUEST")
        self.reset()

    def reset(self) -> None:
        self.checks.reset()
        self.bus.reset()
        self.omega_p = 0.0
        self.omega_t = 0.0
        self.torque = math.nan

    def read(
        self, now: float, in_slip: bool, pressure: float, stage: OutputStage, counters: TcuCounters, target: float
    ) -> tuple[Fault, bool, float]:
        """Judge the inputs at ``now`` (s), with the clutch ``pressure`` (Pa) commanded last and the slip
        ``target`` (rad/s) in force.  Returns (input faults, slip control enabled, slip target)."""
        cfg = self.config
        checks = self.checks
        self.torque = torque = engine_torque(self._torque)
        in_drive = checks.in_drive(torque, now)
        st = self._speed
        if st.fresh:
            st.fresh = False
            if checks.judge(st.values, now, in_drive, in_slip, pressure, torque, stage, counters):
                self.omega_p, self.omega_t = checks.last_speeds  # type: ignore[misc]
        faults = Fault.NONE
        if not st.valid:
            faults |= Fault.SENSOR_INVALID
        if checks.implausible_run >= cfg.implausible_after or checks.residual_latched:
            faults |= Fault.IMPLAUSIBLE_SENSOR
        if now < self.bus.until:
            faults |= Fault.BUS_ERROR
        if not math.isfinite(torque):
            faults |= Fault.ENGINE_TORQUE_INVALID
        enabled, target = tester_request(self._tester, cfg, target)
        if not self._tester.valid and not cfg.always_enabled:
            faults |= Fault.TESTER_TIMEOUT
        return faults, enabled, target

"""The TCU core: receive path, plausibility, state machine and transmit schedule around one slip
controller.  Pure object -- frames and timestamps come in, frames go out; the scheduler owns the clock
and the bus.

State machine::

    OPEN --(tester enables, inputs valid for recovery_time)--> ENGAGING --(slip < target + margin)--> SLIP
    SLIP/ENGAGING --(tester disables)--> OPEN (pressure ramps to 0)
    ENGAGING/SLIP --(sensor invalid | implausible | bus error | controller fault)--> FAIL_SAFE (ramp to 0)
    FAIL_SAFE --(inputs valid and plausible for recovery_time)--> OPEN --> (re-engage by ramp)

In OPEN the clutch is already released, so a fault there only blocks engagement (start-up, before the
first valid sensor frames, is not a fail-safe entry).

No state change makes a pressure step: OPEN and FAIL_SAFE ramp down, ENGAGING ramps up from the
present pressure, and SLIP starts its controller bumplessly from the pressure in force.

Plausibility rules (documented; constants in :class:`TcuConfig`):
* turbine faster than pump by more than ``max_reverse_slip_rpm`` *in drive*: while the engine-torque
  signal has reported at least ``drive_torque_min`` without a break for ``reverse_slip_settle``.  In
  coast (tip-out, overrun, engine at idle) the turbine drives the pump and a reverse slip of hundreds of
  RPM is physics, not a sensor fault (measured: -400 RPM with the engine at idle, thesis scenario on a
  30 %-mismatched plant, where an unconditional rule sent a healthy TCU to FAIL_SAFE).  In drive the
  engine torque and the fluid torque both pull the pump up to the turbine: with the nominal engine +
  pump inertia (0.19 kg m^2) 40 N·m closes ~1000 RPM of reverse slip in 0.5 s, so a tip-in from coast
  has passed by the time the rule applies;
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
  edges (a wheel with N teeth gives a new period every 60/(N n) s: 12 teeth at 300 RPM, 17 ms).  A value
  that freezes while nothing changes is harmless until something does: then the model says so.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

import can

from tcu.codec import Classification, Contract, Receiver, Transmitter, ValidityPolicy
from tcu.controllers.adaptation import Calibration
from tcu.controllers.estimators import FirstOrderFilter
from tcu.controllers.slip import CONTROLLERS, ControllerConfig, SlipController, make_slip_controller
from tcu.errors import ConfigError
from tcu.faults import FAILSAFE_CAUSES, Fault
from tcu.params import NominalModel
from tcu.plausibility import FreezeMonitor, ResidualConfig, ResidualMonitor
from tcu.secoc import KeyRing
from tcu.units import PA_PER_KPA, RAD_S_PER_RPM, RPM_PER_RAD_S


class TccState(enum.IntEnum):
    """Values of ``TCU_STATUS.TccState`` and ``TCC_COMMAND.TccMode`` (the DBC's VAL_ table)."""

    OPEN = 0
    ENGAGING = 1
    SLIP = 2
    LOCKED = 3
    FAIL_SAFE = 4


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
    drove every controller's proportional action into a pressure jump and the slip through its target
    (measured before: 20-50 RPM below the target, i.e. down to lock-up, in the 0.5 s after entry)."""
    entry_pressure_max: float = 4e5
    """ENGAGING also hands over at this pressure, Pa, whatever the slip."""
    recovery_time: float = 0.1
    """Valid, plausible input needed before leaving FAIL_SAFE, s."""
    max_reverse_slip_rpm: float = 200.0
    """Turbine faster than pump by more than this (RPM) is implausible in drive (see the module doc)."""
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
    """Residual-based plausibility (:mod:`tcu.plausibility`), judged in SLIP; on by default with the bounds
    calibrated on the fault-free study (0 alarms there, BENCHMARKS.md, "Reliability and security"); None: off."""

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


class TcuCore:
    """One TCU.  ``on_frame(msg, now)`` for every received frame, ``tick(now)`` once per control period;
    ``tick`` returns the frames to send.  Never raises on received data."""

    def __init__(self, config: TcuConfig, contract: Contract) -> None:
        self.config = config
        self.contract = contract
        self.rx = Receiver(contract, "TCU", config.policy, config.secoc_keys)
        self._has_diag2 = "TCU_DIAG2" in contract.by_name  # a DBC from before TCU_DIAG2: not sent
        sent = ("TCC_COMMAND", "TCU_STATUS", "TCU_DIAG") + (("TCU_DIAG2",) if self._has_diag2 else ())
        self.tx = Transmitter(contract, sent, config.secoc_keys)
        self.residual = (
            ResidualMonitor(config.residual, config.nominal, config.tick) if config.residual is not None else None
        )
        self.freeze = FreezeMonitor(
            config.nominal, config.tick, config.stale_after, config.stale_min_rpm, config.stale_moved_rpm
        )
        self._actuator_timeout = contract.spec("TCC_COMMAND").timeout
        self.controller: SlipController = make_slip_controller(
            config.controller, config.nominal, config.control, config.calibration
        )
        self.controller.torque_cycle = contract.spec("ENGINE_TORQUE").cycle_time
        self._speed = self.rx.state("SPEED_SENSORS")
        self._torque = self.rx.state("ENGINE_TORQUE")
        self._tester = self.rx.state("TESTER_REQUEST")
        spec = contract.spec
        self._status_every = max(1, round(spec("TCU_STATUS").cycle_time / config.tick))
        self._diag_every = max(1, round(spec("TCU_DIAG").cycle_time / config.tick))
        self._diag2_every = max(1, round(spec("TCU_DIAG2").cycle_time / config.tick)) if self._has_diag2 else 0
        self._command_every = max(1, round(spec("TCC_COMMAND").cycle_time / config.tick))
        self.reset()

    def reset(self) -> None:
        self.rx.reset()
        self.tx.reset()
        self.state = TccState.OPEN
        self.counters = TcuCounters()
        self.faults = Fault.NONE
        self.pressure = 0.0
        self.last_time: float | None = None
        self._healthy_since: float | None = None
        self._drive_since: float | None = None
        self._last_speeds: tuple[float, float] | None = None
        self._last_speeds_time = 0.0
        self._implausible_run = 0
        self._residual_run = 0
        self.residual_latched = False
        """A residual alarm qualified (``implausible_after`` in a row): IMPLAUSIBLE_SENSOR until reset."""
        self._last_rejected: tuple[float, float] | None = None
        self.freeze.reset()
        self._bus_error_until = -math.inf
        self._send_failures: deque[float] = deque(maxlen=20)
        self.omega_p = 0.0
        self.omega_t = 0.0
        self.slip_target = self.config.slip_target or 0.0
        self.controller.stage.reset(0.0)
        self.bus_error_hold = 0.05
        self._slip_filter = FirstOrderFilter(self.ENTRY_FILTER_POLE)
        self._slip_rate_filter = FirstOrderFilter(self.ENTRY_FILTER_POLE)
        self._entry_filters_primed = False
        self._entry_target: float | None = None
        self._slip_since = math.inf
        if self.residual is not None:
            self.residual.reset()

    def set_frame_epoch(self, epoch0: float) -> None:
        """Frames carry epoch time ``epoch0 + now``: judge each frame's age from it (STALE after a stall)."""
        self.rx.time_base = epoch0

    # -- receive ---------------------------------------------------------------------------------------
    def on_frame(self, msg: can.Message, now: float) -> Classification:
        c = self.rx.receive(msg, now)
        if c == Classification.FOREIGN_TX:
            self.counters.foreign_commands += 1
            self.faults |= Fault.FOREIGN_COMMAND
        elif c == Classification.ERROR_FRAME:
            self._bus_error_until = now + self.bus_error_hold
        return c

    def report_bus_error(self, now: float) -> None:
        """The scheduler reports a failed send or receive.  One failure is counted, not acted on: SocketCAN
        returns ENOBUFS at once when its transmit queue is momentarily full (python-can #2004).  Twenty
        failures within 100 ms are bus trouble (bus-off itself is only visible through error frames)."""
        self.counters.tx_failures += 1
        fails = self._send_failures
        fails.append(now)
        if len(fails) == fails.maxlen and now - fails[0] <= 0.1:
            self._bus_error_until = now + self.bus_error_hold

    def report_overruns(self, missed: int) -> None:
        self.counters.overruns += missed

    # -- helpers ---------------------------------------------------------------------------------------
    def _is_stale(self, pump: float, turbine: float, now: float) -> bool:
        """Whether a speed value (RPM, as sent) is frozen: it stayed put while the model says its shaft
        moved (:class:`~tcu.plausibility.FreezeMonitor`)."""
        frozen_p, frozen_t = self.freeze.update(pump, turbine, self.pressure, self._engine_torque(), now)
        return frozen_p or frozen_t

    def _in_drive(self, engine_torque: float, now: float) -> bool:
        """Whether the engine has driven (torque >= ``drive_torque_min``) for ``reverse_slip_settle``."""
        cfg = self.config
        if not engine_torque >= cfg.drive_torque_min:  # NaN (invalid signal) is not drive either
            self._drive_since = None
            return False
        if self._drive_since is None:
            self._drive_since = now
        return now - self._drive_since >= cfg.reverse_slip_settle - 1e-9

    def _read_speeds(self, now: float, in_drive: bool) -> bool:
        """Update ``omega_p/omega_t`` from a fresh speed frame; return plausibility of the sample."""
        st = self._speed
        if not st.fresh:
            return self._implausible_run < self.config.implausible_after
        st.fresh = False
        v = st.values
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
        if self._is_stale(v["PumpSpeed"], v["TurbineSpeed"], now):
            ok = False
            self.counters.stale_samples += 1
        if self._last_speeds is not None:
            # the step allowed grows with the time since the sample it is compared with: after lost or
            # late frames the shafts have had that long to accelerate
            limit = cfg.max_accel * max(now - self._last_speeds_time, cfg.tick)
            lp, lt = self._last_speeds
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
            if self.state != TccState.SLIP:
                res.reset()
                self._residual_run = 0
            elif ok:
                if res.plausible(wp, wt, self.pressure, self._engine_torque(), now):
                    self._residual_run = 0
                else:
                    ok = False
                    self.counters.residual_alarms += 1
                    self._residual_run += 1
                    if self._residual_run >= cfg.implausible_after:
                        # speeds the driveline cannot produce: a forger (or a sensor) that keeps going, and
                        # that the monitor, which judges only in SLIP, could never see healed -- latched
                        # until restart, so the TCU does not re-engage into the same forged speeds
                        self.residual_latched = True
        if ok:
            self._implausible_run = 0
            self.omega_p, self.omega_t = wp, wt
            self._last_speeds, self._last_speeds_time = (wp, wt), now
            self._last_rejected = None
        else:
            if not repeated_glitch:
                self._implausible_run += 1
            self._last_rejected = (wp, wt)
            self.counters.implausible_samples += 1
            if self._implausible_run >= cfg.implausible_after:
                # re-anchor so a genuine level change can recover
                self._last_speeds, self._last_speeds_time = (wp, wt), now
        return self._implausible_run < cfg.implausible_after

    def _engine_torque(self) -> float:
        st = self._torque
        if st.valid and st.values.get("EngineTorqueValid", 0) > 0.5:
            return float(st.values["EngineTorque"])
        return math.nan

    def _tester_request(self) -> tuple[bool, float]:
        cfg = self.config
        st = self._tester
        if cfg.always_enabled:
            return True, cfg.slip_target or 50.0 * RAD_S_PER_RPM
        if not st.valid:
            return False, self.slip_target
        enabled = st.values.get("SlipControlEnable", 0) > 0.5
        target = cfg.slip_target if cfg.slip_target is not None else st.values["SlipTargetRequest"] * RAD_S_PER_RPM
        return enabled, target

    ENTRY_FILTER_POLE = 2 * math.pi * 10.0
    """rad/s: the slip and its rate are low-passed at 10 Hz while engaging, below the 40-50 Hz firing ripple."""

    def _predicted_entry_slip(self, slip: float, dt: float) -> float:
        """Slip ``entry_lead`` s ahead, from the low-passed slip and its low-passed rate (rad/s)."""
        lp, rate = self._slip_filter, self._slip_rate_filter
        p = self.ENTRY_FILTER_POLE
        if not self._entry_filters_primed:
            lp.reset(p * slip)
            rate.reset(0.0)
            self._entry_filters_primed = True
        prev = lp.y
        lp.step(p * slip, dt)
        rate.step(p * (lp.y - prev) / dt, dt)
        return lp.y + rate.y * self.config.entry_lead

    def _reference(self, target: float, dt: float) -> float:
        """The controller's slip target (rad/s): the entry ramp from the slip at hand-over, then the tester's."""
        ramp = self._entry_target
        if ramp is None:
            return target
        step = self.config.entry_target_rate * dt
        ramp = max(target, ramp - step) if ramp > target else min(target, ramp + step)
        self._entry_target = None if ramp == target else ramp
        return ramp

    def _enter_failsafe(self, causes: Fault) -> None:
        self.state = TccState.FAIL_SAFE
        c = self.counters
        c.failsafe_entries += 1
        key = "|".join(f.name or "" for f in Fault if f and f in causes)
        c.failsafe_causes[key] = c.failsafe_causes.get(key, 0) + 1

    # -- tick ------------------------------------------------------------------------------------------
    def tick(self, now: float) -> list[can.Message]:
        """One control period at time ``now`` (s).  Returns frames to send."""
        cfg = self.config
        dt = cfg.tick if self.last_time is None else now - self.last_time
        if dt <= 0:
            dt = cfg.tick
        gap = self.last_time is not None and dt > self._actuator_timeout + 1e-9
        self.last_time = now
        self.counters.ticks += 1
        self.rx.update(now)
        if gap:
            # no command reached the actuator for longer than its timeout: it has released the clutch on its
            # own.  Start again from zero pressure and re-engage by the ramp once the inputs have been
            # healthy for recovery_time; the controller never sees the gap as one long dt.
            self.counters.output_gaps += 1
            self.controller.stage.reset(0.0)
            if self.state in (TccState.ENGAGING, TccState.SLIP):
                self.state = TccState.OPEN
            self._healthy_since = None
            self.freeze.reset()
            if self.residual is not None:
                self.residual.reset()
        engine_torque = self._engine_torque()
        plausible = self._read_speeds(now, self._in_drive(engine_torque, now))
        faults = self.faults & Fault.FOREIGN_COMMAND
        if not self._speed.valid:
            faults |= Fault.SENSOR_INVALID
        if not plausible or self.residual_latched:
            faults |= Fault.IMPLAUSIBLE_SENSOR
        if now < self._bus_error_until:
            faults |= Fault.BUS_ERROR
        if not math.isfinite(engine_torque):
            faults |= Fault.ENGINE_TORQUE_INVALID
        enabled, target = self._tester_request()
        if not self._tester.valid and not cfg.always_enabled:
            faults |= Fault.TESTER_TIMEOUT
        self.counters.flood_windows = self.rx.floods
        self.slip_target = target
        stage = self.controller.stage
        slip = self.omega_p - self.omega_t
        failsafe_cause = bool(faults & FAILSAFE_CAUSES)

        if failsafe_cause:
            self._healthy_since = None
        elif self._healthy_since is None:
            self._healthy_since = now
        healthy = self._healthy_since is not None and now - self._healthy_since >= cfg.recovery_time - 1e-9
        if failsafe_cause and self.state not in (TccState.FAIL_SAFE, TccState.OPEN):
            self._enter_failsafe(faults & FAILSAFE_CAUSES)
        if self.state == TccState.FAIL_SAFE:
            out = stage.ramp_to(0.0, cfg.release_rate, dt)
            if healthy:
                self.state = TccState.OPEN
        elif self.state == TccState.OPEN and not (enabled and healthy):
            out = stage.ramp_to(0.0, cfg.release_rate, dt)
        elif not enabled:
            self.state = TccState.OPEN
            out = stage.ramp_to(0.0, cfg.release_rate, dt)
        elif self.state == TccState.OPEN:  # enabled and healthy
            self.state = TccState.ENGAGING
            self._entry_filters_primed = False
            out = stage.ramp_to(max(stage.pressure, stage.p_stroke), cfg.release_rate, dt)
        elif self.state == TccState.ENGAGING:
            out = stage.ramp_to(cfg.entry_pressure_max, cfg.engage_rate, dt, floor=stage.p_stroke)
            predicted = self._predicted_entry_slip(slip, dt)
            if predicted < target + cfg.entry_margin or stage.pressure >= cfg.entry_pressure_max - 1.0:
                self.state = TccState.SLIP
                self._slip_since = now
                self._entry_target = slip
                self.controller.reset(self.omega_p, self.omega_t, stage.pressure, engine_torque)
        else:  # SLIP
            reference = self._reference(target, dt)
            learn = (
                now - self._slip_since >= cfg.learn_after
                and self._entry_target is None
                and not faults & ~Fault.ENGINE_TORQUE_INVALID
                and abs(slip - target) * RPM_PER_RAD_S < cfg.learn_band_rpm
            )
            rec = self.controller.step(self.omega_p, self.omega_t, reference, engine_torque, dt, learn)
            faults |= rec.faults
            if rec.faults & Fault.CONTROLLER_NONFINITE:
                self._enter_failsafe(Fault.CONTROLLER_NONFINITE)
            out = None
        self.pressure = stage.pressure if out is None else out.pressure
        self.faults = faults
        return self._frames(now, slip)

    def _frames(self, now: float, slip: float) -> list[can.Message]:
        k = self.counters.ticks - 1
        frames = []
        if k % self._command_every == 0:
            frames.append(
                self.tx.frame(
                    "TCC_COMMAND",
                    {
                        "TccMode": float(self.state),
                        "ClutchPressureCmd": self.pressure / PA_PER_KPA,
                    },
                    now,
                )
            )
        if k % self._status_every == 0:
            frames.append(self.status_frame(now, slip))
        if k % self._diag_every == 0:
            frames.append(self.diag_frame(now))
        if self._diag2_every and k % self._diag2_every == self._diag2_every // 2:  # half a cycle after TCU_DIAG
            frames.append(self.diag2_frame(now))
        return frames

    def diag_frame(self, now: float) -> can.Message:
        """TCU_DIAG: counters saturate at their signal's maximum and ``CounterSaturated`` then says so (a
        reader cannot mistake a stopped counter for a quiet bus); ``RxFlood`` while an ID is flooded."""
        c = self.counters
        raw = {
            "OverrunCount": (c.overruns, 65535),
            "RejectedFrames": (self.rx.rejected_total, 65535),
            "FailSafeEntries": (c.failsafe_entries, 255),
            "ForeignCommandFrames": (c.foreign_commands, 255),
        }
        values = {name: float(min(v, top)) for name, (v, top) in raw.items()}
        values["CounterSaturated"] = float(any(v >= top for v, top in raw.values()))
        values["RxFlood"] = float(self.rx.flooded(now))
        return self.tx.frame("TCU_DIAG", values, now)

    DIAG2_ROLLING: tuple[tuple[str, int], ...] = (
        ("OutputGaps", 16),
        ("TxFailures", 4096),
        ("StaleFrames", 4096),
        ("FloodWindows", 256),
        ("ResidualAlarms", 256),
        ("StaleSamples", 256),
    )
    """TCU_DIAG2's signals and their modulus (2^length)."""

    def diag2_counts(self) -> dict[str, int]:
        """The full counts TCU_DIAG2 reports (before the modulus), by signal name."""
        c = self.counters
        return {
            "OutputGaps": c.output_gaps,
            "TxFailures": c.tx_failures,
            "StaleFrames": self.rx.counts[Classification.STALE],
            "FloodWindows": self.rx.floods,
            "ResidualAlarms": c.residual_alarms,
            "StaleSamples": c.stale_samples,
        }

    def diag2_frame(self, now: float) -> can.Message:
        """TCU_DIAG2: the counters TCU_DIAG has no room for, as rolling counters (count modulo 2^length: they
        never stop; a reader takes the difference of consecutive frames modulo 2^length)."""
        counts = self.diag2_counts()
        return self.tx.frame("TCU_DIAG2", {n: float(counts[n] % m) for n, m in self.DIAG2_ROLLING}, now)

    def status_frame(self, now: float, slip: float | None = None) -> can.Message:
        from tcu.faults import fault_signals  # one 1-bit signal per flag (the DBC's FaultXxx)

        slip = self.omega_p - self.omega_t if slip is None else slip
        return self.tx.frame(
            "TCU_STATUS",
            {
                "TccState": float(self.state),
                "ActiveController": float(self.controller.code),
                **fault_signals(self.faults),
                "SlipTarget": self.slip_target * RPM_PER_RAD_S,
                "MeasuredSlip": slip * RPM_PER_RAD_S,
                "EstDisturbance": self.controller.record.disturbance if self.state == TccState.SLIP else 0.0,
            },
            now,
        )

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
        self.state = TccState.OPEN
        self.pressure = 0.0
        self.controller.stage.reset(0.0)
        return [
            self.tx.frame("TCC_COMMAND", {"TccMode": float(TccState.OPEN), "ClutchPressureCmd": 0.0}, now),
            self.status_frame(now),
        ]

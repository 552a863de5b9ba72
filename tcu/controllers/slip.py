"""Controllers in the form the TCU runs, and in the thesis' form for the study.

:func:`make_slip_controller` builds one of ``idobc``, ``ddobc``, ``dopc``, ``pi`` for the physical
single-input plant from the TCU's nominal model: one input (clutch torque, then pressure through the
shared :class:`OutputStage`), pump and turbine speed measured, stator estimated.
:func:`tcu.controllers.thesis.make_thesis_controller` builds the same laws on the thesis' ``B = I, C = I``
model, as printed and as tuned here.

Design choices (physical form, from the nominal model only -- never from the emulator's parameters)
-------------------------------------------------------------------------------------------------
* Feedback: the slip mode's pole is moved to ``-slip_pole`` (13 rad/s: a 77 ms time constant, 3x slower
  than the ~25 ms hydraulic lag + delay the nominal model does not contain); the other reachable pole
  (the stator mode, -9.8 1/s) is kept where it is -- moving it would need large gains on an estimated
  state.  The total-momentum mode is not reachable and is left alone (design notes §2).
* Disturbances: on the pump and turbine rows (``W = [e1 e2]``) -- with two measurements at most two
  disturbance channels are observable.
* Observer / SVF bandwidths stay below the firing frequency (40-50 Hz, 250-310 rad/s) so the
  cancellation does not chase the very pulses slip mode is meant to absorb in the converter.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tcc_shared.errors import ConfigError
from tcc_shared.physics.converter import CapacityMap
from tcc_shared.physics.linear_model import SLIP_ROW, FloatArray, LinearModel, physical_form
from tcc_shared.physics.params import NominalModel
from tcc_shared.units import RAD_S_PER_RPM
from tcu.controllers.actuator import ActuatorLead, ActuatorModel
from tcu.controllers.adaptation import Calibration, ClutchAdaptation
from tcu.controllers.core import DDobcCore, DopcCore, IDobcCore, PiCore
from tcu.controllers.design import Cancellation
from tcu.controllers.estimators import EstimatorKind
from tcu.controllers.firing import FiringNotch
from tcu.controllers.output_stage import OutputStage
from tcu.controllers.reference import ReferenceLead, StaircaseSlope
from tcu.faults import Fault

ControllerName = Literal["idobc", "ddobc", "dopc", "pi"]
CONTROLLERS: tuple[ControllerName, ...] = ("idobc", "ddobc", "dopc", "pi")


class _ControllerCodes(dict[str, int]):
    """The built-ins' codes; a plugged controller's from :mod:`tcu.controllers.registry` on lookup."""

    _plugged: dict[str, int] = {}  # noqa: RUF012 -- a cache, so that a status frame costs no entry-point scan

    def __missing__(self, name: str) -> int:
        if name not in self._plugged:
            from tcu.controllers.registry import resolve

            self._plugged[name] = resolve(name).code
        return self._plugged[name]


CONTROLLER_CODES = _ControllerCodes({"pi": 0, "dopc": 1, "ddobc": 2, "idobc": 3})
"""Values of ``TCU_STATUS.ActiveController`` (the DBC's VAL_ table); a plugged controller reports its
``code`` (default :data:`tcu.controllers.registry.PLUGIN_CODE`)."""

Core = DDobcCore | IDobcCore | DopcCore | PiCore


@dataclass(frozen=True)
class ControllerConfig:
    """Tuning of every controller (physical form defaults), validated."""

    slip_pole: float = 13.0
    """rad/s, closed-loop slip pole of the state-feedback designs: the fastest that gives I-DOBC 45 deg
    of phase margin on the nominal model with the nominal actuator (``tcc-study margins --design``)."""
    observer_poles: tuple[float, ...] = (-13.8, -15.18, -16.56, -17.94, -138.0)
    """D-DOBC augmented observer poles, rad/s (5 = 3 states + 2 disturbances): the fastest set (slowest
    pole x 1.0, 1.1, 1.2, 1.3 and one pole 10x faster, :data:`tcc_tools.margins.OBSERVER_SPREAD`) that
    gives 45 deg of phase margin and 6 dB of gain margin with the slip pole above (same rule)."""
    uio_rates: tuple[float, ...] = (100.0, 100.0)
    """I-DOBC UIO error rates of the measured directions, 1/s."""
    svf_pole: float = 50.0
    """I-DOBC state-variable filter pole p, rad/s: the D-DOBC observer's bandwidth (40-60 rad/s), so the
    two disturbance estimates are compared like for like; 8 Hz, well below the firing frequency."""
    estimator: EstimatorKind = "rls"
    rls_forgetting: float = 0.95
    """Per 1 ms; the RLS's steady gain 1 - lambda = 0.05 per ms is again a ~50 rad/s bandwidth."""
    lms_mu: float = 0.05
    cancellation: Cancellation = "steady"
    """``steady``: the gain that cancels the disturbance's effect on slip; ``pinv``: the thesis' B^+."""
    dopc_q_over_r: float = 1.5e4
    """Q/R, normalised so it gives the same per-step contraction as in the thesis form: the fastest with
    6 dB of gain margin on the nominal model (no Q/R reaches 45 deg; the thesis' 'slow' 3e4 leaves 0.2 dB
    once the actuator and the driveline's compliance are in the loop)."""
    dopc_mu: float = 0.02
    pi_bandwidth: float = 10.0
    """rad/s, the PI's natural frequency: the fastest with 45 deg of phase margin and 6 dB of gain margin
    (same rule; the gain margin at the driveline mode decides)."""
    pi_damping: float = 0.9
    rate_limit: float = 100e5
    """Output stage pressure rate limit, Pa/s (100 bar/s)."""
    stroke_tolerance: float = 0.25
    """Part-to-part tolerance of the kiss point, fraction of the nominal stroke pressure: slip control may
    go this far below it (see :mod:`tcu.controllers.output_stage`)."""
    integral_pole: float = 3.0
    """rad/s, integral action of the state-feedback designs (0: none): removes the steady error a slowly
    ramping load leaves behind a constant-disturbance observer; well below the slip pole."""
    feedforward: bool = True
    """ENGINE_TORQUE as a measured disturbance (feed-forward) in every controller."""
    feedforward_lead: bool = True
    """Extrapolate ENGINE_TORQUE by ``torque_signal_latency``, where the controller uses it: in I-DOBC and
    D-DOBC inside the known input ``w`` of observer and regulator (:data:`LEAD_IN_KNOWN_INPUT`), in the PI
    and DA-DOPC on the feed-forward torque.  In a DOBC a lead on the request alone would count the latency
    twice -- while the reported torque lags, the speeds move the disturbance estimate by the torque not yet
    reported -- whereas led inside ``w`` the observer's model and the plant agree.  A plug-in's
    feed-forward is its own (no lead)."""
    feedforward_preview: float | None = None
    """s by which the torque request leads ENGINE_TORQUE's change beyond its latency (with
    ``feedforward_lead``): the clutch torque is to arrive when the engine's does, after the apply
    circuit's dead time and the command's transport.  None: the nominal actuator's dead time plus one
    control tick (:data:`COMMAND_TRANSPORT`), 6 ms.  On the request in every controller: in I-DOBC and
    D-DOBC the observers' model already delays the command by the dead time, so the preview is not
    part of ``w``."""
    torque_signal_latency: float = 0.025
    """s, how late ENGINE_TORQUE reports the engine's torque: the ECM torque model's lag (~20 ms) plus half
    its 10 ms cycle -- a calibration of the powertrain CAN signal, from the ECM's specification."""
    actuator_lead: float = 0.3
    """Ratio alpha of the lead ``(tau s + 1)/(alpha tau s + 1)`` on the torque request, ``tau`` the
    nominal actuator lag: it cancels the lag's pole up to 1/(alpha tau); 1 disables it."""
    adaptation: bool = True
    """Learn the clutch's torque per Pa and kiss point in a held slip."""
    bumpless_calibration: bool = True
    """Hand a learned level of the clutch line to the loop at the next engagement, without a pressure step
    (:class:`SlipController`); False: apply it at once."""
    firings_per_rev: float = 2.0
    """Firings per crank revolution of the engine the TCU is calibrated for (4 cylinders: 2): the firing
    notch's frequency (:class:`tcu.controllers.firing.FiringNotch`)."""
    firing_notch_full_hz: float = 24.0
    """Hz: the firing notch acts at full depth up to this firing frequency ..."""
    firing_notch_max_hz: float = 28.0
    """... and fades out linearly to none at this one (0 disables the notch)."""
    firing_notch_q: float = 1.0
    """Quality factor of the firing notch."""
    reference_lead: bool = True
    """Lead the tester's slip target by the loop's lag while it ramps, ``r + lag r'``
    (:class:`tcu.controllers.reference.ReferenceLead`): the lag starts from the nominal closed loop's
    (:func:`nominal_ramp_lag`) or a stored calibration's and is learned from the ramps."""
    reference_lag_learning: float = 0.2
    """s, how fast the reference lead's lag is learned (0: never; it stays at its start)."""
    kernels: bool = True
    """Run the cores' plain-float kernels (``step_floats``) in the 1 ms loop; ``False`` runs their numpy
    reference (``step`` on arrays).  They agree to rounding (``tests/test_controller_kernels.py``)."""

    def __post_init__(self) -> None:
        for name in ("slip_pole", "svf_pole", "dopc_q_over_r", "pi_bandwidth", "pi_damping", "rate_limit"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"controller config: {name} must be a finite positive number, got {v!r}")
        if not (math.isfinite(self.actuator_lead) and 0.05 <= self.actuator_lead <= 1.0):
            raise ConfigError("controller config: actuator_lead must be within 0.05..1")
        if not (math.isfinite(self.torque_signal_latency) and 0.0 <= self.torque_signal_latency <= 0.5):
            raise ConfigError("controller config: torque_signal_latency must be within 0..0.5 s")
        if not (math.isfinite(self.integral_pole) and self.integral_pole >= 0.0):
            raise ConfigError("controller config: integral_pole must be a finite number >= 0 rad/s")
        if not 0.0 < self.rls_forgetting <= 1.0:
            raise ConfigError("controller config: rls_forgetting must be in (0, 1]")
        for name in ("lms_mu", "dopc_mu"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(f"controller config: {name} must be in (0, 1)")
        if any((not math.isfinite(p)) or p >= 0 for p in self.observer_poles):
            raise ConfigError("controller config: observer poles must be finite and negative")
        if self.cancellation not in ("steady", "pinv"):
            raise ConfigError("controller config: cancellation must be 'steady' or 'pinv'")
        if self.estimator not in ("rls", "lms"):
            raise ConfigError("controller config: estimator must be 'rls' or 'lms'")
        if not (math.isfinite(self.firings_per_rev) and 0.5 <= self.firings_per_rev <= 8.0):
            raise ConfigError("controller config: firings_per_rev must be within 0.5..8 (cylinders / 2)")
        if self.firing_notch_max_hz != 0 and not (
            math.isfinite(self.firing_notch_max_hz) and 10.0 < self.firing_notch_full_hz <= self.firing_notch_max_hz
        ):
            raise ConfigError(
                "controller config: the firing notch needs 10 Hz < firing_notch_full_hz <= firing_notch_max_hz"
                " (firing_notch_max_hz = 0: off)"
            )
        if not (math.isfinite(self.firing_notch_q) and 0.3 <= self.firing_notch_q <= 20.0):
            raise ConfigError("controller config: firing_notch_q must be within 0.3..20")
        if self.feedforward_preview is not None and not (
            math.isfinite(self.feedforward_preview) and 0.0 <= self.feedforward_preview <= 0.1
        ):
            raise ConfigError("controller config: feedforward_preview must be within 0..0.1 s (None: the actuator's)")
        if not (math.isfinite(self.reference_lag_learning) and 0.0 <= self.reference_lag_learning <= 60.0):
            raise ConfigError("controller config: reference_lag_learning must be within 0..60 s (0: no learning)")


COMMAND_TRANSPORT = 1e-3
"""s: a pressure command reaches the actuator at the plant's next 1 ms step (one control tick, as in the
margins' loop model, :mod:`tcc_tools.margins`)."""

LEAD_IN_KNOWN_INPUT: frozenset[str] = frozenset({"idobc", "ddobc"})
"""Controllers whose ENGINE_TORQUE lead goes into the cores' known input ``w`` (the others': onto the
feed-forward torque), :attr:`ControllerConfig.feedforward_lead`."""

PHYSICAL_W: FloatArray = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])


def _stator_pole(model: LinearModel) -> float:
    """Open-loop reachable eigenvalue that is not the slip mode (the stator mode)."""
    from tcc_shared.physics.linear_model import controllable_subspace

    V = controllable_subspace(model.A, model.B)
    eig = np.linalg.eigvals(V.T @ model.A @ V).real
    return float(eig.min())


def _controller_name(name: str) -> ControllerName:
    """A built-in's name as is; a registered or ``MODULE:CLASS`` plug-in's once it resolves
    (:func:`tcu.controllers.registry.resolve`: one-line :class:`ConfigError` otherwise)."""
    for known in CONTROLLERS:
        if name == known:
            return known
    from tcu.controllers.registry import resolve

    return resolve(name).name  # type: ignore[return-value]


def physical_core(name: ControllerName, model: LinearModel, cfg: ControllerConfig) -> Core:
    """The core of controller ``name`` for the physical single-input model."""
    C_r = SLIP_ROW[None, :]
    poles = [-cfg.slip_pole, _stator_pole(model)]
    known = model.G_w[:, 0] if cfg.feedforward else None  # ENGINE_TORQUE on the pump shaft
    integral = [-cfg.integral_pole] if cfg.integral_pole > 0 else None
    kernel = cfg.kernels
    if name == "ddobc":
        return DDobcCore(
            model, PHYSICAL_W, C_r, poles, list(cfg.observer_poles), cfg.cancellation, known, integral, kernel
        )
    if name == "idobc":
        return IDobcCore(
            model,
            PHYSICAL_W,
            C_r,
            poles,
            list(cfg.uio_rates),
            cfg.svf_pole,
            cfg.estimator,
            cfg.rls_forgetting,
            cfg.lms_mu,
            cfg.cancellation,
            known,
            integral,
            kernel,
        )
    if name == "dopc":
        return DopcCore(model, C_r, cfg.dopc_q_over_r, cfg.dopc_mu, known, kernel)
    if name == "pi":
        return PiCore(model, C_r, cfg.pi_bandwidth, cfg.pi_damping, kernel)
    raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")


@dataclass
class ControlRecord:
    """One tick of a slip controller, SI (the TCU's log record)."""

    pressure: float = 0.0
    torque_request: float = 0.0
    applied_torque: float = 0.0
    saturation: int = 0
    disturbance: float = 0.0
    """Estimated slip disturbance as the clutch torque that cancels it, N·m."""
    feedforward: float = 0.0
    """Clutch torque asked for by the measured engine torque (lead included), N·m."""
    faults: Fault = Fault.NONE


@dataclass
class SlipController:
    """Physical-form controller: a core, the engine-torque feed-forward, the actuator prediction, the
    clutch adaptation and the output stage.

    * ENGINE_TORQUE is a measured disturbance for every controller: the model-based cores take it as the
      known input ``w`` (observer and regulator), the PI adds ``T_e - T_pump(omega_p, omega_p - s*)``.
      While the signal is invalid the last valid value is held, so a change then reaches the
      disturbance estimate instead (estimation alone); before any valid value ``w = 0``.
    * A lead of ``lead_time`` (ENGINE_TORQUE's latency) on the engine torque -- inside the known input
      ``w`` with ``lead_in_known_input`` (the DOBCs), on the feed-forward torque otherwise -- a further
      ``preview_time`` (the apply circuit's dead time and transport) on the request, and the actuator lead
      :class:`ActuatorLead` on the whole request: the loop is designed for the actuator the thesis leaves
      out (margins: :mod:`tcc_tools.margins`).
    * The observers integrate the clutch torque the actuator model predicts, not the command.
    * With ``adaptation`` the stage's calibration follows :class:`ClutchAdaptation` while the shell
      allows learning (``learn``).  With ``bumpless_calibration`` a change of the line's *level* is
      handed to the loop at the next reset: the torque the new line adds at the adaptation's operating
      pressure (where the slope pivots, so a slope update adds nothing there) joins a hand-over torque
      ``b`` that is added to the request and taken out of the torque fed back to the core.  The learned
      slope acts at once (the loop's gain, and the torque of the present excursion from the operating
      point); a reset (the next engagement) starts from the whole learned line with ``b = 0``.  Why:
      applied at once, each level update is a torque step inside the loop and the level's convergence a
      ramp the loop follows with a steady error, where production TCUs apply an adapted clutch value at
      the next engagement.

    Pure object.  ``step`` never raises: a non-finite input, state or output releases the clutch
    (0 Pa) and sets :attr:`Fault.CONTROLLER_NONFINITE`; the caller resets it before reuse.
    """

    name: ControllerName
    core: Core
    model: LinearModel
    stage: OutputStage
    capacity_map: CapacityMap
    actuator: ActuatorModel
    adaptation: ClutchAdaptation | None = None
    feedforward: bool = True
    lead_time: float = 0.0
    preview_time: float = 0.0
    """s by which the request leads the engine torque's change beyond ``lead_time``: the apply circuit's
    dead time and the command's transport, so that the clutch torque arrives with the engine's.  On the
    request only -- the observers' model already delays the command by the dead time."""
    lead_in_known_input: bool = False
    """Add the lead to the cores' known input ``w`` (observer and regulator) instead of the request."""
    ff_gain: float = 1.0
    """Steady clutch torque per N·m of engine torque in the core's law (the lead's gain)."""
    lead: ActuatorLead | None = None
    """Lead on the torque request against the actuator's lag."""
    bumpless_calibration: bool = True
    """Hand a learned level to the loop at the next reset (see above); False: at once."""
    notch: FiringNotch | None = None
    """Engine-order notch on the measured speeds, ahead of everything else (None: the speeds as measured)."""
    handover_torque: float = 0.0
    """``b``, N·m: the level learned since the last reset, not yet handed to the core -- the sum of each
    update's change of the line's torque at the adaptation's operating pressure."""

    reference_lead: ReferenceLead | None = None
    """The tester's target led by the loop's learned lag (the shell, :class:`tcu.handover.Handover`, applies
    it once the entry ramp is done); None: the target as it comes."""

    _applied: float = 0.0
    _limit: int = 0
    _te: float = math.nan
    record: ControlRecord = field(default_factory=ControlRecord)

    def __post_init__(self) -> None:
        self._te_stair = StaircaseSlope(0.01)
        self._slip_gain = float(-(SLIP_ROW @ self.model.B)[0])
        builtin = isinstance(self.core, (DDobcCore, IDobcCore, DopcCore, PiCore))
        self._kernel = builtin and self.core.kernel  # a plugged core has its own step only
        self._is_pi = isinstance(self.core, PiCore)

    @property
    def code(self) -> int:
        return CONTROLLER_CODES[self.name]

    @property
    def reference_lag(self) -> float | None:
        """s, the reference lead's lag in use (None without a reference lead)."""
        return None if self.reference_lead is None else self.reference_lead.lag

    @property
    def torque_cycle(self) -> float:
        """s, ENGINE_TORQUE's cycle time (the shell sets it from the DBC; default 10 ms)."""
        return self._te_stair.cycle

    @torque_cycle.setter
    def torque_cycle(self, value: float) -> None:
        self._te_stair.cycle = value

    def reset(self, omega_p: float, omega_t: float, pressure: float, engine_torque: float = math.nan) -> None:
        """Bumpless start from measured speeds and the pressure currently applied."""
        self.stage.reset(pressure)
        self.actuator.reset(self.stage.pressure)
        self._applied = self.stage.capacity(self.stage.pressure)
        self.handover_torque = 0.0
        if self.lead is not None:
            self.lead.reset(self._applied)
        self._limit = 0
        if self.notch is not None:
            self.notch.reset(omega_p, omega_t)
        if math.isfinite(engine_torque):
            self._te = engine_torque
        self._te_stair.reset()
        w = self._w()
        y = np.array([omega_p, omega_t])
        u0 = np.array([self._applied])
        if isinstance(self.core, PiCore):
            ff = self._pi_feedforward(omega_p, omega_p - omega_t)
            self.core.reset(y, u0, integral_input=np.array([self._applied - ff]))
        else:
            self.core.reset(y, u0, w)
        self.record = ControlRecord(pressure=self.stage.pressure, applied_torque=self._applied)

    def _w(self) -> float:
        return self._te if self.feedforward and math.isfinite(self._te) else 0.0

    def _pi_feedforward(self, omega_p: float, slip_target: float) -> float:
        """``T_ff = T_engine - T_pump(omega_p, omega_p - s*)``: the clutch torque that balances the pump
        shaft at the *target* slip, with the converter's capacity from the TCU's K-factor map.  At the
        target, not the measured slip: fed back, the capacity's slope would cancel the PI's
        proportional gain."""
        if not (self.feedforward and math.isfinite(self._te)):
            return 0.0
        return max(self._te - self.capacity_map.pump_torque(omega_p, omega_p - slip_target), 0.0)

    def _lead(self, engine_torque: float, dt: float) -> float:
        """How much the engine torque will have moved ``lead_time`` ahead of its last report, N·m of
        engine torque (0 while invalid or steady).

        ENGINE_TORQUE is a staircase (one value per ``torque_cycle``) that lags the engine by the ECM's
        torque model; the slope between its last two values, held for at most 1.5 cycles, extrapolates
        it by its age plus ``lead_time`` (:class:`~tcu.controllers.reference.StaircaseSlope`).  A filtered
        derivative would add its own lag to the lead."""
        stair = self._te_stair
        if not (self.feedforward and self.lead_time > 0.0 and math.isfinite(engine_torque)):
            stair.reset()
            return 0.0
        slope = stair.step(engine_torque, dt)
        return slope * (stair.age + self.lead_time)

    def step(
        self,
        omega_p: float,
        omega_t: float,
        slip_target: float,
        engine_torque: float,
        dt: float,
        learn: bool = False,
    ) -> ControlRecord:
        """One control tick: measured speeds (rad/s), slip target (rad/s), broadcast engine torque
        (N·m, NaN when unknown), the real ``dt`` (s) and whether the shell allows the clutch adaptation
        to learn (a held slip, no fault).  Returns the record with the pressure (Pa)."""
        rec = self.record
        faults = Fault.NONE
        try:
            if not (math.isfinite(omega_p) and math.isfinite(omega_t) and math.isfinite(slip_target) and dt > 0):
                raise FloatingPointError
            if self.notch is not None:
                omega_p, omega_t = self.notch.step(omega_p, omega_t, dt)
            te_valid = math.isfinite(engine_torque)
            if te_valid:
                self._te = engine_torque
            w = self._w()
            ahead = self._lead(engine_torque, dt)
            preview = self._te_stair.slope * self.preview_time
            if self.lead_in_known_input:
                w += ahead  # (4.9)-(4.11) and the observers take the torque as it will be reported
                ff = self.ff_gain * preview  # the request, ahead of the apply circuit's dead time
            else:
                ff = self.ff_gain * (ahead + preview)
            if self._kernel:
                u0 = self.core.step_floats((omega_p, omega_t), (slip_target,), (self._applied,), self._limit, dt, w)[0]
            else:
                u = self.core.step(
                    np.array([omega_p, omega_t]),
                    np.array([slip_target]),
                    np.array([self._applied]),
                    self._limit,
                    dt,
                    w=w,
                )
                u0 = float(u[0])
            if self._is_pi:
                ff += self._pi_feedforward(omega_p, slip_target)
            request = u0 + ff
            if self.lead is not None:
                request = self.lead.step(request, dt)
            request += self.handover_torque
            out = self.stage.step(request, dt, drive=omega_p >= omega_t)
            if out.nonfinite:
                raise FloatingPointError
            applied = self.actuator.step(out.pressure, dt)
            if self.adaptation is not None:
                ok = learn and te_valid and out.saturation == 0
                cal = self.adaptation.step(omega_p, omega_t, engine_torque, applied, dt, ok)
                if cal.updates and ok:
                    stage = self.stage
                    p = self.adaptation.operating_pressure
                    if self.bumpless_calibration and p == p:  # the level's change: the lines at the pivot
                        old = stage.torque_per_pa * (p - stage.p_stroke)
                        self.handover_torque += cal.torque_per_pa * (p - cal.kiss_pa) - old
                    stage.calibrate(cal.torque_per_pa, cal.kiss_pa)
        except (FloatingPointError, ValueError, ArithmeticError, np.linalg.LinAlgError):
            self.stage.reset(0.0)
            self._applied, self._limit = 0.0, 0
            rec.pressure, rec.torque_request, rec.applied_torque = 0.0, math.nan, 0.0
            rec.saturation, rec.faults = 0, Fault.CONTROLLER_NONFINITE
            return rec
        self._applied, self._limit = self.stage.capacity(applied) - self.handover_torque, out.limit
        if out.saturation:
            faults |= Fault.OUTPUT_SATURATED
        rec.pressure, rec.torque_request, rec.applied_torque = out.pressure, request, out.applied_torque
        rec.saturation, rec.faults, rec.feedforward = out.saturation, faults, ff
        rec.disturbance = self._disturbance(dt)
        return rec

    def _disturbance(self, dt: float) -> float:
        core = self.core
        if isinstance(core, (DDobcCore, IDobcCore)):
            d = core.d_values
            value = (d[0] - d[1]) / self._slip_gain  # C_s W d
        elif isinstance(core, DopcCore):  # the clutch torque the estimate commands
            if self._kernel:
                value = -sum(g * v for g, v in zip(core.gain_rows(dt)[0], core.d_values, strict=True))
            else:
                value = -float((core._gain_for(dt) @ core.d_hat)[0])
        else:
            value = float(-(core.g_pinv @ (core.ki * core.integral))[0]) if core.integral.size else 0.0
        return value if math.isfinite(value) else 0.0


def make_slip_controller(
    name: str,
    nominal: NominalModel | None = None,
    config: ControllerConfig | None = None,
    calibration: Calibration | None = None,
) -> SlipController:
    """Build the physical-form controller ``name`` from the TCU's nominal model (and a stored clutch
    calibration, default the nominal clutch's)."""
    name = _controller_name(name)
    nominal = nominal or NominalModel()
    cfg = config or ControllerConfig()
    model = physical_form(nominal)
    if name in CONTROLLERS:
        core = physical_core(name, model, cfg)
    else:  # a plug-in: the same shell (output stage, actuator model, adaptation, fail-safe) around it
        from tcu.controllers.registry import plugged_core

        core = plugged_core(name, model, cfg, nominal)  # type: ignore[assignment]
    stage = OutputStage(nominal.clutch, rate_limit=cfg.rate_limit, stroke_tolerance=cfg.stroke_tolerance)
    capacity = CapacityMap(nominal.converter)
    nominal_cal = Calibration(stage.nominal_gain, stage.nominal_stroke)
    cal = calibration or nominal_cal
    stage.calibrate(cal.torque_per_pa, cal.kiss_pa)
    adaptation = None
    if cfg.adaptation:
        adaptation = ClutchAdaptation(nominal_cal, capacity, nominal.pump_side_inertia)
        adaptation.reset(cal)
    act = nominal.actuator
    preview = act.delay + COMMAND_TRANSPORT if cfg.feedforward_preview is None else cfg.feedforward_preview
    ff_gain = core.regulator.known_input_gain() if isinstance(core, (DDobcCore, IDobcCore)) else 1.0
    reference_lead = None
    if cfg.reference_lead:
        prior = nominal_ramp_lag(name, nominal, cfg) if name in CONTROLLERS else 0.0
        reference_lead = ReferenceLead(prior, learning_time=cfg.reference_lag_learning, lag=cal.reference_lag)
    return SlipController(
        name=name,
        core=core,
        model=model,
        stage=stage,
        capacity_map=capacity,
        actuator=ActuatorModel(act),
        adaptation=adaptation,
        feedforward=cfg.feedforward,
        lead_time=cfg.torque_signal_latency if cfg.feedforward_lead and name in CONTROLLERS else 0.0,
        lead_in_known_input=name in LEAD_IN_KNOWN_INPUT,
        preview_time=preview if cfg.feedforward_lead and name in CONTROLLERS else 0.0,
        ff_gain=ff_gain,
        lead=ActuatorLead(act.time_constant, cfg.actuator_lead) if cfg.actuator_lead < 1.0 else None,
        bumpless_calibration=cfg.bumpless_calibration,
        reference_lead=reference_lead,
        notch=(
            FiringNotch(cfg.firings_per_rev, cfg.firing_notch_q, cfg.firing_notch_full_hz, cfg.firing_notch_max_hz)
            if cfg.firing_notch_max_hz > 0
            else None
        ),
    )


RAMP_LAG_PUMP_RPM = 1450.0
"""RPM: the operating point of :func:`nominal_ramp_lag` (the margins' design point, 40 RPM of slip)."""


@functools.lru_cache(maxsize=64)
def nominal_ramp_lag(name: ControllerName, nominal: NominalModel, config: ControllerConfig) -> float:
    """The lag (s) by which controller ``name`` trails a slip-target ramp on the TCU's nominal model: the
    reference lead's prior (:class:`tcu.controllers.reference.ReferenceLead`).

    The controller object itself (adaptation off, no reference lead), settled at the design point, is
    closed around the design model (2.31) discretised by zero-order hold, the nominal actuator (dead time
    and lag) and one tick of transport; a ramp of the target at 1 rad/s^2 is run for 1 s and the lag read
    at its end, ``(s - r) / |r'|``.  It is run as the difference of two copies of the controller, one
    with the ramp and one without, so the model's deviation from the operating point is all that is
    simulated (the controller is linear away from its limits).  Floored at 0: the PI's map-based
    feed-forward leads the ramp on the design model, whose converter has too little slope against slip.
    """
    import copy

    from tcc_shared.physics.linear_model import discretize

    tick = COMMAND_TRANSPORT  # the control tick
    cfg = dataclasses.replace(config, adaptation=False, reference_lead=False)
    ctrl = make_slip_controller(name, nominal, cfg)
    rpm = RAD_S_PER_RPM
    wp, wt, te, target = RAMP_LAG_PUMP_RPM * rpm, (RAMP_LAG_PUMP_RPM - 40.0) * rpm, 80.0, 40.0 * rpm
    ctrl.reset(wp, wt, ctrl.stage.torque_to_pressure(60.0), te)
    for _ in range(1000):  # estimators to their steady gains
        ctrl.step(wp, wt, target, te, tick)
    ramped = copy.deepcopy(ctrl)
    model = physical_form(nominal)
    Ad, Bd = discretize(model.A, model.B, tick)
    b = Bd[:, 0]
    act = nominal.actuator
    a = math.exp(-tick / act.time_constant)
    queue = [0.0] * (round(act.delay / tick) + 1)  # dead time and the transport tick
    gain = ctrl.stage.torque_per_pa
    x = np.zeros(3)
    applied = 0.0
    lag = 0.0
    for k in range(1000):
        y = model.C @ x
        r = target - k * tick
        p1 = ramped.step(wp + y[0], wt + y[1], r, te, tick).pressure
        p0 = ctrl.step(wp, wt, target, te, tick).pressure
        queue.append(gain * (p1 - p0))
        applied = a * applied + (1.0 - a) * queue.pop(0)
        x = Ad @ x + b * applied
        lag = float((y[0] - y[1]) - (r - target))
    return max(lag, 0.0) if math.isfinite(lag) else 0.0

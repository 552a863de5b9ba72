"""Residual-based plausibility: speeds the TCU's nominal model cannot explain.

E2E and the rule checks of :mod:`tcu.rx_checks` see corrupted, lost, frozen and physically impossible
values; a forger who keeps counter and CRC right and moves a speed smoothly passes all of them.  This
module runs a Luenberger observer of the nominal linear model
(:func:`tcc_shared.physics.linear_model.physical_form`: pump, turbine and stator speed; the engine torque
a known input; the clutch torque the TCU commands, through the nominal actuator lag) on the measured speeds.

The residual is the **innovation** ``y - C x_hat`` of each speed, low-passed at 3 Hz (below the firing
ripple), judged against a bound per speed -- not the rate of a disturbance estimate.  Why: for this
observer the innovation *is* the unexplained torque on a shaft, seen through the observer's bandwidth
(steady state ``~ d / (J lambda)``), and it is what stays small when the speeds follow the torques that act on
the shafts; a disturbance-estimate rate differentiates the same information and amplifies the firing
ripple.  What discriminates a forgery from a physical disturbance is *which* consequence the model cannot
explain.  The forged ramp itself is no discriminator: on the turbine shaft's reflected vehicle inertia it is
a gentle braking's load, and its turbine innovation overlaps the fault-free range.  What a physical
disturbance never does is what the forgery makes the clutch do: the TCU raises the pressure against a
slip that is not there, the clutch locks, and from then on the measured speeds stop responding to the
commanded clutch torque, which the pump innovation shows.  The monitor therefore detects the forgery's
consequence, not its onset: it stops a lock-up held for seconds, it does not prevent the first one
(SecOC does, by rejecting the frames).  Calibration, detection time and cost: BENCHMARKS.md,
"Reliability and security".

Frozen values (:class:`FreezeMonitor`): a speed whose value has not changed to the bit is frozen only when
the same nominal model says that shaft has moved.  A flat value alone proves nothing -- an ideal, noise-free
sender on a steady shaft repeats its value for seconds -- and a sender that stopped altogether repeats its
alive counter, which the receiver rejects (REPEATED) and times out.  The monitor runs the model on the
*changes* of its inputs since the value last changed (the TCU's own clutch command through the nominal
actuator lag, the reported engine torque), from zero: what those changes alone must have done to the
shaft.  That needs neither the shaft's unknown trajectory nor SLIP: a frozen slip makes the controller
move the pressure against an error that does not go away, and then the model says the shafts moved.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from tcc_shared.errors import ConfigError
from tcc_shared.physics.linear_model import discretize, physical_form
from tcc_shared.physics.params import NominalModel
from tcc_shared.units import RAD_S_PER_RPM
from tcu.controllers.design import observer_gain
from tcu.controllers.output_stage import line_torque

CALIBRATION_LAG = 3.0
"""s, the lag with which the residual observer follows the TCU's learned clutch calibration."""

GAP_TICKS = 1.5
"""Samples further apart than this many ticks are a gap the observer does not bridge."""


@dataclass(frozen=True)
class ResidualConfig:
    """Observer poles, residual filter and alarm bounds.

    The bounds are a calibration: 1.5 x the largest residual over the fault-free set (every disturbance
    of the physical-disturbance study on the nominal, 30 %-mismatched, clutch -30 % / +30 % and K-factor
    plants, all four controllers on the nominal plant, seeds 0-1, and the thesis, cruise and tipout
    scenarios; ``python tests/test_residual.py``, BENCHMARKS.md "Residual calibration"), rounded up.  The
    residual is linear in the unmodelled torque, so 1.5 x admits a plant or disturbance 50 % beyond the
    worst the study contains before a false alarm -- which latches FAIL_SAFE for the drive cycle.  A
    larger margin delays the forge-ramp detection by ~15 ms per 5 RPM of pump bound.

    Attributes
    ----------
    observer_poles : continuous-time observer poles, rad/s.  Slow enough that a smooth forged ramp is not
        followed at once (the innovation is the ramp rate over the pole), fast enough that the model error
        of an unmodelled load or a 30 % parameter mismatch is absorbed within a few hundred ms.
    filter_pole : the innovation's low-pass, rad/s (below the 40-50 Hz firing ripple).
    pump_bound_rpm, turbine_bound_rpm : alarm when the low-passed innovation of that speed exceeds this, RPM
        (60 = 1.5 x 38.7 rounded up; 20 = 1.5 x 13.3 rounded up).
    settle : the residual is judged only after the observer has run this long (s) since its last reset.
    clutch_uncertainty : the fraction of the clutch torque the clutch line may be wrong by before the
        adaptation has learned it, -.  Each bound grows by the residual this fraction of the modelled
        clutch torque leaves (:func:`clutch_torque_residual`), with that torque taken no larger than a
        clutch this weak can carry against the reported engine torque, ``|T_e| / (1 - clutch_uncertainty)``.
        Why: the bounds above were calibrated at the study's ~100 N·m; a clutch error is a torque
        *fraction*, so at full load a healthy but weak clutch would cross them.  The cap keeps the
        forgery's signature -- a commanded clutch torque wound up far above the engine torque it could
        be holding -- outside the slack.  0.45 covers the drift ranges of issue #13 combined: friction
        -30 % with hydraulic gain -20 % leaves 0.7 x 0.8 = 0.56 of the nominal torque.
    confirm : s a residual must stay beyond its bound before a sample is judged implausible.  A driveline
        transient the rigid model lacks (the shuffle after a harsh tip-in at low engine speed) crosses a
        bound for a few ms; what a forgery makes the clutch do keeps it beyond for seconds.
    """

    observer_poles: tuple[float, float, float] = (-20.0, -25.0, -60.0)
    filter_pole: float = 2 * math.pi * 3.0
    pump_bound_rpm: float = 60.0
    turbine_bound_rpm: float = 20.0
    settle: float = 0.3
    clutch_uncertainty: float = 0.45
    confirm: float = 0.04

    def __post_init__(self) -> None:
        if len(self.observer_poles) != 3 or not all(math.isfinite(p) and p < 0 for p in self.observer_poles):
            raise ConfigError(f"residual: observer_poles must be three negative numbers, got {self.observer_poles}")
        if not (math.isfinite(self.confirm) and self.confirm >= 0.0):
            raise ConfigError(f"residual: confirm must be a finite number of seconds >= 0, got {self.confirm!r}")
        for name in ("filter_pole", "pump_bound_rpm", "turbine_bound_rpm", "settle"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"residual: {name} must be a finite positive number, got {v!r}")
        unc = self.clutch_uncertainty
        if not (math.isfinite(unc) and 0.0 <= unc < 1.0):
            raise ConfigError(f"residual: clutch_uncertainty must be at least 0 and below 1, got {unc!r}")


def discrete_plant(
    nominal: NominalModel, tick: float
) -> tuple[tuple[tuple[float, ...], ...], tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """The nominal model (:func:`tcc_shared.physics.linear_model.physical_form`) at one sample per ``tick``
    (ZOH), as plain floats: ``(A_d, b_clutch, g_engine, e)`` -- the clutch-torque column, the engine-torque
    column and the constant term."""
    model = physical_form(nominal)
    Ad, Bd = discretize(model.A, np.hstack([model.B, model.G_w[:, :1], model.e[:, None]]), tick, "zoh")
    return (
        tuple(tuple(float(v) for v in row) for row in Ad),
        tuple(float(v) for v in Bd[:, 0]),
        tuple(float(v) for v in Bd[:, 1]),
        tuple(float(v) for v in Bd[:, 2]),
    )


class ResidualMonitor:
    """Observer + residual filter; :meth:`plausible` once per accepted speed sample.  Pure, no clock.

    Plain floats per sample (the matrices are unpacked once): 3 states, 2 outputs, ~40 multiplications."""

    def __init__(self, config: ResidualConfig, nominal: NominalModel, tick: float) -> None:
        self.config = config
        model = physical_form(nominal)
        L = observer_gain(model.A, model.C, list(config.observer_poles)) * tick
        # discrete gain of the continuous design (Euler on the correction term: tick << 1/|pole|)
        self._ad, self._b, self._g, self._e = discrete_plant(nominal, tick)
        self._l = tuple(tuple(float(v) for v in row) for row in L)
        self.tick = tick
        clutch = nominal.clutch
        self.torque_per_pa = clutch.torque_per_newton * clutch.piston_area
        self.kiss = self.nominal_kiss = clutch.spring_force / clutch.piston_area
        self.lag = nominal.actuator.time_constant + nominal.actuator.delay
        self._lag_a = min(1.0, tick / self.lag)
        self._filter_a = min(1.0, config.filter_pole * tick)
        self._cal_a = min(1.0, tick / CALIBRATION_LAG)
        self._bounds = (config.pump_bound_rpm * RAD_S_PER_RPM, config.turbine_bound_rpm * RAD_S_PER_RPM)
        per_nm = clutch_torque_residual(self._ad, self._b, self._l)
        unc = config.clutch_uncertainty
        self._slack = (unc * abs(per_nm[0]) * RAD_S_PER_RPM, unc * abs(per_nm[1]) * RAD_S_PER_RPM)
        """Growth of the (pump, turbine) bound per N·m of modelled clutch torque, rad/s per N·m."""
        self._carry = 1.0 / (1.0 - unc)
        self._confirm = config.confirm - 1e-9
        """The largest clutch torque a clutch ``unc`` weak can carry, per N·m of engine torque."""
        self.peak_rpm = [0.0, 0.0]
        """Largest judged |residual| of pump and turbine speed since construction, RPM (calibration; not
        cleared by :meth:`reset`)."""
        self.reset()

    def reset(self) -> None:
        self.x: tuple[float, float, float] | None = None
        self.r = [0.0, 0.0]
        """Low-passed innovation of pump and turbine speed, rad/s."""
        self.since = 0.0
        self.applied = 0.0
        self.judged = False
        """Whether the last sample was judged (the observer had settled)."""
        self.last_time = math.nan
        self.beyond_since = math.nan
        """When the residual last went beyond its bound and has stayed there, s (NaN: within)."""

    def follow_calibration(self, torque_per_pa: float, kiss_pa: float) -> None:
        """Move the clutch line the observer uses (N·m/Pa, Pa) towards the TCU's learned calibration, one
        tick of a first-order lag of ``CALIBRATION_LAG``.

        The observer's clutch torque is then the clutch as the TCU has learned it, not the nominal one (a
        30 %-mismatched clutch and kiss point otherwise take up the bound on a grade), while the lag keeps
        what the adaptation learns during a forgery (its consequence lasts well under a second) out of it."""
        a = self._cal_a
        self.torque_per_pa += (torque_per_pa - self.torque_per_pa) * a
        self.kiss += (kiss_pa - self.kiss) * a

    def quiet(self, fraction: float = 0.5) -> bool:
        """Whether both low-passed residuals are within ``fraction`` of their bounds: the clutch adaptation
        learns only then, so what a forgery makes the speeds do is not learned into the calibration."""
        return abs(self.r[0]) <= fraction * self._bounds[0] and abs(self.r[1]) <= fraction * self._bounds[1]

    def residual_rpm(self) -> tuple[float, float]:
        """The low-passed innovation of pump and turbine speed now, RPM (signed)."""
        return self.r[0] / RAD_S_PER_RPM, self.r[1] / RAD_S_PER_RPM

    def plausible(self, wp: float, wt: float, pressure: float, engine_torque: float, now: float) -> bool:
        """Advance the observer by one sample of ``wp, wt`` (rad/s) under the commanded ``pressure`` (Pa)
        and ``engine_torque`` (N·m; NaN: unknown, the observer then restarts on the measurement); False
        when the residual is beyond its bound."""
        if not (math.isfinite(wp) and math.isfinite(wt) and math.isfinite(pressure)):
            self.judged = False
            return True
        target = line_torque(pressure, self.torque_per_pa, self.kiss, self.nominal_kiss)
        # the observer is discretised for one sample per tick: across a gap (a stalled or overrunning TCU
        # that skipped samples) its prediction is void, so it restarts on the measurement and settles again
        gap = now - self.last_time > GAP_TICKS * self.tick
        self.last_time = now
        if self.x is None or gap or not math.isfinite(engine_torque):
            # start (or no torque signal): initialise on the measurement, stator between pump and turbine
            self.x = (wp, wt, 0.5 * (wp + wt))
            self.r[0] = self.r[1] = 0.0
            self.since = now
            self.applied = target
            self.judged = False
            return True
        # clutch torque the actuator applies: the command through the nominal lag (first order)
        self.applied += (target - self.applied) * self._lag_a
        u = self.applied
        x0, x1, x2 = self.x
        i0 = wp - x0
        i1 = wt - x1
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._ad
        b, g, e = self._b, self._g, self._e
        (l00, l01), (l10, l11), (l20, l21) = self._l
        self.x = (
            a00 * x0 + a01 * x1 + a02 * x2 + b[0] * u + g[0] * engine_torque + e[0] + l00 * i0 + l01 * i1,
            a10 * x0 + a11 * x1 + a12 * x2 + b[1] * u + g[1] * engine_torque + e[1] + l10 * i0 + l11 * i1,
            a20 * x0 + a21 * x1 + a22 * x2 + b[2] * u + g[2] * engine_torque + e[2] + l20 * i0 + l21 * i1,
        )
        a = self._filter_a
        r = self.r
        r[0] += a * (i0 - r[0])
        r[1] += a * (i1 - r[1])
        if now - self.since < self.config.settle - 1e-9:
            self.judged = False
            return True
        self.judged = True
        rp, rt = abs(r[0]), abs(r[1])
        peak = self.peak_rpm
        if rp > peak[0] * RAD_S_PER_RPM:
            peak[0] = rp / RAD_S_PER_RPM
        if rt > peak[1] * RAD_S_PER_RPM:
            peak[1] = rt / RAD_S_PER_RPM
        carried = min(abs(u), abs(engine_torque) * self._carry)  # N·m the clutch error is a fraction of
        if rp <= self._bounds[0] + self._slack[0] * carried and rt <= self._bounds[1] + self._slack[1] * carried:
            self.beyond_since = math.nan
            return True
        if not self.beyond_since <= now:  # NaN: it has just gone beyond
            self.beyond_since = now
        return now - self.beyond_since < self._confirm  # not yet confirmed: still plausible


def clutch_torque_residual(
    ad: tuple[tuple[float, ...], ...], b_clutch: tuple[float, ...], gain: tuple[tuple[float, ...], ...]
) -> tuple[float, float]:
    """Steady innovation of (pump, turbine) speed per N·m of clutch torque the model does not have, RPM.

    The estimation error ``e = x - x_hat`` of the observer ``x_hat+ = A_d x_hat + b u + L (y - C x_hat)``
    under an unmodelled clutch torque ``dT`` obeys ``e+ = (A_d - L C) e + b dT``, so at rest
    ``C e = C (I - A_d + L C)^-1 b dT``: the level the residual settles to (its low-pass has unit DC gain).
    """
    c = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    e = np.linalg.solve(np.eye(3) - np.array(ad) + np.array(gain) @ c, np.array(b_clutch))
    return float(e[0]) / RAD_S_PER_RPM, float(e[1]) / RAD_S_PER_RPM


STEP = 0.25 * RAD_S_PER_RPM
"""One step of the speed signals (0.25 RPM, the DBC's factor), rad/s."""

FREEZE_MAX_STEPS = 50
"""A sample this many ticks or more after the previous one restarts the prediction (the model is not run
across a gap of 50 ms: the speed frames have timed out long before)."""


class FreezeMonitor:
    """Frozen speed values inside fresh frames (see the module doc).  :meth:`update` once per accepted
    speed frame; pure, no clock, plain floats (two 3-state predictions, ~40 multiplications per sample).

    A speed is frozen when its value (RPM, as sent) has been the same for ``min_hold`` s while above
    ``min_rpm``, and the model, driven by the changes of clutch torque and engine torque since the value
    last changed, predicts that shaft ``moved_rpm`` or more away from it.  ``min_hold`` covers a capture
    unit that holds its last tooth period between edges; ``moved_rpm`` is several 0.25-RPM steps.  The
    bound grows from the moment the prediction first left the value by one step (0.25 RPM) as an unexplained
    clutch-torque ramp of ``torque_ramp`` N·m/s would move the shaft (``moved + torque_ramp t^2 / (2 J)``):
    a lining whose friction fades, or a kiss point that drifts, while the controller follows it, leaves the
    real torque and the speeds where they were while the commanded pressure -- and so the prediction --
    moves.  ``moved_rpm`` and ``torque_ramp`` are 1.5 x the largest prediction on an unchanged value over
    the fault-free set with ideal sensors (BENCHMARKS.md, "Residual calibration").

    The clutch torque is a *lower bound* of what the real clutch does, so that an ideal sender's value,
    which stays put only while its shaft moves less than one step, is not judged frozen: the command
    through the nominal dead time and lag, the kiss point taken ``kiss_tolerance`` above the nominal and
    the torque per Pa ``gain_tolerance`` below it (the part-to-part spread the output stage allows for;
    a change of ``max(p - kiss, 0)`` is never larger with a higher kiss point), times the friction's
    ``tanh(slip / alpha)`` at the measured slip (a clutch that sticks near zero slip moves nothing)."""

    def __init__(
        self,
        nominal: NominalModel,
        tick: float,
        min_hold: float,
        min_rpm: float,
        moved_rpm: float,
        kiss_tolerance: float = 0.25,
        gain_tolerance: float = 0.3,
        torque_ramp: float = 18.0,
    ) -> None:
        self._ad, self._b, self._g, _e = discrete_plant(nominal, tick)
        self.tick = tick
        clutch = nominal.clutch
        self.gain = (1.0 - gain_tolerance) * clutch.torque_per_newton * clutch.piston_area
        self.kiss = (1.0 + kiss_tolerance) * clutch.spring_force / clutch.piston_area
        self.alpha = clutch.alpha
        self._delay = max(0, round(nominal.actuator.delay / tick))
        self._lag_a = min(1.0, tick / nominal.actuator.time_constant)
        self.min_hold = min_hold
        self.min_rpm = min_rpm
        self.moved = moved_rpm * RAD_S_PER_RPM
        # the budget's growth per shaft, rad/s^3: half an unexplained torque ramp over that shaft's inertia
        self._growth = (0.5 * torque_ramp / nominal.pump_side_inertia, 0.5 * torque_ramp / nominal.turbine_side_inertia)
        self.reset()

    def reset(self) -> None:
        self._commands: deque[float] = deque(maxlen=self._delay + 1)
        self.pressure = math.nan
        """Apply pressure the actuator reaches (Pa): the command through the nominal dead time and lag."""
        self.last_time = math.nan
        self.value = [math.nan, math.nan]
        """Pump and turbine speed as last received, RPM (as sent)."""
        self.since = [math.nan, math.nan]
        """When each value last changed (or the prediction last restarted), s."""
        self.dx = [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0)]
        """Per speed: the model's predicted change of (pump, turbine, stator) speed since its value last
        changed, rad/s."""
        self._ref = [(0.0, math.nan), (0.0, math.nan)]
        """Per speed: (clutch torque, engine torque) when its value last changed."""
        self.moving_since = [math.nan, math.nan]
        """Per speed: when the prediction first left the held value by one step (0.25 RPM), s."""

    def predicted_move_rpm(self) -> tuple[float, float]:
        """How far the model says pump and turbine moved since their values last changed, RPM (signed)."""
        return self.dx[0][0] / RAD_S_PER_RPM, self.dx[1][1] / RAD_S_PER_RPM

    def update(
        self, pump_rpm: float, turbine_rpm: float, pressure: float, engine_torque: float, now: float
    ) -> tuple[bool, bool]:
        """One accepted speed sample (RPM, as sent) under the commanded ``pressure`` (Pa) and the reported
        ``engine_torque`` (N·m; NaN: unknown, the prediction restarts); whether pump and turbine are frozen."""
        steps = round((now - self.last_time) / self.tick) if math.isfinite(self.last_time) else 0
        self.last_time = now
        if not (0 < steps < FREEZE_MAX_STEPS and math.isfinite(pressure) and math.isfinite(self.pressure)):
            # start, a gap, or no command known: the actuator assumed settled at the command, no prediction
            self._commands.clear()
            self._commands.extend([pressure if math.isfinite(pressure) else 0.0] * (self._delay + 1))
            self.pressure = self._commands[0]
            steps = 0
        slip = (pump_rpm - turbine_rpm) * RAD_S_PER_RPM
        # in coast the turbine drives the pump and the model's forward flow does not hold: no prediction
        # nor without the engine torque, one of its two inputs
        predict = steps > 0 and slip >= 0.0 and math.isfinite(engine_torque)
        friction = math.tanh(slip / self.alpha) if math.isfinite(slip) else 0.0
        gain, kiss = self.gain, self.kiss
        torques = []
        if steps:
            commands, lag_a = self._commands, self._lag_a
            p = self.pressure
            for _ in range(steps):
                commands.append(pressure)
                p += (commands[0] - p) * lag_a
                above = p - kiss
                torques.append(gain * (0.0 if above < 0.0 else above) * friction)  # max(above, 0.0)
            self.pressure = p
            torque = torques[-1]
        else:
            above = self.pressure - kiss
            torque = gain * (0.0 if above < 0.0 else above) * friction
        value, since, moving_since = self.value, self.since, self.moving_since
        frozen_p = frozen_t = False
        for i, v in ((0, pump_rpm), (1, turbine_rpm)):
            if not predict or v != value[i]:
                value[i], since[i] = v, now
                self.dx[i] = (0.0, 0.0, 0.0)
                self._ref[i] = (torque, engine_torque)
                moving_since[i] = math.nan
                continue
            (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._ad
            b, g = self._b, self._g
            u0, te0 = self._ref[i]
            dte = engine_torque - te0
            x0, x1, x2 = self.dx[i]
            for u in torques:
                du = u - u0
                x0, x1, x2 = (
                    a00 * x0 + a01 * x1 + a02 * x2 + b[0] * du + g[0] * dte,
                    a10 * x0 + a11 * x1 + a12 * x2 + b[1] * du + g[1] * dte,
                    a20 * x0 + a21 * x1 + a22 * x2 + b[2] * du + g[2] * dte,
                )
            self.dx[i] = (x0, x1, x2)
            move = abs((x0, x1)[i])
            if move >= STEP and not moving_since[i] <= now:
                moving_since[i] = now
            t = now - moving_since[i]
            frozen = (
                v > self.min_rpm
                and now - since[i] >= self.min_hold - 1e-9
                and move >= self.moved + self._growth[i] * t * t
            )
            if i == 0:
                frozen_p = frozen
            else:
                frozen_t = frozen
        return frozen_p, frozen_t

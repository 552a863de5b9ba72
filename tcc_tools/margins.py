"""Loop margins of each slip controller on the TCU's nominal model, with the actuator it leaves out.

The thesis designs assume the clutch torque acts at once; what a design can achieve is set by the apply
circuit's lag and dead time.  This module measures each design's loop the way it runs: the controller
object itself, stepped at 1 ms, is identified by impulse responses (it is linear away from its limits,
with its estimators at their steady gains), and closed around the nominal physical model (2.31) with
the driveline's compliance (:func:`compliant_model`), discretised by zero-order hold, the nominal
actuator (dead time + first-order lag, :class:`~tcc_shared.physics.params.ActuatorParams`) and one tick of transport
on the bus.  Broken at the pressure command,

    L(z) = -C_y(z) P(z) A(z)

where ``C_y`` is the whole controller's response (its actuator model and output stage included) from
the measured speeds to the commanded clutch torque, ``P`` the model and ``A`` the actuator (the nominal
one here).  Crossover frequency, phase and gain margins follow; ``tcc-study margins`` prints them.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tcc_shared.physics.linear_model import discretize, physical_form
from tcc_shared.physics.params import NominalModel
from tcu.controllers.slip import CONTROLLERS, ControllerConfig, make_slip_controller

TICK = 1e-3


@dataclass(frozen=True)
class Margins:
    controller: str
    crossover_rad_s: float
    """Lowest frequency where |L| falls through 1, rad/s (the loop bandwidth)."""
    phase_margin_deg: float
    gain_margin_db: float
    """At the lowest frequency where the phase of L crosses -180 deg (inf: never)."""


DESIGN_PUMP_RPM = 1450.0
"""The operating point the designs are checked at: pump speed, RPM (40 RPM of slip, 80 N·m)."""


def _impulse_responses(
    name: str, nominal: NominalModel, config: ControllerConfig, n: int, pump_rpm: float = DESIGN_PUMP_RPM
) -> dict[str, np.ndarray]:
    """Responses of the commanded clutch torque (N·m) to a unit impulse on each measured speed (rad/s),
    from a settled state at ``pump_rpm``: the whole controller, its actuator model, firing notch and output
    stage included."""
    ctrl = make_slip_controller(name, nominal, dataclasses.replace(config, adaptation=False))
    rpm = math.pi / 30.0
    wp, wt, te, target = pump_rpm * rpm, (pump_rpm - 40.0) * rpm, 80.0, 40.0 * rpm
    ctrl.reset(wp, wt, ctrl.stage.torque_to_pressure(60.0), te)
    for _ in range(3000):  # estimators to their steady gains, the loop held open at the operating point
        ctrl.step(wp, wt, target, te, TICK)
    gain = ctrl.stage.torque_per_pa
    out: dict[str, np.ndarray] = {}
    eps = 1e-3
    for key in ("wp", "wt"):
        c0, c1 = copy.deepcopy(ctrl), copy.deepcopy(ctrl)
        h = np.empty(n)
        for k in range(n):
            kick = eps if k == 0 else 0.0
            p1 = c1.step(wp + (kick if key == "wp" else 0.0), wt + (kick if key == "wt" else 0.0), target, te, TICK)
            p1v = p1.pressure
            p0v = c0.step(wp, wt, target, te, TICK).pressure
            h[k] = gain * (p1v - p0v) / eps
        out[key] = h
    return out


def compliant_model(nominal: NominalModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nominal linear model (2.31) with the turbine shaft's own inertia and the half-shafts'
    compliance instead of a rigid vehicle: ``x = [w_p, w_t, w_s, twist, w_v]``, input the clutch torque.

    The TCU's design model (:func:`~tcc_shared.physics.linear_model.physical_form`) lumps the vehicle into the turbine,
    which is right below the driveline's torsional mode (~17 Hz nominal) and 160x too stiff above it:
    the loop must keep its margins on this model, with the nominal shaft stiffness and damping."""
    m = physical_form(nominal)
    torque = m.A * m.inertias[:, None]  # N·m per rad/s, the fluid coupling of (2.27)
    dl = nominal.driveline
    jp, js = m.inertias[0], m.inertias[2]
    jt = nominal.converter.i_turbine + dl.i_gearbox
    jv = dl.reflected_vehicle_inertia
    k = dl.shaft_stiffness
    c = 2.0 * dl.shaft_damping_ratio * math.sqrt(k * jt * jv / (jt + jv))
    A = np.zeros((5, 5))
    A[0, :3] = torque[0] / jp
    A[1, :3] = torque[1] / jt
    A[2, :3] = torque[2] / js
    A[1, 3], A[1, 1], A[1, 4] = -k / jt, A[1, 1] - c / jt, c / jt
    A[3, 1], A[3, 4] = 1.0, -1.0
    A[4, 3], A[4, 1], A[4, 4] = k / jv, c / jv, -c / jv
    B = np.array([[-1.0 / jp], [1.0 / jt], [0.0], [0.0], [0.0]])
    C = np.array([[1.0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0]])
    return A, B, C


def _dtft(h: np.ndarray, z: np.ndarray) -> np.ndarray:
    """DTFT of an impulse response that may end in a constant (integral action): the differenced
    response decays, and ``H = DTFT(h - h z^-1) / (1 - z^-1)``."""
    hd = np.diff(h, prepend=0.0)
    k = np.arange(len(hd))
    return np.array([np.sum(hd * zi ** (-k)) for zi in z]) / (1.0 - 1.0 / z)


def loop_frequency_response(
    name: str,
    nominal: NominalModel | None = None,
    config: ControllerConfig | None = None,
    omegas: np.ndarray | None = None,
    samples: int = 3000,
    pump_rpm: float = DESIGN_PUMP_RPM,
) -> tuple[np.ndarray, np.ndarray]:
    """``(omega, L(e^{j omega T}))`` of controller ``name`` on the nominal model (see the module doc), the
    controller settled at ``pump_rpm`` (the model itself is the same at every speed)."""
    nominal = nominal or NominalModel()
    config = config or ControllerConfig()
    w = np.logspace(0, math.log10(0.95 * math.pi / TICK), 400) if omegas is None else omegas
    z = np.exp(1j * w * TICK)
    h = _impulse_responses(name, nominal, config, samples, pump_rpm)
    Ac, Bc, Cc = compliant_model(nominal)
    Ad, Bd = discretize(Ac, Bc, TICK)
    act = nominal.actuator
    a = math.exp(-TICK / act.time_constant)
    nd = round(act.delay / TICK)
    eye = np.eye(Ad.shape[0])
    P = np.array([Cc @ np.linalg.solve(zi * eye - Ad, Bd[:, 0]) for zi in z])  # (nw, 2)
    # the command reaches the plant at the emulator's next step, then dead time and lag
    A_true = (1.0 - a) * z ** (-nd - 1) / (z - a)
    C_p, C_t = _dtft(h["wp"], z), _dtft(h["wt"], z)
    L = -(C_p * P[:, 0] + C_t * P[:, 1]) * A_true
    return w, L


def margins(
    name: str,
    nominal: NominalModel | None = None,
    config: ControllerConfig | None = None,
    pump_rpm: float = DESIGN_PUMP_RPM,
) -> Margins:
    w, L = loop_frequency_response(name, nominal, config, pump_rpm=pump_rpm)
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L))
    # bring the low-frequency phase into (-360, 0]
    phase = phase - 2 * math.pi * math.ceil(phase[0] / (2 * math.pi))
    cross = np.flatnonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))
    if len(cross):
        i = int(cross[0])
        f = (mag[i] - 1.0) / (mag[i] - mag[i + 1])
        wc = float(w[i] + f * (w[i + 1] - w[i]))
        pm = float(math.degrees(phase[i] + f * (phase[i + 1] - phase[i])) + 180.0)
    else:
        wc, pm = math.nan, math.nan
    # the gain margin above crossover (a type-2 loop crosses -180 deg at low frequency as well, where
    # |L| >> 1: that crossing bounds how far the gain may fall, not rise)
    above = w > (wc if math.isfinite(wc) else 0.0)
    pc = np.flatnonzero(above[:-1] & (phase[:-1] > -math.pi) & (phase[1:] <= -math.pi))
    gm = float(-20.0 * math.log10(mag[int(pc[0])])) if len(pc) else math.inf
    return Margins(name, wc, pm, gm)


def margin_table(config: ControllerConfig | None = None, pump_rpm: float = DESIGN_PUMP_RPM) -> list[Margins]:
    return [margins(c, config=config, pump_rpm=pump_rpm) for c in CONTROLLERS]


def sensitivity(
    name: str,
    frequencies_hz: np.ndarray,
    config: ControllerConfig | None = None,
    pump_rpm: float = DESIGN_PUMP_RPM,
) -> np.ndarray:
    """``|S| = 1 / |1 + L|`` at ``frequencies_hz``: how much the loop multiplies a speed disturbance there
    (> 1: the loop adds to it).  The engine's firing line is such a disturbance."""
    omegas = 2.0 * math.pi * np.asarray(frequencies_hz)
    _, L = loop_frequency_response(name, config=config, omegas=omegas, pump_rpm=pump_rpm)
    return np.asarray(1.0 / np.abs(1.0 + L), dtype=float)


PM_TARGET = 45.0
"""deg: the design rule -- the fastest loop with this phase margin (and >= 6 dB gain margin) on the
nominal model with the nominal actuator.  45 deg keeps the closed loop's overshoot near 25 %."""
GM_TARGET = 6.0

OBSERVER_SPREAD = (1.0, 1.1, 1.2, 1.3, 10.0)
"""D-DOBC's five observer poles as multiples of its slowest: four together (distinct for the placement)
and one a decade faster.  With all five together the observer filters both measured speeds inside the
loop's band and the rule stops at 15.0 rad/s of crossover; one fast pole lets the observer follow the
measurements in one direction nearly as they come, and the same rule reaches 24.2 rad/s with 52 deg of
phase margin (the crossover saturates above: 25.7 rad/s at 20x, 26.2 at 80x).  10x keeps that pole
(~140 rad/s, 22 Hz) below the firing line at the design point (4 cylinders at 1450 RPM: 48 Hz), so the
firing ripple stays out of the estimate."""


def _observer(v: float) -> dict[str, object]:
    return {"observer_poles": tuple(-v * k for k in OBSERVER_SPREAD)}


KNOBS: dict[str, tuple[Callable[[float], dict[str, object]], float, float]] = {
    "pi": (lambda v: {"pi_bandwidth": v}, 2.0, 60.0),
    "idobc": (lambda v: {"slip_pole": v}, 5.0, 40.0),
    "ddobc": (_observer, 5.0, 80.0),
    "dopc": (lambda v: {"dopc_q_over_r": v}, 100.0, 1e6),
}
"""The one bandwidth each design is tuned by, rad/s: the PI's, I-DOBC's slip pole (its estimator is the
SVF/RLS pair at 50 rad/s), D-DOBC's slowest observer pole (its observer sets its loop), DA-DOPC's Q/R.
No Q/R gives DA-DOPC 45 deg (its one-step law and LMS integrator leave 27-37 deg), so its rule is the
gain margin alone: the fastest Q/R with 6 dB."""

PM_RULE = {"dopc": 0.0}
"""Per-design phase-margin requirement where :data:`PM_TARGET` is out of reach, deg."""


def design_bandwidth(name: str, config: ControllerConfig | None = None, iterations: int = 10) -> tuple[float, Margins]:
    """Bisect the controller's bandwidth knob for the fastest loop meeting :data:`PM_TARGET` and
    :data:`GM_TARGET` on the nominal model; returns the knob's value and the margins there."""
    config = config or ControllerConfig()
    knob, lo, hi = KNOBS[name]

    def ok(v: float) -> tuple[bool, Margins]:
        m = margins(name, config=dataclasses.replace(config, **knob(v)))  # type: ignore[arg-type]
        return m.phase_margin_deg >= PM_RULE.get(name, PM_TARGET) and m.gain_margin_db >= GM_TARGET, m

    good, m_lo = ok(lo)
    if not good:
        return lo, m_lo
    best = (lo, m_lo)
    for _ in range(iterations):
        mid = math.sqrt(lo * hi)
        good, m = ok(mid)
        if good:
            lo, best = mid, (mid, m)
        else:
            hi = mid
    return best

"""Engine-torque feed-forward (sign, units, graceful loss of the signal), integral action against a ramping
load, and the margin rule every physical-form design is tuned by."""

import dataclasses
import math

import numpy as np
import pytest

from tcc_shared.errors import ConfigError
from tcc_shared.physics.linear_model import physical_form
from tcc_tools.margins import KNOBS, design_bandwidth, margins
from tcu.controllers.core import equilibrium_state
from tcu.controllers.slip import CONTROLLERS, ControllerConfig, make_slip_controller

RPM = math.pi / 30


def _settled(name, cfg=None, torque=80.0):
    ctrl = make_slip_controller(name, config=cfg or ControllerConfig(adaptation=False))
    wp, wt = 1450 * RPM, 1410 * RPM
    ctrl.reset(wp, wt, ctrl.stage.torque_to_pressure(60.0), torque)
    for _ in range(2000):
        ctrl.step(wp, wt, 40 * RPM, torque, 1e-3)
    return ctrl, wp, wt


@pytest.mark.parametrize("name", CONTROLLERS)
def test_more_engine_torque_asks_for_more_clutch_torque_at_once(name):
    """+30 N·m of ENGINE_TORQUE with unchanged speeds: within 20 ms the command rises by about the torque
    the clutch must carry for it (N·m -> Pa through the clutch gain), before any speed has moved."""
    ctrl, wp, wt = _settled(name)
    p0 = ctrl.stage.pressure
    for _ in range(20):
        rec = ctrl.step(wp, wt, 40 * RPM, 110.0, 1e-3)
    rise_nm = (rec.pressure - p0) * ctrl.stage.torque_per_pa
    assert 15.0 < rise_nm < 45.0, rise_nm
    off, wp, wt = _settled(name, ControllerConfig(adaptation=False, feedforward=False))
    p0 = off.stage.pressure
    for _ in range(20):
        rec = off.step(wp, wt, 40 * RPM, 110.0, 1e-3)
    assert abs(rec.pressure - p0) * off.stage.torque_per_pa < 1.0  # without it, nothing until the speeds move


@pytest.mark.parametrize("name", CONTROLLERS)
def test_an_invalid_torque_signal_holds_the_last_value(name):
    ctrl, wp, wt = _settled(name)
    p0 = ctrl.stage.pressure
    for _ in range(50):
        rec = ctrl.step(wp, wt, 40 * RPM, math.nan, 1e-3)
    assert not rec.faults and abs(rec.pressure - p0) < 1e3  # no bump, no fault: estimation alone from here


def _ramp_error(name, integral_pole, seconds=8.0):
    """Linear model with the nominal actuator; from 2 s the road load ramps by 10 N·m/s (a slowly rising
    grade: the speeds fall, and with them the converter's operating point).  Mean error of the last s."""
    m = physical_form()
    ctrl = make_slip_controller(name, config=ControllerConfig(adaptation=False, integral_pole=integral_pole))
    x = equilibrium_state(m, np.array([1450 * RPM, 1410 * RPM]), np.zeros(1))
    te = 80.0
    ctrl.reset(x[0], x[1], ctrl.stage.torque_to_pressure(60.0), te)
    p_act = ctrl.stage.pressure
    a = math.exp(-1e-3 / 0.02)
    errors = []
    for k in range(round(seconds / 1e-3)):
        load = te + 10.0 * max(0.0, k * 1e-3 - 2.0)
        rec = ctrl.step(x[0], x[1], 40 * RPM, te, 1e-3)
        p_act = a * p_act + (1 - a) * rec.pressure
        x = x + 1e-3 * (m.A @ x + m.B[:, 0] * ctrl.stage.capacity(p_act) + m.e + m.G_w @ np.array([te, load]))
        errors.append((x[0] - x[1]) / RPM - 40.0)
    return float(np.mean(errors[-1000:]))


@pytest.mark.parametrize("name", ["idobc", "ddobc"])
def test_integral_action_leaves_no_steady_error_behind_a_ramping_load(name):
    assert abs(_ramp_error(name, ControllerConfig().integral_pole)) < 0.3
    assert _ramp_error(name, 0.0) > 2.0  # a constant-disturbance observer alone falls behind the ramp


@pytest.mark.parametrize("name", sorted(KNOBS))
def test_defaults_meet_the_margin_rule_and_are_the_fastest_that_do(name):
    knob, _lo, _hi = KNOBS[name]
    m = margins(name)
    if name == "dopc":
        assert m.gain_margin_db >= 5.9
    else:
        assert m.phase_margin_deg >= 44.5 and m.gain_margin_db >= 5.9
    value, _ = design_bandwidth(name, iterations=7)
    defaults = dataclasses.asdict(ControllerConfig())
    ((key, designed),) = knob(value).items()
    current = defaults[key]
    current = -current[0] if isinstance(current, tuple) else current
    designed = -designed[0] if isinstance(designed, tuple) else designed
    assert current == pytest.approx(designed, rel=0.06)


def test_ddobc_one_fast_observer_pole_buys_loop_bandwidth_within_the_rule():
    """(4.5) D-DOBC's observer with its five poles together filters both measured speeds inside the loop's
    band: the rule stops at ~15 rad/s of crossover there.  With one pole a decade faster (the default,
    :data:`tcc_tools.margins.OBSERVER_SPREAD`) the same rule gives a loop ~1.6x faster with more phase."""
    default = margins("ddobc")
    poles_together = tuple(-12.15 * k for k in (1.0, 1.1, 1.2, 1.3, 1.4))
    together = margins("ddobc", config=ControllerConfig(observer_poles=poles_together))
    assert together.phase_margin_deg >= 44.5 and together.gain_margin_db >= 5.9  # the earlier design met the rule
    assert default.phase_margin_deg >= 44.5 and default.gain_margin_db >= 5.9
    assert default.crossover_rad_s >= 1.5 * together.crossover_rad_s
    assert default.phase_margin_deg > together.phase_margin_deg


def test_feedforward_lead_where_each_structure_uses_the_engine_torque():
    """The lead on ENGINE_TORQUE by its latency: inside the known input of observer and regulator in the DOBCs,
    on the feed-forward torque in the PI and DA-DOPC; ``feedforward_lead=False`` turns it off."""
    latency = ControllerConfig().torque_signal_latency
    for name in CONTROLLERS:
        ctrl = make_slip_controller(name)
        assert ctrl.lead_time == latency
        assert ctrl.lead_in_known_input == (name in ("idobc", "ddobc"))
        assert make_slip_controller(name, config=ControllerConfig(feedforward_lead=False)).lead_time == 0.0


def _tipin_peak(name: str, lead: bool, in_known_input: bool | None = None, preview: float | None = None) -> float:
    from unittest.mock import patch

    import tcc_tools.runner as runner
    import tcu.controllers.slip as slip

    base = runner.ControllerConfig
    kinds = slip.LEAD_IN_KNOWN_INPUT if in_known_input is None else frozenset({name} if in_known_input else ())

    def config(**kw):
        return base(**kw, feedforward_lead=lead, feedforward_preview=preview)

    with patch.object(runner, "ControllerConfig", config), patch.object(slip, "LEAD_IN_KNOWN_INPUT", kinds):
        spec = runner.RunSpec(controller=name, scenario="hold", duration=6.0, disturbances=("tipin",))
        m = runner.run_closed_loop(spec)
    return float(m.metrics["event_peak_dev_lp_rpm"])


def test_feedforward_lead_helps_a_pure_feedforward_and_an_observer_only_inside_its_model():
    """A 30 N·m tip-in on the nominal plant (lockstep, seed 0): the lead lowers the PI's 5 Hz-LP peak; in
    D-DOBC it lowers it led inside the known input, and raises it put on the request (the observer already
    answers the torque not yet reported: the latency counted twice)."""
    assert _tipin_peak("pi", True) < 0.8 * _tipin_peak("pi", False)
    without = _tipin_peak("ddobc", False)
    assert _tipin_peak("ddobc", True) < 0.8 * without
    assert _tipin_peak("ddobc", True, in_known_input=False) > without


def test_the_request_previews_the_apply_circuits_dead_time():
    """The request leads ENGINE_TORQUE's change by the nominal actuator's dead time and a control tick
    beyond the signal's latency (on the request only); on seed 0's nominal tip-in that lowers the DOBCs'
    5 Hz-LP peak by a fifth or more (I-DOBC 6.2 -> 4.7, D-DOBC 4.8 -> 3.7 RPM)."""
    from tcc_shared.physics.params import NominalModel
    from tcu.controllers.slip import COMMAND_TRANSPORT

    act = NominalModel().actuator
    assert make_slip_controller("idobc").preview_time == pytest.approx(act.delay + COMMAND_TRANSPORT)
    assert make_slip_controller("pi", config=ControllerConfig(feedforward_lead=False)).preview_time == 0.0
    assert make_slip_controller("pi", config=ControllerConfig(feedforward_preview=0.01)).preview_time == 0.01
    with pytest.raises(ConfigError, match="feedforward_preview"):
        ControllerConfig(feedforward_preview=-0.001)
    for name in ("idobc", "ddobc"):
        assert _tipin_peak(name, True) < 0.85 * _tipin_peak(name, True, preview=0.0)

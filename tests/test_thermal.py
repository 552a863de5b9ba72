"""Clutch thermal protection (tcu/thermal.py): the model's physics, its hysteresis, and a TCU whose clutch
cannot hold the engine opening it with CLUTCH_OVERLOAD on the bus, read back with cantools."""

import json
import math

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_shared.errors import ConfigError
from tcc_tools.runner import RunSpec, run_closed_loop
from tcu.thermal import ClutchThermalModel, ThermalConfig

DT = 1e-3


@given(torque=st.floats(0.0, 500.0), slip=st.floats(-100.0, 100.0))
@settings(max_examples=50, deadline=None)
def test_a_held_slip_power_settles_at_p_times_r(torque, slip):
    """``C dtheta/dt = P - theta/R``: after ten time constants theta is ``P R`` (the exact step of a held
    power), whatever the sign of the slip; the heat taken is the integral of the power."""
    cfg = ThermalConfig(limit_k=1e9, reset_k=1e8)
    m = ClutchThermalModel(cfg)
    tau = cfg.heat_capacity * cfg.resistance
    n = round(10 * tau / 0.1)
    for _ in range(n):
        m.step(torque, slip, 0.1)
    p = abs(torque * slip)
    assert m.temperature_rise == pytest.approx(p * cfg.resistance, rel=1e-3, abs=1e-6)
    assert m.energy == pytest.approx(p * n * 0.1, rel=1e-9)


def test_the_time_to_the_limit_follows_the_first_order_model():
    """10 kW from cold: theta = P R (1 - exp(-t / RC)) reaches 120 K at -RC ln(1 - 120 / (P R)) = 8.2 s."""
    cfg = ThermalConfig()
    m = ClutchThermalModel(cfg)
    t = 0.0
    while not m.step(100.0, 100.0, DT):
        t += DT
    expected = -cfg.heat_capacity * cfg.resistance * math.log(1.0 - cfg.limit_k / (1e4 * cfg.resistance))
    assert t == pytest.approx(expected, abs=2 * DT)
    assert m.overloads == 1


def test_overload_holds_until_cooled_below_the_reset_threshold():
    m = ClutchThermalModel()
    while not m.step(300.0, 100.0, DT):
        pass
    theta0 = m.temperature_rise
    cooled = 0
    while m.step(0.0, 0.0, DT):
        cooled += 1
        assert m.temperature_rise >= m.config.reset_k
    assert m.temperature_rise < m.config.reset_k
    # cooling from ~120 K to 80 K with tau = RC = 30 s takes 30 ln(theta0 / 80) = 12.2 s
    tau = m.config.heat_capacity * m.config.resistance
    assert cooled * DT == pytest.approx(tau * math.log(theta0 / m.config.reset_k), abs=2 * DT)
    assert m.overloads == 1


def test_non_finite_inputs_leave_the_state_finite():
    m = ClutchThermalModel()
    m.step(100.0, 10.0, DT)
    before = m.temperature_rise
    for bad in (math.nan, math.inf, -math.inf):
        m.step(bad, 10.0, DT)
        m.step(100.0, bad, DT)
        m.step(100.0, 10.0, bad)
    assert math.isfinite(m.temperature_rise) and m.temperature_rise <= before + 1e-9
    assert math.isfinite(m.energy)


def test_bad_calibration_is_refused():
    with pytest.raises(ConfigError):
        ThermalConfig(heat_capacity=0.0)
    with pytest.raises(ConfigError):
        ThermalConfig(limit_k=80.0, reset_k=80.0)


def test_normal_slip_control_stays_far_below_the_limit():
    """The main job (40 RPM held through a 30 N·m tip-in): a few hundred W, a few K."""
    r = run_closed_loop(RunSpec(controller="idobc", scenario="hold", disturbances=("tipin",)), keep_nodes=True)
    th = r.tcu.thermal
    assert r.tcu.counters.clutch_overloads == 0
    assert 0.0 < th.temperature_rise < 0.2 * th.config.limit_k


def test_a_clutch_that_cannot_hold_the_engine_is_opened_not_failed(tmp_path):
    """200 N·m of engine torque held by the pedal on a 30 %-mismatched plant (seed 7: its clutch gives 35 %
    less torque per Pa): the clutch slips hundreds of RPM at full pressure.  The TCU opens it
    (CLUTCH_OVERLOAD in TCU_STATUS, decoded by cantools from the trace), counts it, enters no fail-safe,
    and slip control starts again once the clutch has cooled."""
    scenario = tmp_path / "heavy.json"
    scenario.write_text(
        json.dumps(
            {
                "name": "heavy",
                "duration": 20.0,
                "initial_pump_rpm": 2000,
                "initial_slip_rpm": 250,
                "slip_control": [[0.0, False], [1.0, True]],
                "slip_target": [[0.0, 40]],
                "engine_torque": [[0.0, 200]],
                "faults": [],
                "disturbances": [],
            }
        )
    )
    trace = tmp_path / "heavy.log"
    spec = RunSpec(controller="pi", scenario=str(scenario), mismatch_pct=30.0, seed=7)
    r = run_closed_loop(spec, trace=trace, keep_nodes=True)
    assert r.tcu.counters.clutch_overloads >= 1
    assert r.metrics["failsafe_entries"] == 0
    db = cantools.database.load_file("dbc/tcc.dbc")
    status = db.get_message_by_name("TCU_STATUS")
    flags, states = [], []
    with can.LogReader(str(trace)) as reader:
        for msg in reader:
            if msg.arbitration_id == status.frame_id:
                sig = status.decode(msg.data, decode_choices=False)
                flags.append(sig["FaultClutchOverload"])
                states.append(sig["TccState"])
    first = flags.index(1)
    assert states[first + 1] == 0  # OPEN while overloaded
    cooled = flags.index(0, first)
    assert 10.0 < (cooled - first) * 0.01 < 15.0  # s (TCU_STATUS every 10 ms): 12 s from 120 K to 80 K
    assert 2 in states[cooled:]  # SLIP again after cooling


@given(
    torque=st.lists(st.floats(-300.0, 300.0), min_size=3, max_size=40),
    slip_rpm=st.floats(-200.0, 400.0),
)
@settings(max_examples=40, deadline=None)
def test_the_metric_sets_clutch_energy_is_the_integral_of_the_slip_power(torque, slip_rpm):
    """``clutch_energy_kj`` = sum |T_c (omega_p - omega_t)| dt over the record (each sample's power over the
    step that ends at it), in kJ; NaN where no clutch torque was recorded."""
    import numpy as np

    from tcc_tools.metrics import slip_metrics

    n = len(torque)
    t = np.arange(n) * 2e-3
    data = {
        "t": t,
        "pump_rpm": np.full(n, 1500.0),
        "turbine_rpm": np.full(n, 1500.0 - slip_rpm),
        "target_rpm": np.full(n, 40.0),
        "mode": np.full(n, 2.0),
        "pressure_cmd_kpa": np.full(n, 100.0),
        "clutch_torque_nm": np.array(torque),
    }
    w = slip_rpm * math.pi / 30.0
    expected = sum(abs(tq * w) * 2e-3 for tq in torque[1:]) / 1e3
    assert slip_metrics(data)["clutch_energy_kj"] == pytest.approx(expected, rel=1e-9, abs=1e-15)
    del data["clutch_torque_nm"]
    assert math.isnan(slip_metrics(data)["clutch_energy_kj"])

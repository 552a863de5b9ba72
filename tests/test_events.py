"""Physical disturbances: catalogue, parsing, what each does to the plant inputs and to ENGINE_TORQUE."""

import math

import pytest

from plant_emulator.events import KINDS, Disturbances, events_from_json, make_event, parse_event
from plant_emulator.inputs import NO_INPUTS, PlantInputs
from plant_emulator.plant import Plant, PlantConfig
from tcc_shared.errors import ConfigError


def test_cli_form_parses_and_validates():
    e = parse_event("tipin:delta=40,rise=0.1")
    assert e.kind == "tipin" and e.params["delta"] == 40.0 and e.params["at"] == KINDS["tipin"].params["at"].default
    assert "40" in e.label() and "N m" in e.describe()
    for bad, msg in (
        ("earthquake", "unknown disturbance"),
        ("tipin:delta", "key=value"),
        ("tipin:delta=x", "must be a number"),
        ("tipin:delta=900", "outside"),
        ("tipin:speed=3", "no parameter"),
        ("friction:start=5,end=4", "end after it starts"),
    ):
        with pytest.raises(ConfigError, match=msg):
            parse_event(bad)


def test_scenario_json_form():
    (e,) = events_from_json([{"kind": "accessory", "torque": 12}], "sc")
    assert e.params["torque"] == 12.0
    with pytest.raises(ConfigError, match="kind"):
        events_from_json([{"torque": 12}], "sc")
    with pytest.raises(ConfigError, match="list"):
        events_from_json({"kind": "tipin"}, "sc")


def test_no_events_leave_the_plant_undisturbed():
    d = Disturbances(())
    assert d.inputs(5.0) is NO_INPUTS
    assert d.torque_report(0.0, 80.0) == (80.0, True)


def test_each_kind_acts_on_its_input_with_its_size():
    ev = Disturbances(
        tuple(
            make_event(k, p)
            for k, p in (
                ("tipin", {"at": 1.0, "delta": 30.0, "rise": 0.2}),
                ("accessory", {"at": 1.0, "torque": 15.0, "rise": 0.0}),
                ("misfire", {"start": 1.0, "every": 4}),
                ("grade", {"at": 1.0, "grade": 0.05, "rise": 0.0}),
                ("pothole", {"at": 1.0, "torque": 100.0, "width": 0.05}),
                ("friction", {"start": 1.0, "end": 2.0, "scale": 0.7, "slope": -0.1}),
                ("hydraulic_gain", {"start": 1.0, "end": 2.0, "gain": 0.8}),
                ("kiss_point", {"start": 1.0, "end": 2.0, "offset": 10.0}),
            )
        )
    )
    before = ev.inputs(0.5)
    assert (before.engine_torque_delta, before.pump_load, before.misfire_every) == (0.0, 0.0, 0)
    mid = ev.inputs(1.1)
    assert mid.engine_torque_delta == pytest.approx(15.0)  # half-way up the 0.2 s ramp
    late = ev.inputs(2.5)
    assert late.engine_torque_delta == pytest.approx(30.0)
    assert late.pump_load == pytest.approx(15.0)
    assert late.misfire_every == 4
    assert late.grade_delta == pytest.approx(0.05)
    assert late.output_torque == 0.0  # the pothole is over after 50 ms
    assert late.friction_scale == pytest.approx(0.7) and late.friction_slope == pytest.approx(-0.1)
    assert late.hydraulic_gain == pytest.approx(0.8)
    assert late.kiss_offset == pytest.approx(10e3)  # kPa in, Pa inside
    peak = ev.inputs(1.025)
    assert peak.output_torque == pytest.approx(100.0)  # the half-sine's crest


def test_friction_slope_is_relative_to_100_rpm():
    x = PlantInputs(friction_scale=1.0, friction_slope=-0.2)
    assert x.friction_factor(100.0) == pytest.approx(1.0)
    assert x.friction_factor(50.0) == pytest.approx(1.1)  # falling mu with rising slip
    assert x.friction_factor(-150.0) == pytest.approx(0.9)


def test_ecm_torque_report_lag_bias_delay_missing_frozen():
    lag = Disturbances((), ecm_lag=0.02)
    lag.torque_report(0.0, 0.0)
    v, ok = lag.torque_report(0.02, 100.0)  # one time constant after a step
    assert ok and v == pytest.approx(100.0 * (1 - math.exp(-1.0)))
    bias = Disturbances((make_event("torque_bias", {"start": 0.0, "pct": 30.0}),), ecm_lag=0.0)
    assert bias.torque_report(0.0, 100.0)[0] == pytest.approx(130.0)
    late = Disturbances((make_event("torque_late", {"start": 0.0, "ms": 30.0}),), ecm_lag=0.0)
    values = [late.torque_report(k * 1e-3, 0.0 if k < 100 else 50.0)[0] for k in range(200)]
    assert values[129] == 0.0 and values[131] == 50.0  # the step at 100 ms arrives 30 ms late
    missing = Disturbances((make_event("torque_missing", {"start": 1.0, "end": 2.0}),), ecm_lag=0.0)
    assert missing.torque_report(0.5, 80.0)[1] and not missing.torque_report(1.5, 80.0)[1]
    frozen = Disturbances((make_event("torque_frozen", {"start": 1.0, "end": 2.0}),), ecm_lag=0.0)
    frozen.torque_report(0.9, 80.0)
    assert frozen.torque_report(1.0, 80.0) == (80.0, True)
    assert frozen.torque_report(1.5, 120.0) == (80.0, True)  # still flagged valid
    assert frozen.torque_report(2.0, 120.0)[0] == 120.0


def _pump_acceleration(inputs):
    plant = Plant(PlantConfig(seed=0))
    w0 = plant.state.omega_p
    for _ in range(20):
        plant.step(1e-3, 0.0, inputs=inputs)
    return (plant.state.omega_p - w0) / 0.02


def test_plant_applies_the_unknown_pump_load_as_a_torque():
    """15 N·m on the pump shaft decelerates it by about 15 N·m / J_p (the converter reacts little in 20 ms)."""
    base = _pump_acceleration(NO_INPUTS)
    loaded = _pump_acceleration(PlantInputs(pump_load=15.0))
    j_pump = Plant(PlantConfig(seed=0)).j_pump
    assert base - loaded == pytest.approx(15.0 / j_pump, rel=0.25)


def test_plant_clutch_follows_friction_and_kiss_inputs():
    plant = Plant(PlantConfig(seed=0))
    tc = plant.converter
    p, slip = 2.0e5, 5.0
    t0 = tc.clutch_torque(p, slip)
    tc.inputs = PlantInputs(friction_scale=0.7)
    assert tc.clutch_torque(p, slip) == pytest.approx(0.7 * t0)
    tc.inputs = PlantInputs(kiss_offset=10e3)
    c = tc.clutch
    expected = c.torque_per_newton * (c.piston_area * (p - 10e3) - c.spring_force) * math.tanh(slip / c.alpha)
    assert tc.clutch_torque(p, slip) == pytest.approx(expected)
    tc.inputs = NO_INPUTS
    assert tc.clutch_torque(p, slip) == t0


def test_plant_emulator_cli_refuses_bad_disturbances_before_opening_a_bus(capsys):
    from plant_emulator.cli import main

    assert main(["--interface", "virtual", "--disturbance", "earthquake", "--duration", "0.1"]) == 2
    assert "unknown disturbance" in capsys.readouterr().err
    assert main(["--interface", "virtual", "--plant", "kfactor", "--level", "10", "--duration", "0.1"]) == 2
    assert "kfactor plant takes physical disturbances" in capsys.readouterr().err


def test_the_abstract_level_is_stated_as_torques_on_the_shafts():
    """3 sigma of each channel is L % of the operating speed per second (reading `accel`), applied to the
    shaft inertias: linear in the level, and at 100 % hundreds of N·m on the turbine + vehicle."""
    s10 = Plant(PlantConfig(level_pct=10.0)).level_size()
    s100 = Plant(PlantConfig(level_pct=100.0)).level_size()
    for k in s10:
        assert s100[k] == pytest.approx(10 * s10[k])
    plant = Plant(PlantConfig(level_pct=100.0))
    sigma_t = plant.disturbance.sigma[1]
    assert sigma_t == pytest.approx(plant.state.omega_t / 3.0, rel=0.05)  # 3 sigma = 100 % of the speed, per s
    assert s100["turbine_and_vehicle_nm_rms"] > 300.0 and s100["pump_nm_rms"] < 20.0

"""The frozen-value rule (tcu/plausibility.py FreezeMonitor, tcu/rx_checks.py): an ideal, noise-free sender on
a steady shaft is not a fault; a frozen sender is caught by its alive counter; a frozen value inside fresh
frames is caught once the model says the shaft moved."""

from __future__ import annotations

import dataclasses
import math

import pytest

from plant_emulator.engine import EngineParams
from plant_emulator.plant import Plant
from plant_emulator.reluctor import ReluctorParams
from plant_emulator.service import EmulatorConfig
from tcc_shared.contract.codec import Classification, Transmitter
from tcc_shared.physics.params import NominalModel
from tcc_tools.runner import RunSpec, run_closed_loop
from tcu.faults import Fault
from tcu.plausibility import FreezeMonitor
from tcu.service import TccState, TcuConfig, TcuCore


def _ideal_plant(self: EmulatorConfig) -> Plant:
    """The emulator's plant with ideal tone wheels (no pitch error, no timer quantization) and no firing
    pulses: a steady shaft reads the same value, to the bit, sample after sample."""
    cfg = dataclasses.replace(
        self.plant_config(),
        engine=EngineParams(gas_pulse_ratio=0.0, pulse_offset=0.0, cycle_cov=0.0),
        pump_sensor=ReluctorParams(teeth=60, missing=2, pitch_error_std=0.0, timer_resolution=0.0),
        turbine_sensor=ReluctorParams(teeth=40, pitch_error_std=0.0, timer_resolution=0.0),
    )
    return Plant(cfg, nominal=self.nominal)


@pytest.fixture
def ideal_plant(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(EmulatorConfig, "make_plant", _ideal_plant)


@pytest.mark.usefixtures("ideal_plant")
def test_an_ideal_noise_free_steady_hold_is_no_fault() -> None:
    """Pass: 10 s lockstep, slip held at 40 RPM on the ideal plant: 0 fail-safe entries, 0 samples judged
    implausible (before: every one of 9960 samples stale, the TCU never left OPEN; tip-out: 5 entries)."""
    res = run_closed_loop(RunSpec(controller="idobc", scenario="hold", duration=10.0), keep_nodes=True)
    tcu, emu = res.tcu, res.emulator
    assert tcu is not None and emu is not None
    d = res.data
    flat = int((d["meas_pump_rpm"][1:] == d["meas_pump_rpm"][:-1]).sum())
    print(f"ideal hold: pump value repeated in {flat} of {len(d['t']) - 1} samples; counters {tcu.counters}")
    assert flat > 5000  # the sender is ideal: the value stays put for seconds
    assert tcu.counters.failsafe_entries == 0 and tcu.counters.failsafe_causes == {}
    assert tcu.counters.implausible_samples == 0 and tcu.counters.stale_samples == 0
    assert (d["mode"][d["t"] > 3.0] == TccState.SLIP).all()  # engaged and held


@pytest.mark.usefixtures("ideal_plant")
def test_a_value_frozen_on_the_ideal_plant_is_caught_once_the_model_says_the_shaft_moved() -> None:
    """Pass: the ``stale`` fault set (values frozen 6.0-6.5 s, valid counter and CRC) on the ideal plant: at
    6.0 s the target steps 50 -> 40 RPM, the controller moves the pressure, the frozen pump value stays
    put: one fail-safe entry (the fault's), no other."""
    res = run_closed_loop(RunSpec(controller="idobc", faults="stale"), keep_nodes=True)
    m = res.metrics
    print(f"ideal plant, stale: failsafe_reaction_ms = {m['failsafe_reaction_ms']:.0f}")
    assert res.tcu is not None and res.tcu.counters.stale_samples > 0
    assert m["failsafe_entries"] == 1 and m["false_failsafe_events"] == 0
    assert res.tcu.counters.failsafe_causes == {"IMPLAUSIBLE_SENSOR": 1}
    assert m["failsafe_reaction_ms"] <= 100.0


def test_a_frozen_sender_repeats_its_counter_and_the_speeds_time_out(contract) -> None:
    """Pass: a sender that repeats its last frame (counter, CRC and values unchanged): every repeat is
    REPEATED and rejected, the speed message times out (SENSOR_INVALID, FAIL_SAFE) -- the alive counter
    catches it, not the value rule (no stale sample)."""
    tx = Transmitter(contract, ["SPEED_SENSORS", "ENGINE_TORQUE", "TESTER_REQUEST"])
    core = TcuCore(TcuConfig(controller="pi", always_enabled=True, slip_target=50 * math.pi / 30), contract)
    speeds = {"PumpSpeed": 1500.0, "TurbineSpeed": 1450.0, "PumpSpeedValid": 1.0, "TurbineSpeedValid": 1.0}
    last = None
    entered = None
    for k in range(600):
        now = k * 1e-3
        if k < 400:
            last = tx.frame("SPEED_SENSORS", speeds)
        core.on_frame(last, now)  # from 0.4 s the same frame again and again
        core.on_frame(tx.frame("ENGINE_TORQUE", {"EngineTorque": 60.0, "EngineTorqueValid": 1.0}), now)
        core.tick(now)
        if k == 399:
            assert core.state == TccState.SLIP and core.counters.stale_samples == 0
        if k >= 400 and entered is None and core.state == TccState.FAIL_SAFE:
            entered = now
    assert entered is not None and core.faults & Fault.SENSOR_INVALID
    print(f"frozen sender: FAIL_SAFE {(entered - 0.4) * 1e3:.0f} ms after the counter stopped")
    timeout = contract.spec("SPEED_SENSORS").timeout
    assert entered - 0.4 <= timeout + 2e-3
    assert core.rx.counts[Classification.REPEATED] == 200
    assert core.counters.stale_samples == 0


NOMINAL = NominalModel()


def monitor() -> FreezeMonitor:
    return FreezeMonitor(NOMINAL, 1e-3, min_hold=0.04, min_rpm=300.0, moved_rpm=2.0)


def feed(m: FreezeMonitor, seconds: float, t0: float = 0.0, pump: float = 1500.0, turbine: float = 1450.0,
         pressure: float = 1.2e5, torque: float = 60.0) -> list[float]:  # fmt: skip
    """Times at which the pump is judged frozen."""
    out = []
    for k in range(round(seconds / 1e-3)):
        now = t0 + k * 1e-3
        if m.update(pump, turbine, pressure, torque, now)[0]:
            out.append(now)
    return out


def test_the_freeze_monitor_judges_a_flat_value_by_what_the_model_predicts() -> None:
    """Pass: a flat value under steady inputs is never frozen (10 s); under a pressure step of +0.5 bar
    (30 N·m on the nominal clutch, 21 N·m as the monitor's lower bound) it is, once the prediction passed
    2 RPM and the value has been held 40 ms; so under a reported engine-torque step; not in coast, without
    the torque signal, or below 300 RPM."""
    m = monitor()
    assert feed(m, 10.0) == []
    frozen = feed(m, 0.2, t0=10.0, pressure=1.7e5)  # the value held for 10 s already: judged at once
    assert frozen and frozen[0] < 10.02
    assert m.predicted_move_rpm()[0] < -2.0  # more clutch torque: the pump must slow down
    m = monitor()
    feed(m, 10.0)
    frozen = feed(m, 0.2, t0=10.0, pump=1500.25, pressure=1.7e5)  # a new value at the step: held 40 ms first
    assert frozen and abs(frozen[0] - 10.04) < 1e-9
    m = monitor()
    feed(m, 1.0)
    assert feed(m, 0.2, t0=1.0, torque=120.0)[0] <= 1.06
    for kwargs in ({"turbine": 1600.0}, {"torque": math.nan}, {"pump": 250.0, "turbine": 200.0}):
        m = monitor()
        feed(m, 1.0, **kwargs)
        assert feed(m, 0.5, t0=1.0, **{**kwargs, "pressure": 3e5}) == [], kwargs


def test_the_freeze_bound_grows_with_the_time_held() -> None:
    """Pass: a slow pressure ramp that a fading lining would need (the controller following it, the speeds
    unchanged: 5 N·m/s, under the 18 N·m/s allowed) is never frozen over 1 s; a fast one (200 N·m/s) is."""
    gain = 0.7 * NOMINAL.clutch.torque_per_newton * NOMINAL.clutch.piston_area  # the monitor's lower bound
    for rate, expect in ((5.0, False), (200.0, True)):
        m = monitor()
        feed(m, 1.0)
        hits = [m.update(1500.0, 1450.0, 1.2e5 + rate / gain * k * 1e-3, 60.0, 1.0 + k * 1e-3)[0] for k in range(1000)]
        assert any(hits) == expect, rate

"""The TCU core fed synthetic frames (no bus, no threads): state machine, fail-safe, recovery."""

import itertools
import math

import can
import pytest

from tcc_shared.contract.codec import Transmitter
from tcu.faults import Fault
from tcu.service import TccState, TcuConfig, TcuCore


class Feeder:
    def __init__(self, contract):
        self.tx = Transmitter(contract, ["SPEED_SENSORS", "ENGINE_TORQUE", "TESTER_REQUEST"])

    def frames(
        self, now=0.0, pump=1500.0, turbine=1450.0, enable=1.0, target=50.0, torque=True, ripple=True, engine_nm=60.0
    ):
        if ripple:  # what real wheels read: firing ripple and pitch errors move every sample (RPM)
            pump += 3.0 * math.sin(2 * math.pi * 45 * now)
            turbine += 1.0 * math.sin(2 * math.pi * 45 * now + 1.0)
        out = [
            self.tx.frame(
                "SPEED_SENSORS",
                {"PumpSpeed": pump, "TurbineSpeed": turbine, "PumpSpeedValid": 1.0, "TurbineSpeedValid": 1.0},
            )
        ]
        if torque:
            out.append(self.tx.frame("ENGINE_TORQUE", {"EngineTorque": engine_nm, "EngineTorqueValid": 1.0}))
        out.append(self.tx.frame("TESTER_REQUEST", {"SlipControlEnable": enable, "SlipTargetRequest": target}))
        return out


def run(core, feeder, seconds, t0=0.0, **kw):
    sent = []
    for k in range(round(seconds / 1e-3)):
        now = t0 + k * 1e-3
        for f in feeder.frames(now, **kw):
            core.on_frame(f, now)
        sent.extend((now, m) for m in core.tick(now))
    return sent


def pressures(sent, contract):
    spec = contract.spec("TCC_COMMAND")
    return [(t, spec.message.decode(m.data)["ClutchPressureCmd"]) for t, m in sent if m.arbitration_id == spec.frame_id]


def test_open_engaging_slip_and_release(contract):
    core = TcuCore(TcuConfig(controller="pi"), contract)
    feeder = Feeder(contract)
    run(core, feeder, 0.05, enable=0.0)
    assert core.state == TccState.OPEN and core.pressure == 0.0
    run(core, feeder, 0.3, t0=0.05, pump=1500, turbine=1200)  # 300 RPM slip: ramping
    assert core.state == TccState.ENGAGING and core.pressure > 0.5e5
    for i in range(100):  # the clutch pulls the speeds together (2.4 RPM per ms, plausible)
        run(core, feeder, 0.001, t0=0.35 + i * 1e-3, pump=1500, turbine=1200 + 2.4 * (i + 1))
    assert core.state == TccState.SLIP
    sent = run(core, feeder, 0.2, t0=0.45, pump=1500, turbine=1440, enable=0.0)
    assert core.state == TccState.OPEN and core.pressure == 0.0
    p = [v for _t, v in pressures(sent, contract)]
    assert max(abs(a - b) for a, b in itertools.pairwise(p)) <= 60e5 * 1e-3 / 1e3 + 0.1  # ramp, no step (kPa)


def test_sensor_stop_reaches_zero_pressure_within_80ms_and_recovers_without_step(contract):
    core = TcuCore(TcuConfig(controller="idobc", always_enabled=True, slip_target=50 * math.pi / 30), contract)
    feeder = Feeder(contract)
    run(core, feeder, 0.3, pump=1500, turbine=1450)
    assert core.state == TccState.SLIP and core.pressure > 0
    # sensors stop: only torque + tester frames arrive
    t_loss = 0.3
    zero_at = None
    for k in range(200):
        now = t_loss + k * 1e-3
        for f in feeder.frames(now)[1:]:
            core.on_frame(f, now)
        core.tick(now)
        if zero_at is None and core.pressure == 0.0:
            zero_at = now
    assert core.state == TccState.FAIL_SAFE and core.faults & Fault.SENSOR_INVALID
    reaction_ms = (zero_at - t_loss) * 1e3
    print(f"sensor loss to zero pressure: {reaction_ms:.0f} ms")
    assert reaction_ms <= 80
    sent = run(core, feeder, 0.5, t0=0.5, pump=1500, turbine=1450)
    p = [v for _t, v in pressures(sent, contract)]
    assert core.state == TccState.SLIP
    assert max(abs(a - b) for a, b in itertools.pairwise(p)) < 20.0  # kPa per ms: a ramp, never a step
    assert core.counters.failsafe_entries == 1


def test_implausible_speeds_are_held_then_latched(contract):
    core = TcuCore(TcuConfig(controller="pi", always_enabled=True), contract)
    feeder = Feeder(contract)
    run(core, feeder, 0.2)
    before = core.omega_p
    run(core, feeder, 0.001, t0=0.2, pump=3000)  # one tooth-count glitch: a 1500 RPM jump in 1 ms
    assert core.omega_p == before and core.counters.implausible_samples == 1
    assert core.state != TccState.FAIL_SAFE


def test_reverse_slip_is_implausible_in_drive_and_physics_in_coast(contract):
    """Pass: turbine 300 RPM faster than pump latches IMPLAUSIBLE_SENSOR after the engine has delivered
    60 N·m for over ``reverse_slip_settle``; the same speeds with the engine at -10 N·m (coast), and in
    the first ``reverse_slip_settle`` of a tip-in from coast, are plausible: no fault, no fail-safe."""
    cfg = TcuConfig(controller="pi", always_enabled=True)
    drive = TcuCore(cfg, contract)
    feeder = Feeder(contract)
    run(drive, feeder, 0.6)
    assert drive.state == TccState.SLIP
    run(drive, feeder, 0.005, t0=0.6, pump=1400, turbine=1700)
    assert drive.faults & Fault.IMPLAUSIBLE_SENSOR and drive.state == TccState.FAIL_SAFE

    coast = TcuCore(cfg, contract)
    feeder = Feeder(contract)
    run(coast, feeder, 1.0, pump=1300, turbine=1600, engine_nm=-10.0)
    assert coast.counters.implausible_samples == 0 and coast.counters.failsafe_entries == 0
    tip_in = cfg.reverse_slip_settle - 0.05
    run(coast, feeder, tip_in, t0=1.0, pump=1300, turbine=1600, engine_nm=60.0)
    assert coast.counters.implausible_samples == 0 and coast.counters.failsafe_entries == 0
    run(coast, feeder, 0.1, t0=1.0 + tip_in, pump=1300, turbine=1600, engine_nm=60.0)
    assert coast.faults & Fault.IMPLAUSIBLE_SENSOR and coast.state == TccState.FAIL_SAFE


def test_the_speed_step_limit_grows_with_the_time_since_the_last_sample(contract):
    """A 60 RPM change is implausible 1 ms after the last sample (limit 5000 rad/s^2 x 1 ms = 48 RPM)
    but plausible 3 ms after it (two frames lost: the most the E2E sequence check lets through)."""
    for gap_ms, expect_held in ((1, True), (3, False)):
        core = TcuCore(TcuConfig(controller="pi", always_enabled=True), contract)
        feeder = Feeder(contract)
        run(core, feeder, 0.2, pump=1500.0, turbine=1450.0)
        before = core.counters.implausible_samples
        for k in range(gap_ms - 1):  # the TCU keeps ticking; only the speed frames are missing
            now = 0.2 + k * 1e-3
            for f in feeder.frames(now)[1:]:
                core.on_frame(f, now)
            core.tick(now)
        t = 0.2 + (gap_ms - 1) * 1e-3
        for f in feeder.frames(t, pump=1560.0, turbine=1450.0, ripple=False):
            core.on_frame(f, t)
        core.tick(t)
        assert (core.counters.implausible_samples > before) == expect_held, gap_ms


def test_frozen_speed_values_behind_valid_frames_are_implausible(contract):
    """Pass: valid frames whose speed values stop changing while the reported engine torque steps by
    +60 N·m (the model: the pump must speed up ~3 RPM per ms) drive FAIL_SAFE once the value has been held
    stale_after (40 ms) and implausible_after samples in a row were judged; the same flat values with
    steady inputs are a steady shaft, not a fault; a shaft at rest reading a constant 0 is not stale."""
    cfg = TcuConfig(controller="idobc", always_enabled=True, slip_target=50 * math.pi / 30)
    core = TcuCore(cfg, contract)
    feeder = Feeder(contract)
    run(core, feeder, 0.3)
    assert core.state == TccState.SLIP and core.counters.stale_samples == 0
    frozen_at = 0.3
    detected = None
    for k in range(100):
        now = frozen_at + k * 1e-3
        for f in feeder.frames(now, pump=1503.0, turbine=1451.0, ripple=False, engine_nm=120.0):
            core.on_frame(f, now)
        core.tick(now)
        if detected is None and core.state == TccState.FAIL_SAFE:
            detected = now
    assert detected is not None and core.faults & Fault.IMPLAUSIBLE_SENSOR
    print(f"stale values: FAIL_SAFE {(detected - frozen_at) * 1e3:.0f} ms after the values froze")
    assert cfg.stale_after <= detected - frozen_at <= cfg.stale_after + cfg.implausible_after * 1e-3 + 1e-9
    assert core.counters.stale_samples > 0

    steady = TcuCore(cfg, contract)
    run(steady, feeder, 0.3)
    run(steady, feeder, 1.0, t0=0.3, pump=1500.0, turbine=1450.0, ripple=False)  # slip = target
    assert steady.state == TccState.SLIP and steady.counters.stale_samples == 0
    at_rest = TcuCore(TcuConfig(controller="pi"), contract)
    run(at_rest, feeder, 0.3, pump=0.0, turbine=0.0, enable=0.0, ripple=False)
    assert at_rest.counters.stale_samples == 0 and at_rest.counters.implausible_samples == 0


def test_foreign_command_frame_is_flagged(contract):
    core = TcuCore(TcuConfig(), contract)
    forged = Transmitter(contract, ["TCC_COMMAND"]).frame("TCC_COMMAND", {"ClutchPressureCmd": 1500.0})
    core.on_frame(forged, 0.0)
    core.tick(0.0)
    assert core.faults & Fault.FOREIGN_COMMAND and core.counters.foreign_commands == 1


def test_error_frames_drive_the_safe_state(contract):
    core = TcuCore(TcuConfig(controller="pi", always_enabled=True), contract)
    feeder = Feeder(contract)
    run(core, feeder, 0.3)
    assert core.state == TccState.SLIP
    core.on_frame(can.Message(is_error_frame=True), 0.3)
    core.tick(0.3)
    assert core.state == TccState.FAIL_SAFE and core.faults & Fault.BUS_ERROR


def test_status_frame_reports_state_controller_and_counters(contract):
    core = TcuCore(TcuConfig(controller="ddobc", always_enabled=True), contract)
    sent = run(core, Feeder(contract), 0.3)
    st = contract.spec("TCU_STATUS")
    last = [m for _t, m in sent if m.arbitration_id == st.frame_id][-1]
    v = st.message.decode(last.data, decode_choices=False)
    assert v["TccState"] == TccState.SLIP and v["ActiveController"] == 2
    assert v["MeasuredSlip"] == pytest.approx(50.0, abs=0.5)

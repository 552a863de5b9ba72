"""The pytest plugin, the assertions by DBC name (and their messages) and the controller plug-in API."""

import math
import subprocess
import sys
import threading
import time

import can
import pytest

from tcc_shared.errors import ConfigError
from tcc_shared.node.scheduler import LockstepScheduler
from tcc_tools.expect import BusAssertionError, BusTrace
from tcc_tools.pytest_plugin import run_plant
from tcu.controllers.registry import PLUGIN_CODE, PluggedCore, available, resolve
from tcu.controllers.slip import CONTROLLERS, make_slip_controller
from tcu.service import TccState, TcuConfig, TcuCore

pytest_plugins = ["pytester"]

GS_PI = "examples.gain_scheduled_pi:GainScheduledPi"


@pytest.fixture(scope="module")
def cruise(request):
    from tcc_tools.pytest_plugin import run_rig

    return run_rig(controller=GS_PI, scenario="cruise", duration=4.0)


# -- registry ----------------------------------------------------------------------------------------
def test_builtins_are_registered_through_the_entry_point_group():
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group="tcc_hil.controllers")}
    assert set(CONTROLLERS) <= names
    assert available()[:4] == list(CONTROLLERS)
    for name in CONTROLLERS:
        assert resolve(name).builtin
        assert type(make_slip_controller(name).core).__name__ != "PluggedCore"


def test_unknown_controller_is_a_one_line_error():
    with pytest.raises(ConfigError) as e:
        TcuConfig(controller="nope")
    assert "\n" not in str(e.value) and "idobc" in str(e.value) and "MODULE:CLASS" in str(e.value)
    with pytest.raises(ConfigError, match="cannot import 'no_such_mod'"):
        resolve("no_such_mod:X")
    with pytest.raises(ConfigError, match="has no attribute 'Nope'"):
        resolve("examples.gain_scheduled_pi:Nope")


@pytest.mark.parametrize(
    "argv",
    [
        [sys.executable, "-m", "tcu.cli", "-i", "virtual", "--controller", "nope", "--duration", "0.01"],
        [sys.executable, "-m", "tcc_tools.study_cli", "run", "--controller", "nope", "--duration", "0.1"],
        [sys.executable, "-m", "tcc_tools.study_cli", "sweep", "--controllers", "idobc,nope", "--out", "/tmp"],
    ],
)
def test_unknown_controller_exits_2_with_one_line(argv):
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown controller 'nope'" in lines[0], r.stderr


def test_plugged_controller_is_wrapped_by_the_shell():
    c = make_slip_controller(GS_PI)
    assert isinstance(c.core, PluggedCore) and c.code == PLUGIN_CODE
    assert c.stage is not None and c.actuator is not None and c.lead is not None and c.adaptation is not None
    wp, wt = 2000 * math.pi / 30, 1950 * math.pi / 30
    c.reset(wp, wt, 100e3, 60.0)
    rec = c.step(wp, wt, 50 * math.pi / 30, 60.0, 1e-3)
    assert rec.pressure > 0 and rec.faults == 0


class _Raises:
    def __init__(self, context):
        self.n = 0

    def reset(self, omega_p, omega_t, torque, engine_torque):
        pass

    def step(self, omega_p, omega_t, slip_target, engine_torque, dt, applied_torque, saturated):
        self.n += 1
        if self.n > 3:
            raise KeyError("boom")
        return 50.0


class _Nan(_Raises):
    def step(self, *args):
        return math.nan


@pytest.mark.parametrize("cls", ["_Raises", "_Nan"])
def test_a_failing_plugin_releases_the_clutch_like_a_builtin(cls):
    from tcu.faults import Fault

    c = make_slip_controller(f"{__name__}:{cls}")
    wp, wt = 2000 * math.pi / 30, 1950 * math.pi / 30
    c.reset(wp, wt, 100e3, 60.0)
    for _ in range(5):
        rec = c.step(wp, wt, 50 * math.pi / 30, 60.0, 1e-3)
    assert rec.pressure == 0.0 and rec.faults & Fault.CONTROLLER_NONFINITE


def test_plugged_controller_runs_in_the_sweep(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcc_tools.study_cli",
            "sweep",
            "--controllers",
            f"pi,{GS_PI}",
            "--disturbances",
            "tipin",
            "--conditions",
            "nominal",
            "--seeds",
            "1",
            "--duration",
            "3",
            "--workers",
            "1",
            "--no-progress",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    table = (tmp_path / "results.csv").read_text()
    assert GS_PI in table and ",pi," in table


# -- the lockstep rig and the assertions --------------------------------------------------------------
def test_rig_is_deterministic_and_carries_frames_arrays_and_metrics(tcc_rig):
    a = tcc_rig(controller="pi", scenario="cruise", duration=2.0, seed=3)
    b = tcc_rig(controller="pi", scenario="cruise", duration=2.0, seed=3)
    assert len(a.frames) > 5000 and a.data["t"].size > 1500 and "rms_error_rpm" in a.metrics
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in a.frames] == [
        (m.timestamp, m.arbitration_id, bytes(m.data)) for m in b.frames
    ]
    assert a.log_path is not None


def test_expect_passes_and_fails_with_a_readable_message(cruise):
    t = cruise.expect("TCU_STATUS", TccState="SLIP", within=2.0)
    assert 1.0 < t < 2.0
    assert cruise.expect("TCU_STATUS", TccState=2) == t
    with pytest.raises(BusAssertionError) as e:
        cruise.expect("TCU_STATUS", TccState="SLIP", within=1.1)
    msg = str(e.value)
    assert msg.startswith("expected TCU_STATUS with TccState == SLIP (2) within 1.1 s after 0.000 s")
    assert "TccState: OPEN (0) from 0.000 s, ENGAGING (1) from" in msg
    assert f"first match at {t:.3f} s" in msg
    with pytest.raises(BusAssertionError, match=r"no value 'SLEEP' in the DBC's value table \(OPEN \(0\)"):
        cruise.expect("TCU_STATUS", TccState="SLEEP")
    with pytest.raises(BusAssertionError, match="has no signal 'Nope'"):
        cruise.expect("TCU_STATUS", Nope=1)
    cruise.expect("TCU_STATUS", MeasuredSlip=(0, 100), after=t + 1.0, within=0.1)


def test_cycle_time_and_e2e_assertions(cruise):
    stats = cruise.assert_cycle_time("TCC_COMMAND")
    assert stats["mean_ms"] == pytest.approx(1.0, abs=0.01)
    assert cruise.assert_e2e("SPEED_SENSORS") > 3000
    # a trace with a gap and a corrupted frame
    frames = [m for m in cruise.frames if not (m.arbitration_id == 0x100 and 1.5 < m.timestamp - cruise.t0 < 1.51)]
    bad = list(frames)
    i = next(k for k, m in enumerate(bad) if m.arbitration_id == 0x100 and m.timestamp - cruise.t0 > 2.0)
    bad[i] = can.Message(
        timestamp=bad[i].timestamp,
        arbitration_id=0x100,
        data=bytes([bad[i].data[0] ^ 1]) + bytes(bad[i].data[1:]),
        is_extended_id=False,
    )
    tr = BusTrace(bad, cruise.contract, cruise.t0)
    with pytest.raises(BusAssertionError) as e:
        tr.assert_cycle_time("TCC_COMMAND")
    assert "expected TCC_COMMAND every 1 ms +-10 % (GenMsgCycleTime): 1 of" in str(e.value)
    assert "worst: 11.00 ms, the frame at 1.511 s after the one at 1.500 s" in str(e.value)
    with pytest.raises(BusAssertionError) as e:
        tr.assert_e2e("TCC_COMMAND")
    assert "counter" in str(e.value) and "CRC 0x" in str(e.value) and "at 2.001 s" in str(e.value)


def test_slip_and_lockup_assertions(cruise):
    t = cruise.expect("TCU_STATUS", TccState="SLIP")
    worst = cruise.assert_slip_within(25.0, after=t + 1.0)
    cruise.assert_no_lockup()
    with pytest.raises(BusAssertionError) as e:
        cruise.assert_slip_within(worst / 2, after=t + 1.0)
    assert f"expected slip within +-{worst / 2:g} RPM of its target from" in str(e.value)
    assert "worst at" in str(e.value) and "(true slip, 50 ms mean)" in str(e.value)
    with pytest.raises(BusAssertionError, match=r"expected no lock-up \(\|true slip\| >= 100 RPM"):
        cruise.assert_no_lockup(threshold_rpm=100.0)


def test_failsafe_within_budget(tcc_rig):
    tr = tcc_rig(controller="idobc", scenario="cruise", duration=6.3, faults="sensor-stop")
    assert tr.fault_onsets == [6.0]
    ms = tr.assert_failsafe_within(0.080) * 1e3
    assert ms <= 80
    with pytest.raises(BusAssertionError) as e:
        tr.assert_failsafe_within(0.001)
    msg = str(e.value)
    assert "expected fail-safe (ClutchPressureCmd 0 kPa) within 1 ms of the fault at 6.000 s" in msg
    assert f"first 0 kPa at {6.0 + ms / 1e3:.3f} s" in msg and "kPa before the fault" in msg


def test_plugin_code_reaches_the_bus(cruise):
    t = cruise.expect("TCU_STATUS", TccState="SLIP")
    cruise.expect("TCU_STATUS", ActiveController=PLUGIN_CODE, after=t, within=0.02)


# -- the emulator alone against an in-process TCU (lockstep over python-can's virtual bus) ---------------
def test_plant_fixture_against_an_in_process_tcu(tcc_contract):
    channel = f"hil-{time.monotonic_ns()}"
    tcu = TcuCore(TcuConfig(controller=GS_PI), tcc_contract)
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    sched = LockstepScheduler(
        bus, tcu, tcc_contract.spec("SPEED_SENSORS").frame_id, announce=lambda now: [tcu.status_frame(now)]
    )
    th = threading.Thread(target=sched.run, args=(3.0,), daemon=True)
    th.start()
    try:
        trace = run_plant("virtual", channel, scenario="cruise", duration=3.0, contract=tcc_contract)
    finally:
        sched.stop.set()
        th.join(10)
        bus.shutdown()
    assert tcu.state == TccState.SLIP
    t = trace.expect("TCU_STATUS", TccState="SLIP", within=2.0)
    trace.assert_slip_within(25.0, after=t + 1.0)
    trace.assert_cycle_time("SPEED_SENSORS")
    assert trace.metrics is not None and trace.metrics["lockup_events"] == 0


def test_bus_recorder_sniffs_a_virtual_bus(tcc_bus_recorder, tcc_contract):
    channel = f"sniff-{time.monotonic_ns()}"
    rec = tcc_bus_recorder("virtual", channel)
    from tcc_shared.contract.codec import Transmitter

    tx = Transmitter(tcc_contract, ("TCC_COMMAND",))
    with can.Bus(interface="virtual", channel=channel) as bus:
        for k in range(20):
            bus.send(tx.frame("TCC_COMMAND", {"TccMode": 0.0, "ClutchPressureCmd": 0.0}, k * 1e-3))
        deadline = time.monotonic() + 5
        while len(rec.frames) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
    trace = rec.stop()
    assert len(trace.frames) == 20
    trace.assert_e2e("TCC_COMMAND")
    trace.expect("TCC_COMMAND", TccMode="OPEN")


def test_vcan_rig_skips_with_the_sandbox_hint_or_runs(tcc_vcan_rig):
    trace = tcc_vcan_rig(controller="pi", scenario="cruise", duration=3.0)
    t = trace.expect("TCU_STATUS", TccState="SLIP", within=2.0)
    trace.assert_slip_within(25.0, after=t + 1.0)
    trace.assert_cycle_time("TCC_COMMAND")


def test_tcc_plant_skips_without_a_bus(pytester):
    pytester.makepyfile("def test_x(tcc_plant):\n    tcc_plant()\n")
    r = pytester.runpytest_subprocess("-rs")
    r.stdout.fnmatch_lines(["*no HIL bus: give --tcc-interface*"])

"""Bus-level tests on python-can's virtual bus: the two services close the loop through the DBC."""

import threading
import time

import can
import numpy as np
import pytest

from plant_emulator.scenario import load_scenario
from plant_emulator.service import EmulatorConfig, EmulatorCore
from tcc_shared.node.scheduler import RealtimeScheduler
from tcc_tools.runner import RunSpec, run_closed_loop
from tcu.controllers.slip import CONTROLLERS
from tcu.service import TccState, TcuConfig, TcuCore


@pytest.mark.parametrize("level", [0.0, 10.0])
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_thesis_scenario_holds_slip_without_lockup(tcc_rig, controller, level):
    """Through the pytest plugin (tcc_rig) and its assertions by DBC name, so they run on every CI run."""
    res = tcc_rig(controller=controller, scenario="thesis", level_pct=level, seed=1)
    m = res.metrics
    engaged = res.expect("TCU_STATUS", TccState="SLIP", within=4.5)
    assert engaged == pytest.approx(m["engaged_at_s"], abs=0.011)  # TCU_STATUS (10 ms) vs TCC_COMMAND (1 ms)
    res.assert_no_lockup()
    for message in ("SPEED_SENSORS", "ENGINE_TORQUE", "TCC_COMMAND", "TCU_STATUS"):
        res.assert_cycle_time(message, tolerance=0.01)
    for message in ("SPEED_SENSORS", "ENGINE_TORQUE", "TCC_COMMAND", "TCU_STATUS", "TESTER_REQUEST"):
        res.assert_e2e(message)
    print(
        f"{controller} {level:g} %: rms {m['rms_error_rpm']:.2f} RPM, tracking {m['tracking_rms_rpm']:.2f} RPM, "
        f"min slip {m['min_slip_rpm']:.1f} RPM, isolation {m['isolation_ratio']:.3f}"
    )
    assert m["engaged_at_s"] < 4.5
    assert m["lockup_events"] == 0
    assert m["coupled_time_s"] == 0.0
    assert m["tracking_rms_rpm"] < 6.0
    assert m["failsafe_entries"] == 0 and not m["rejected_frames"]
    if controller in ("idobc", "ddobc"):
        # entry into SLIP: predicted hand-over + target ramp (tcu/handover.py); before them both DOBCs
        # went 39-49 RPM below the target in the 0.5 s after entry (measured with both disabled, seed 1)
        d = res.data
        entry = int(np.flatnonzero((d["mode"][1:] == 2) & (d["mode"][:-1] == 1))[0]) + 1
        window = slice(entry, entry + 500)
        undershoot = float(np.min((d["pump_rpm"] - d["turbine_rpm"] - d["target_rpm"])[window]))
        print(f"{controller} {level:g} %: {undershoot:.1f} RPM after entry")
        assert undershoot > -20.0


def test_same_seed_gives_a_byte_identical_trace(tmp_path):
    paths = []
    for i, seed in enumerate((3, 3, 4)):
        p = tmp_path / f"run{i}.log"
        run_closed_loop(RunSpec(controller="idobc", level_pct=25, seed=seed, duration=5.0), trace=p)
        paths.append(p.read_bytes())
    assert len(paths[0]) > 100_000
    assert paths[0] == paths[1]
    assert paths[0] != paths[2]


def test_realtime_services_reach_slip_and_exchange_frames(contract):
    """Function, never timing: these machines stall, so only counts are asserted."""
    channel = f"rt-smoke-{time.monotonic_ns()}"
    tcu_bus = can.Bus(interface="virtual", channel=channel)
    emu_bus = can.Bus(interface="virtual", channel=channel)
    tcu = TcuCore(TcuConfig(controller="idobc"), contract)
    emu = EmulatorCore(EmulatorConfig(scenario=load_scenario("cruise", duration=60.0)), contract)
    t_sched = RealtimeScheduler(tcu_bus, tcu)
    e_sched = RealtimeScheduler(emu_bus, emu)
    threads = [threading.Thread(target=s.run, args=(60.0,), daemon=True) for s in (e_sched, t_sched)]
    for th in threads:
        th.start()
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and not (tcu.state == TccState.SLIP and emu.k > 2500):
        time.sleep(0.05)
    for s in (t_sched, e_sched):
        s.stop.set()
    for th in threads:
        th.join(5.0)
    tcu_bus.shutdown()
    emu_bus.shutdown()
    assert tcu.state == TccState.SLIP
    ticks = tcu.counters.ticks
    commands = emu.rx.counts
    received_ok = sum(n for c, n in commands.items() if c.accepted)
    # every TCU tick sent one command; the emulator received them (a few may still be in flight)
    assert received_ok >= ticks - 5
    assert tcu.rx.state("SPEED_SENSORS").values  # and sensor frames came the other way
    print(
        f"realtime smoke: TCU {ticks} ticks, {t_sched.stats.missed} missed; emulator {emu.k} ticks, "
        f"{e_sched.stats.missed} missed; step median {t_sched.stats.median_us():.0f} us"
    )


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_tipout_coast_then_tipin_recovers_slip_control(tcc_rig, controller):
    """`tipout`: at 60 N·m in slip control, the engine torque ramps to -15 N·m (coast: the turbine drives
    the engine) and back to 90 N·m.  Pass: no fail-safe entry (coast is not a sensor fault), the idle
    governor keeps the engine above 600 RPM, the stator never turns faster than 1.5x the faster shaft,
    and within 2 s of the tip-in the slip (50 ms mean) is back within 20 RPM of its 50 RPM target and
    stays there to the end."""
    res = tcc_rig(controller=controller, level_pct=10.0, seed=0, scenario="tipout")
    with pytest.raises(AssertionError, match="it did not come"):  # coast is not a sensor fault
        res.expect("TCU_STATUS", TccState="FAIL_SAFE")
    res.assert_slip_within(20.0, after=5.2 + 2.0, mean_over=0.05)
    d = {k: np.asarray(v) for k, v in res.data.items()}
    assert res.metrics["failsafe_entries"] == 0
    coast = (d["t"] > 3.3) & (d["t"] < 5.0)
    assert d["pump_rpm"][coast].min() > 600.0
    # with the torus flow held at zero the stator feels no flow reaction: it must not run away (it did,
    # past 3800 RPM, while the clamp on Q had no constraint force)
    assert (d["stator_rpm"] <= 1.5 * np.maximum(d["pump_rpm"], d["turbine_rpm"])).all()
    n = 50
    slip = np.convolve(d["pump_rpm"] - d["turbine_rpm"], np.ones(n) / n, mode="valid")
    t = d["t"][n - 1 :]
    off = np.flatnonzero((t >= 5.0) & (np.abs(slip - 50.0) >= 20.0))
    recovered_at = t[off[-1]] if off.size else 5.0
    print(f"{controller} tipout: coast at {d['pump_rpm'][coast].min():.0f} RPM, slip back at {recovered_at:.2f} s")
    assert recovered_at <= 5.2 + 2.0

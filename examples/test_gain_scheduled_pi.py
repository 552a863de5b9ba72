"""Bus-level tests of the plugged-in controller :class:`examples.gain_scheduled_pi.GainScheduledPi`.

Uses the fixtures and assertions of tcc-hil's pytest plugin (installed with the package)::

    python -m pytest examples/test_gain_scheduled_pi.py
"""

import os
import subprocess
import sys
from pathlib import Path

from examples.gain_scheduled_pi import GainScheduledPi

HERE = Path(__file__).resolve().parent


def test_holds_slip_in_the_cruise_scenario(tcc_rig):
    trace = tcc_rig(controller=GainScheduledPi, scenario="cruise", duration=5.0)
    engaged = trace.expect("TCU_STATUS", TccState="SLIP", within=2.0)  # value-table name
    trace.assert_slip_within(20.0, after=engaged + 1.0)  # true slip, 50 ms mean
    trace.assert_no_lockup()
    for message in ("TCC_COMMAND", "TCU_STATUS", "SPEED_SENSORS"):
        trace.assert_cycle_time(message, tolerance=0.1)
    trace.assert_e2e("TCC_COMMAND")
    trace.assert_e2e("TCU_STATUS")
    assert trace.metrics["failsafe_entries"] == 0


def test_tip_in_keeps_slip_control(tcc_rig):
    trace = tcc_rig(
        controller="examples.gain_scheduled_pi:GainScheduledPi",
        scenario="hold",
        duration=5.0,
        disturbances=("tipin:delta=40",),
    )
    trace.expect("TCU_STATUS", TccState="SLIP", within=3.0)
    trace.assert_no_lockup()
    assert trace.metrics["failsafe_entries"] == 0


def test_sensor_loss_drives_fail_safe_within_80_ms(tcc_rig):
    trace = tcc_rig(controller=GainScheduledPi, scenario="cruise", duration=6.3, faults="sensor-stop")
    reaction = trace.assert_failsafe_within(0.080)  # fault onset from the injected fault set
    print(f"fail-safe reaction {reaction * 1e3:.0f} ms")


def test_a_broken_controller_fails_with_a_readable_message():
    """Run the deliberately broken example (``broken/``, xfail there) for real and read its failure."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE.parent), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            str(HERE / "broken" / "test_broken_pi.py"),
            "--runxfail",
            "-q",
            "-p",
            "no:cacheprovider",
            "--tb=short",
            "-W",
            "ignore::pytest.PytestAssertRewriteWarning",
        ],
        capture_output=True,
        text=True,
        cwd=HERE.parent,
        env=env,
        timeout=120,
    )
    out = r.stdout + r.stderr
    print(out[-3000:])
    assert r.returncode == 1, out[-3000:]  # tests failed (not a crash, not a usage error)
    assert "BusAssertionError: expected slip within +-20 RPM of its target" in out
    assert "worst at" in out and "error +" in out and "target 40.0" in out  # what came, and when
    assert "1 failed" in out

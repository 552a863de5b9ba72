"""HIL-style test: the plant emulator alone (``tcc_plant``) against an external TCU process.

Here the external TCU is tcc-hil's own ``tcu`` running the plugged-in controller, on python-can's
``udp_multicast`` interface (processes on one machine, no SocketCAN needed).  For a real ECU, start
nothing and point the fixture at its bus::

    python -m pytest examples/test_external_tcu.py --tcc-interface socketcan --tcc-channel can0
"""

import os
import subprocess
from pathlib import Path

import pytest

from tcc_tools.pytest_plugin import tcu_command

HERE = Path(__file__).resolve().parent


@pytest.fixture
def external_tcu(request):
    """Our own ``tcu`` on udp_multicast in lockstep, unless the run targets a real bus."""
    if request.config.getoption("--tcc-interface"):
        yield None  # a real ECU is on --tcc-interface/--tcc-channel
        return
    pytest.importorskip("msgpack", reason="udp_multicast needs msgpack: pip install 'tcc-hil[multicast]'")
    group = f"239.74.{os.getpid() % 250}.{(os.getpid() // 250) % 250 + 1}"  # one group per test run
    cmd = tcu_command(
        "udp_multicast", group, "examples.gain_scheduled_pi:GainScheduledPi", "lockstep", ("--duration", "4.5")
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE.parent), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(cmd, cwd=HERE.parent, env=env, stderr=subprocess.PIPE, text=True)
    yield {"interface": "udp_multicast", "channel": group}
    proc.terminate()
    proc.communicate(timeout=20)


def test_external_tcu_holds_slip(tcc_plant, external_tcu):
    bus = external_tcu or {}
    trace = tcc_plant(**bus, scenario="cruise", duration=4.0, mode="lockstep")
    engaged = trace.expect("TCU_STATUS", TccState="SLIP", within=2.0)
    trace.assert_slip_within(25.0, after=engaged + 1.0)
    trace.assert_no_lockup()
    trace.assert_cycle_time("TCC_COMMAND", tolerance=0.1)
    trace.assert_e2e("TCC_COMMAND")

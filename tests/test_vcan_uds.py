"""UDS end to end on a real SocketCAN vcan0: ``tcu --uds`` and ``plant-emulator --no-tester`` as processes,
the ``udsoncan`` client over ``can-isotp`` (python-can socketcan) as the tester, candump recording.

Run through the sandbox where the kernel has no CAN:
    TCC_REQUIRE_VCAN=1 tools/vcan-sandbox -- .venv/bin/python -m pytest -q -m vcan tests/test_vcan_uds.py
They skip without vcan0, unless TCC_REQUIRE_VCAN=1 (CI), where a missing vcan0 is a failure.  Assertions
are functional (responses, states reached, DTCs, frame format); inside User-Mode Linux a real-time Python
TCU overruns (tests/test_vcan.py), so nothing here depends on control quality or timing.
"""

import os
import signal
import subprocess
import sys
import tempfile
import time

import can
import pytest

from tcc_tools.pytest_plugin import require_vcan, wait_for_frame
from tcc_tools.trace import read_log

pytestmark = pytest.mark.vcan


require_vcan("candump")

pytest.importorskip("udsoncan")
pytest.importorskip("isotp")

from udsoncan.exceptions import NegativeResponseException  # noqa: E402

from tcu.faults import Fault  # noqa: E402
from tcu.service import TccState  # noqa: E402
from tcu.uds import DTCS  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from test_uds_udsoncan import open_client, read, wait_for  # noqa: E402

BUS = ["--interface", "socketcan", "--channel", "vcan0"]


def spawn(module, *args):
    """The node as its own process; its output goes to temporary files, not pipes: a pipe nobody reads
    until the end fills (64 KiB of `-v` lines in a stall-ridden UML run) and blocks the node's tick."""
    out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")  # noqa: SIM115 -- live as long as the node
    proc = subprocess.Popen([sys.executable, "-m", module, *BUS, *args], stdout=out, stderr=err, text=True)
    proc.communicate = lambda timeout=None: _read_back(proc, out, err, timeout)  # type: ignore[method-assign]
    return proc


def _read_back(proc, out, err, timeout):
    proc.wait(timeout=timeout)
    out.seek(0)
    err.seek(0)
    return out.read(), err.read()


def wait_for_tcu(contract, timeout=120.0):
    """Block until the TCU sends its first command frame (Python start-up inside UML takes seconds)."""
    wait_for_frame(contract.spec("TCC_COMMAND").frame_id, timeout=timeout)


def test_udsoncan_client_against_tcu_process_on_vcan0(contract, tmp_path):
    version = subprocess.run(
        [sys.executable, "-m", "tcu.cli", "--version"], capture_output=True, text=True, check=True
    ).stdout.split()[-1]
    dump_path = tmp_path / "uds.log"
    with dump_path.open("w") as fh:
        # 0x7E1 and 0x7E9 differ in bit 3 only: one candump filter takes both
        dump = subprocess.Popen(["candump", "-L", "vcan0,7E1:7F7"], stdout=fh)
        tcu = spawn("tcu.cli", "--uds", "-v")
        wait_for_tcu(contract)
        emu = spawn("plant_emulator.cli", "--no-tester", "--no-truth", "--scenario", "hold", "--duration", "20")
        bus = can.Bus(interface="socketcan", channel="vcan0")
        client = open_client(bus, version)
        states = set()
        try:
            with client:
                assert read(client, 0xF186) == 1
                assert read(client, 0xF195) == version
                with pytest.raises(NegativeResponseException) as exc:
                    client.start_routine(0x0301)
                assert exc.value.response.code == 0x7F  # RoutineControl needs the extended session
                client.change_session(3)
                client.write_data_by_identifier(0x0102, 400)
                assert read(client, 0x0102) == 400
                assert client.start_routine(0x0301).positive

                def engaged():
                    client.tester_present()
                    state = read(client, 0x0104)
                    states.add(TccState(state).name)
                    # FAIL_SAFE is entered only from ENGAGING or SLIP (tcu.modes): the routine engaged, and a
                    # stall of this machine may trip the safe state between two of these polls
                    return state in (TccState.ENGAGING, TccState.SLIP, TccState.FAIL_SAFE)

                assert wait_for(engaged, timeout=60), f"the routine did not engage the clutch: states {states}"
                # the emulator ends after 20 s: the sensor frames stop, the TCU enters FAIL_SAFE, a DTC is set
                # (or was set earlier, by a fail-safe entry during a stall of this machine)
                emu.communicate(timeout=180)
                code = DTCS[Fault.SENSOR_INVALID][0]

                def confirmed():
                    client.tester_present()
                    return [d for d in client.get_dtc_by_status_mask(0x08).service_data.dtcs if d.id == code]

                assert wait_for(confirmed, timeout=30), "no confirmed U0100-87 after the sensor frames stopped"
                snapshots = client.get_dtc_snapshot_by_dtc_number(code, record_number=1).service_data.dtcs[0].snapshots
                assert {s.did for s in snapshots} == {0x0100, 0x0106, 0x0107, 0x0103, 0x0104}
                client.clear_dtc(0xFFFFFF)
                assert client.get_dtc_by_status_mask(0x08).service_data.dtcs == []
        finally:
            bus.shutdown()
            if emu.poll() is None:
                emu.kill()
                emu.communicate()
            tcu.send_signal(signal.SIGTERM)
            _out, err = tcu.communicate(timeout=60)
            time.sleep(0.2)
            dump.send_signal(signal.SIGINT)
            dump.wait(timeout=10)
    print(f"states seen: {sorted(states)}; {err.strip().splitlines()[-1] if err.strip() else ''}")
    assert tcu.returncode == 0, err
    frames = list(read_log(dump_path))
    requests = [m for m in frames if m.arbitration_id == 0x7E1]
    responses = [m for m in frames if m.arbitration_id == 0x7E9]
    assert requests and responses
    # the contract's frame format, checked by can-utils: 8 bytes, ISO-TP padding 0xCC
    assert all(m.dlc == 8 for m in requests + responses)
    singles = [bytes(m.data) for m in responses if m.data[0] >> 4 == 0]
    assert all(d[1 + d[0] :] == b"\xcc" * (7 - d[0]) for d in singles)

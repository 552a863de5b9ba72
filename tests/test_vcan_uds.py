"""UDS end to end on a real SocketCAN vcan0: ``tcu --uds`` and ``plant-emulator --no-tester`` as processes in
lockstep, the ``udsoncan`` client over ``can-isotp`` (python-can socketcan) as the tester, candump recording.

Run through the sandbox where the kernel has no CAN:
    TCC_REQUIRE_VCAN=1 tools/vcan-sandbox -- .venv/bin/python -m pytest -q -m vcan tests/test_vcan_uds.py
They skip without vcan0, unless TCC_REQUIRE_VCAN=1 (CI), where a missing vcan0 is a failure.  Assertions
are functional (responses, states reached, DTCs, frame format); inside User-Mode Linux a real-time Python
TCU overruns (tests/test_vcan.py), so nothing here depends on control quality or timing.
"""

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import pytest

import plant_emulator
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


FAULT_AT = 8.0
"""Simulated s at which the emulator freezes the speed frames' alive counter (the scenario below)."""


def _tail(text, lines=30):
    return "\n".join(text.strip().splitlines()[-lines:])


def hold_with_frozen_counter(path):
    """The ``hold`` scenario, long, with the speed frames' alive counter frozen from :data:`FAULT_AT`: the
    TCU rejects them as REPEATED and the speed message times out (SENSOR_INVALID) while frames still
    arrive, so a lockstep TCU goes on ticking and answering through the fault."""
    scenario = json.loads((Path(plant_emulator.__file__).parent / "scenarios" / "hold.json").read_text())
    scenario.update(
        name="hold-frozen-counter",
        duration=FAULT_AT + 100.0,
        faults=[{"kind": "frozen_counter", "start": FAULT_AT, "end": FAULT_AT + 0.5}],
    )
    path.write_text(json.dumps(scenario))
    return path


def test_udsoncan_client_against_tcu_process_on_vcan0(contract, tmp_path):
    """The pair runs in lockstep: inside User-Mode Linux (one CPU) a real-time pair missed 24004 of 36501
    TCU ticks and 1092 speed frames arrived STALE, so the inputs never proved healthy for the 100 ms an
    engagement needs and the routine could not engage (CI failed so).  In lockstep every tick has its
    sample; the client's requests still come in wall time, answered in the TCU's next tick."""
    version = subprocess.run(
        [sys.executable, "-m", "tcu.cli", "--version"], capture_output=True, text=True, check=True
    ).stdout.split()[-1]
    scenario = hold_with_frozen_counter(tmp_path / "hold-frozen-counter.json")
    dump_path = tmp_path / "uds.log"
    err = emu_err = ""
    failure: BaseException | None = None
    states: set[str] = set()
    started_at = math.nan
    with dump_path.open("w") as fh:
        # 0x7E1 and 0x7E9 differ in bit 3 only: one candump filter takes both
        dump = subprocess.Popen(["candump", "-L", "vcan0,7E1:7F7"], stdout=fh)
        tcu = spawn("tcu.cli", "--mode", "lockstep", "--uds", "-v")
        # a lockstep TCU announces itself with TCU_STATUS until its first sample (start-up in UML takes seconds)
        wait_for_frame(contract.spec("TCU_STATUS").frame_id, timeout=120)
        emu = spawn(
            "plant_emulator.cli", "--mode", "lockstep", "--no-tester", "--no-truth", "--scenario", str(scenario), "-v"
        )
        # the TCU answers from its ticks: wait for the emulator's first sample
        wait_for_frame(contract.spec("SPEED_SENSORS").frame_id, timeout=120)
        bus = can.Bus(interface="socketcan", channel="vcan0")
        client = open_client(bus, version)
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
                started_at = read(client, 0x0100) / 1e3  # DID 0x0100: the TCU's time, ms
                assert started_at < FAULT_AT - 5, (
                    f"the routine started at {started_at:.1f} s simulated, too close to the fault at {FAULT_AT} s: "
                    "the lockstep ran faster than this test allows for"
                )

                def engaged():
                    client.tester_present()
                    state = read(client, 0x0104)
                    states.add(TccState(state).name)
                    return state in (TccState.ENGAGING, TccState.SLIP)

                assert wait_for(engaged, timeout=120), f"the routine did not engage the clutch: states {states}"
                # the frozen counter: the speed message times out, the TCU enters FAIL_SAFE, a DTC is set
                code = DTCS[Fault.SENSOR_INVALID][0]

                def confirmed():
                    client.tester_present()
                    return [d for d in client.get_dtc_by_status_mask(0x08).service_data.dtcs if d.id == code]

                assert wait_for(confirmed, timeout=300), "no confirmed U0100-87 after the speed frames froze"
                snapshots = client.get_dtc_snapshot_by_dtc_number(code, record_number=1).service_data.dtcs[0].snapshots
                assert {s.did for s in snapshots} == {0x0100, 0x0106, 0x0107, 0x0103, 0x0104}
                client.clear_dtc(0xFFFFFF)
                assert client.get_dtc_by_status_mask(0x08).service_data.dtcs == []
        except BaseException as error:  # re-raised below with what the nodes printed
            failure = error
        finally:
            bus.shutdown()
            # SIGTERM ends the lockstep emulator as Ctrl-C does; the TCU ends when its samples stop
            if emu.poll() is None:
                emu.send_signal(signal.SIGTERM)
            _out, emu_err = emu.communicate(timeout=120)
            _out, err = tcu.communicate(timeout=60)
            time.sleep(0.2)
            dump.send_signal(signal.SIGINT)
            dump.wait(timeout=10)
    if failure is not None:
        # inside the sandbox, what the nodes printed is what explains a failure
        raise AssertionError(
            f"{failure!r}\n--- tcu -v (tail) ---\n{_tail(err)}\n--- plant-emulator -v (tail) ---\n{_tail(emu_err)}"
        ) from failure
    print(
        f"states seen: {sorted(states)}; routine started at {started_at:.2f} s simulated;\n"
        f"{_tail(err, 1)}\n{_tail(emu_err, 1)}"
    )
    assert tcu.returncode == 0, err
    frames = list(read_log(dump_path))
    requests = [m for m in frames if m.arbitration_id == 0x7E1]
    responses = [m for m in frames if m.arbitration_id == 0x7E9]
    assert requests and responses
    # the contract's frame format, checked by can-utils: 8 bytes, ISO-TP padding 0xCC
    assert all(m.dlc == 8 for m in requests + responses)
    singles = [bytes(m.data) for m in responses if m.data[0] >> 4 == 0]
    assert all(d[1 + d[0] :] == b"\xcc" * (7 - d[0]) for d in singles)

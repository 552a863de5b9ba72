"""End to end: the ``udsoncan`` client over ``can-isotp`` against the running TCU on python-can's virtual bus.

The TCU (:class:`tcu.uds.DiagnosticTcu` on the real-time scheduler) and the plant emulator (real time, not
playing the tester) run in threads of this process; udsoncan and can-isotp are the independent client,
configured from ``tcu.uds``'s DID table.  Assertions are functional (responses, states reached, DTCs),
never wall-clock timing: the waits are generous bounds for a loaded machine.
"""

import struct
import threading
import time
import uuid

import can
import pytest

isotp = pytest.importorskip("isotp")
udsoncan = pytest.importorskip("udsoncan")

from udsoncan.client import Client  # noqa: E402
from udsoncan.connections import PythonIsoTpConnection  # noqa: E402
from udsoncan.exceptions import NegativeResponseException  # noqa: E402

from plant_emulator.scenario import load_scenario  # noqa: E402
from plant_emulator.service import EmulatorConfig, EmulatorCore  # noqa: E402
from tcc_shared.node.scheduler import RealtimeScheduler  # noqa: E402
from tcu.faults import Fault  # noqa: E402
from tcu.service import TccState, TcuConfig, TcuCore  # noqa: E402
from tcu.uds import DTCS, DiagnosticTcu, UdsConfig  # noqa: E402


class CalibrationCodec(udsoncan.DidCodec):
    """DID 0x0110: torque per Pa (float32, N·m/Pa), kiss pressure (float32, Pa), updates (uint16)."""

    def decode(self, payload):
        k, kiss, n = struct.unpack(">ffH", payload)
        return {"torque_per_pa": k, "kiss_pa": kiss, "updates": n}

    def encode(self, *args, **kwargs):
        raise NotImplementedError

    def __len__(self):
        return 10


def client_config(version="0.1.0"):
    """The udsoncan configuration a tester needs for the TCU (docs/contract.md section 7)."""
    return {
        "data_identifiers": {
            0x0100: ">I",  # TCU time, ms
            0x0101: ">h",  # measured slip, 0.1 RPM
            0x0102: ">H",  # slip target (RW, extended session), 0.1 RPM
            0x0103: ">H",  # clutch pressure command, 0.1 kPa
            0x0104: ">B",  # TCC state
            0x0105: ">h",  # estimated disturbance, 0.1 N·m
            0x0106: ">H",  # pump speed, 0.25 RPM
            0x0107: ">H",  # turbine speed, 0.25 RPM
            0x0108: ">B",  # active fault flags
            0x0109: ">H",  # slip target in force, 0.1 RPM
            0x0110: CalibrationCodec,
            0x0111: ">H",  # the slip loop's learned lag behind a target ramp, 0.1 ms
            0xF186: ">B",
            0xF195: udsoncan.AsciiCodec(len(version)),
        },
        "use_server_timing": False,  # P2 50 ms is the server's figure; this machine stalls (design.md section 4)
        "p2_timeout": 3.0,
        "request_timeout": 6.0,
    }


ISOTP_PARAMS = {
    "tx_padding": 0xCC,
    "tx_data_min_length": 8,  # the DBC's 8-byte frames
    "stmin": 0,
    "blocksize": 8,
    "rx_flowcontrol_timeout": 2000,
    "rx_consecutive_frame_timeout": 2000,
}


def open_client(bus, version="0.1.0"):
    addr = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=0x7E1, rxid=0x7E9)
    stack = isotp.CanStack(bus, address=addr, params=ISOTP_PARAMS)
    return Client(PythonIsoTpConnection(stack), config=client_config(version))


class Node(threading.Thread):
    """A node on its own virtual bus and real-time scheduler, in a thread."""

    def __init__(self, channel, node):
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.sched = RealtimeScheduler(self.bus, node)

    def run(self):
        self.sched.run()

    def stop(self):
        self.sched.stop.set()
        self.join(timeout=10)
        self.bus.shutdown()


def one(value):
    """udsoncan returns a struct-format DID as a tuple: its single value."""
    return value[0] if isinstance(value, tuple) and len(value) == 1 else value


def read(client, did):
    return one(client.read_data_by_identifier(did).service_data.values[did])


def wait_for(predicate, timeout=30.0, every=0.2):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    return predicate()


@pytest.fixture
def bench(contract):
    channel = f"uds-{uuid.uuid4().hex[:8]}"
    core = TcuCore(TcuConfig(), contract)
    tcu = Node(channel, DiagnosticTcu(core, UdsConfig(s3_timeout=30.0)))
    emu = Node(channel, EmulatorCore(EmulatorConfig(scenario=load_scenario("hold"), play_tester=False), contract))
    client_bus = can.Bus(interface="virtual", channel=channel)
    tcu.start()
    emu.start()
    client = open_client(client_bus)
    client.open()
    yield core, emu, client
    client.close()
    client_bus.shutdown()
    emu.stop()
    tcu.stop()


def test_udsoncan_session_reads_routine_dtc_and_clear(bench):
    core, emu, client = bench
    # default session: reads work, a write does not
    assert read(client, 0xF186) == 1
    assert read(client, 0xF195) == "0.1.0"
    with pytest.raises(NegativeResponseException) as exc:
        client.write_data_by_identifier(0x0102, 400)
    assert exc.value.response.code == 0x7F  # serviceNotSupportedInActiveSession
    client.set_config("data_identifiers", {**client.config["data_identifiers"], 0x1101: ">H"})  # not a TCU DID
    with pytest.raises(NegativeResponseException) as exc:
        client.read_data_by_identifier(0x1101)
    assert exc.value.response.code == 0x31

    client.change_session(3)
    client.tester_present()
    client.write_data_by_identifier(0x0102, 400)  # 40.0 RPM
    values = {
        k: one(v)
        for k, v in client.read_data_by_identifier([0x0102, 0x0110, 0x0106, 0x0111]).service_data.values.items()
    }
    assert values[0x0102] == 400 and values[0x0110]["kiss_pa"] > 0 and values[0x0106] / 4 > 1000
    assert values[0x0111] == round(core.controller.reference_lag * 1e4)
    assert client.start_routine(0x0301).positive

    def slipping():
        client.tester_present()
        return read(client, 0x0104) == TccState.SLIP

    assert wait_for(slipping), f"the TCU did not reach SLIP: state {core.state.name}, faults {core.faults!r}"
    result = client.get_routine_result(0x0301).service_data.routine_status_record
    assert result[0] == 1 and result[1] == TccState.SLIP
    assert read(client, 0x0109) == 400

    # the plant stops sending: sensor timeout -> FAIL_SAFE -> a DTC with its snapshot
    emu.stop()
    code = DTCS[Fault.SENSOR_INVALID][0]

    def dtcs():
        return client.get_dtc_by_status_mask(0x08).service_data.dtcs

    found = wait_for(dtcs, timeout=10)
    assert [d.id for d in found] == [code] and found[0].status.confirmed and found[0].status.test_failed
    snapshots = client.get_dtc_snapshot_by_dtc_number(code, record_number=1).service_data.dtcs[0].snapshots
    assert {s.record_number for s in snapshots} == {1}
    data = {s.did: one(s.data) for s in snapshots}
    assert set(data) == {0x0100, 0x0106, 0x0107, 0x0103, 0x0104}
    assert data[0x0104] == TccState.SLIP and data[0x0106] / 4 > 1000 and data[0x0103] > 0
    assert client.stop_routine(0x0301).positive
    client.clear_dtc(0xFFFFFF)
    assert client.get_dtc_by_status_mask(0x08).service_data.dtcs == []

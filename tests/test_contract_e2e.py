"""The CAN contract as a third party implements it: E2E CRC from an independent bitwise implementation,
the worked examples of docs/contract.md, and the DBC's declarations (fault bits, value tables, send types,
version)."""

import re
from importlib.metadata import version
from pathlib import Path

import can
import pytest

from tcc_shared.contract.codec import Classification, Contract, Receiver, Transmitter, e2e_p01_crc
from tcc_shared.errors import DbcError
from tcu.faults import FAULT_SIGNALS, Fault, faults_from_signals

CONTRACT_MD = Path(__file__).resolve().parent.parent / "docs" / "contract.md"


def crc8_bitwise(data: bytes, init: int = 0x00, xor_out: int = 0x00) -> int:
    """CRC-8, polynomial 0x1D, MSB first, written from the definition (no table, no library)."""
    crc = init
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ xor_out


def p01_crc_bitwise(data_id: int, payload: bytes) -> int:
    """E2E Profile 1 (data ID mode BOTH) as docs/contract.md states it."""
    return crc8_bitwise(bytes([data_id & 0xFF, data_id >> 8]) + payload[1:])


# (message, data ID, frame bytes as on the bus): the worked examples of docs/contract.md
WORKED = [
    ("SPEED_SENSORS", 0x10C8, "55337017D016"),
    ("TESTER_REQUEST", 0x1300, "E7109001"),
]


def test_bitwise_crc_is_the_textbook_j1850_with_its_own_parameters():
    assert crc8_bitwise(b"123456789", 0xFF, 0xFF) == 0x4B  # SAE J1850 check value


@pytest.mark.parametrize(("name", "data_id", "hexbytes"), WORKED)
def test_worked_example_independent_crc_and_the_tcu_accept_it(contract, name, data_id, hexbytes):
    frame = bytes.fromhex(hexbytes)
    assert contract.spec(name).data_id == data_id
    assert p01_crc_bitwise(data_id, frame) == frame[0]
    assert e2e_p01_crc(data_id, frame) == frame[0]
    # the textbook J1850 parameters (init 0xFF, xor-out 0xFF) give another CRC: that frame is rejected
    wrong = crc8_bitwise(bytes([data_id & 0xFF, data_id >> 8]) + frame[1:], 0xFF, 0xFF)
    assert wrong != frame[0]
    rx = Receiver(contract, "TCU")
    spec = contract.spec(name)
    ok = can.Message(arbitration_id=spec.frame_id, data=frame, is_extended_id=False)
    bad = can.Message(arbitration_id=spec.frame_id, data=bytes([wrong]) + frame[1:], is_extended_id=False)
    assert rx.receive(ok, 0.0) == Classification.OK
    assert rx.receive(bad, 0.001) == Classification.WRONG_CRC


def test_worked_examples_are_the_ones_in_docs_contract_md():
    text = CONTRACT_MD.read_text()
    for name, data_id, hexbytes in WORKED:
        assert hexbytes in text.replace(" ", "").upper(), name
        assert f"0x{data_id:04X}" in text, name


@pytest.mark.parametrize("seed", range(5))
def test_every_e2e_frame_the_codec_sends_matches_the_independent_crc(contract, seed):
    import random

    rnd = random.Random(seed)
    for spec in contract.by_id.values():
        if not spec.e2e:
            continue
        tx = Transmitter(contract, [spec.name])
        for _ in range(20):
            values = {s: rnd.uniform(lo, hi) for s, (lo, hi) in spec.ranges.items()}
            data = bytes(tx.frame(spec.name, values).data)
            assert p01_crc_bitwise(spec.data_id, data) == data[0], spec.name


def test_worked_example_frame_is_what_the_transmitter_builds(contract):
    tx = Transmitter(contract, ["SPEED_SENSORS", "TESTER_REQUEST"])
    values = {"PumpSpeed": 1500.0, "TurbineSpeed": 1460.0, "PumpSpeedValid": 1, "TurbineSpeedValid": 1}
    frames = [bytes(tx.frame("SPEED_SENSORS", values).data) for _ in range(4)]  # counters 0, 1, 2, 3
    assert frames[3].hex().upper() == "55337017D016"
    tester = tx.frame("TESTER_REQUEST", {"SlipControlEnable": 1, "SlipTargetRequest": 40.0})
    assert bytes(tester.data).hex().upper() == "E7109001"


def test_each_fault_flag_is_a_one_bit_signal_with_a_value_table(contract):
    status = contract.spec("TCU_STATUS").message
    for i, (flag, name) in enumerate(FAULT_SIGNALS.items()):
        sig = status.get_signal_by_name(name)
        start = 20 if flag is Fault.CLUTCH_OVERLOAD else 24 + i  # byte 3 was full: the ninth in the gap
        assert flag == 1 << i and sig.start == start and sig.length == 1, name
        assert dict(sig.choices) == {0: "INACTIVE", 1: "ACTIVE"}, name
        assert sig.comment
    assert "FaultFlags" not in [s.name for s in status.signals]


def test_status_frame_carries_the_fault_bits(contract):
    from tcu.service import TcuConfig, TcuCore

    core = TcuCore(TcuConfig(), contract)
    core.faults = Fault.SENSOR_INVALID | Fault.FOREIGN_COMMAND | Fault.OUTPUT_SATURATED
    data = bytes(core.status_frame(0.0).data)
    assert data[3] == int(core.faults)  # same bits as the former 8-bit field: byte 3
    decoded = contract.spec("TCU_STATUS").message.decode(data, decode_choices=False)
    assert faults_from_signals(decoded) == core.faults
    named = contract.spec("TCU_STATUS").message.decode(data)
    assert str(named["FaultForeignCommand"]) == "ACTIVE" and str(named["FaultBusError"]) == "INACTIVE"


def test_valid_and_enable_bits_have_value_tables(contract):
    seen = 0
    for spec in contract.by_id.values():
        for sig in spec.message.signals:
            if sig.name.endswith("Valid") or sig.name.endswith("Enable"):
                assert sig.length == 1 and sig.choices and set(sig.choices) == {0, 1}, sig.name
                seen += 1
    assert seen == 4


def test_every_message_declares_its_send_type_and_cycle_time(contract):
    for spec in contract.by_id.values():
        m = spec.message
        assert m.dbc is not None and "GenMsgSendType" in m.dbc.attributes, m.name
        if m.send_type == "spontaneous":  # the UDS request/response: event-driven, no cycle time
            assert m.name.startswith("UDS_") and not m.cycle_time, m.name
            continue
        assert m.send_type in ("cyclic", "cyclicAndSpontaneous", "cyclicIfActive"), m.name
        assert m.cycle_time and m.cycle_time > 0, m.name
    assert contract.spec("TESTER_REQUEST").cycle_time == pytest.approx(0.1)


def test_dbc_version_is_the_package_version(contract):
    assert contract.db.version == version("tcc-hil")


def test_dbc_crc_comments_state_the_computation(contract):
    for spec in contract.by_id.values():
        if spec.e2e:
            comment = spec.message.get_signal_by_name(spec.crc_signal).comment
            assert "0x1D" in comment and "start value 0x00" in comment and "no final XOR" in comment, spec.name
            assert f"1..{spec.length - 1}" in comment, spec.name


def test_e2e_timeout_cycles_zero_is_an_error_at_load(tmp_path):
    src = (Path(__file__).resolve().parent.parent / "tcc_shared" / "contract" / "dbc" / "tcc.dbc").read_text()
    bad = re.sub(r'BA_ "E2ETimeoutCycles" BO_ 200 \d+;', 'BA_ "E2ETimeoutCycles" BO_ 200 0;', src)
    assert bad != src
    p = tmp_path / "bad.dbc"
    p.write_text(bad)
    with pytest.raises(DbcError, match="SPEED_SENSORS: E2ETimeoutCycles must be at least 1"):
        Contract(p)


def test_license_is_mit():
    text = (Path(__file__).resolve().parent.parent / "LICENSE").read_text()
    assert text.startswith("MIT License") and "tcc-hil developers" in text

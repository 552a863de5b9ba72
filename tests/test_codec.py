import random
import shutil
import subprocess
import sys

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_shared.contract.codec import (
    Classification,
    Contract,
    Receiver,
    Transmitter,
    bus_load,
    crc8_sae_j1850,
    frame_bits,
)
from tcc_shared.errors import DbcError


def test_crc8_sae_j1850_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B


def test_every_message_has_cycle_time_comment_and_e2e_where_control_relevant(contract):
    for spec in contract.by_id.values():
        m = spec.message
        if m.send_type == "spontaneous":  # UDS over ISO-TP: raw bytes, no cycle, no E2E (tests/test_uds.py)
            assert spec.cycle_time == 0.0 and not m.signals and not spec.e2e and m.comment and "no E2E" in m.comment
            continue
        assert spec.cycle_time > 0 and m.comment
        assert all(s.comment for s in m.signals), m.name
        if "DEBUG" not in m.senders:
            assert spec.e2e, f"{m.name} is control relevant and must be E2E protected"


def test_production_bus_load_is_at_most_half_a_500k_bus(contract):
    load = bus_load(contract, 500_000)
    print(f"production bus load at 500 kbit/s, worst-case bit stuffing: {load * 100:.1f} %")
    assert load <= 0.50
    assert frame_bits(8) == 135  # 8-byte standard frame, worst-case stuffing


@pytest.mark.parametrize(
    "name",
    [
        "SPEED_SENSORS",
        "ENGINE_TORQUE",
        "TCC_COMMAND",
        "TCU_STATUS",
        "TCU_DIAG",
        "TESTER_REQUEST",
        "PLANT_TRUTH_SPEEDS",
        "PLANT_TRUTH_TORQUES",
    ],
)
@pytest.mark.parametrize("edge", ["min", "max"])
def test_round_trip_at_range_limits(contract, name, edge):
    spec = contract.spec(name)
    tx = Transmitter(contract, [name])
    values = {
        s: (lo if edge == "min" else hi)
        for s, (lo, hi) in spec.ranges.items()
        if s not in (spec.crc_signal, spec.counter_signal)
    }
    frame = tx.frame(name, values)
    decoded = spec.message.decode(frame.data, decode_choices=False)
    for sig, v in values.items():
        scale = spec.message.get_signal_by_name(sig).scale
        assert decoded[sig] == pytest.approx(v, abs=scale / 2 + 1e-9), sig
    assert tx.clamped == 0
    receivers = [n for n in ("TCU", "ECM", "TESTER") if spec.frame_id in contract.rx_ids(n)]
    for node in receivers:
        assert Receiver(contract, node).receive(frame, 0.0) == Classification.OK


def sensor_frames(contract, n, start=0):
    tx = Transmitter(contract, ["SPEED_SENSORS"])
    return [tx.frame("SPEED_SENSORS", {"PumpSpeed": 1500.0 + i, "TurbineSpeed": 1450.0}) for i in range(start + n)][
        start:
    ]


def test_single_bit_flip_is_always_wrong_crc(contract):
    rng = random.Random(1)
    frames = sensor_frames(contract, 15)
    rejected = 0
    for _ in range(10_000):
        f = rng.choice(frames)
        data = bytearray(f.data)
        bit = rng.randrange(len(data) * 8)
        data[bit // 8] ^= 1 << (bit % 8)
        rx = Receiver(contract, "TCU")
        msg = can.Message(arbitration_id=f.arbitration_id, data=bytes(data), is_extended_id=False)
        rejected += rx.receive(msg, 0.0) == Classification.WRONG_CRC
    assert rejected == 10_000


def test_counter_repeat_skip_and_wrap(contract):
    rx = Receiver(contract, "TCU")
    frames = sensor_frames(contract, 40)  # counters 0..14, 0..14, 0..9
    assert rx.receive(frames[0], 0.0) == Classification.OK
    assert rx.receive(frames[0], 0.001) == Classification.REPEATED
    assert rx.receive(frames[2], 0.002) == Classification.OK_SOME_LOST  # one lost
    assert rx.receive(frames[10], 0.003) == Classification.WRONG_SEQUENCE  # 7 lost
    # the next frame continues from 10: it was a gap, the receiver follows the sender
    assert rx.receive(frames[11], 0.004) == Classification.OK_SOME_LOST
    for i in range(12, 15):
        assert rx.receive(frames[i], 0.004) == Classification.OK
    assert rx.receive(frames[15], 0.005) == Classification.OK  # 14 -> 0 wrap
    # a replayed old frame is out of sequence, and the genuine stream after it is still OK
    assert rx.receive(frames[5], 0.006) == Classification.WRONG_SEQUENCE
    assert rx.receive(frames[16], 0.007) == Classification.OK
    assert frames[14].data[1] & 0x0F == 14 and frames[15].data[1] & 0x0F == 0


def test_validity_timeout_and_hysteresis(contract):
    rx = Receiver(contract, "TCU")
    st = rx.state("SPEED_SENSORS")
    frames = sensor_frames(contract, 10)
    t = 0.0
    for f in frames[:2]:
        rx.receive(f, t)
        t += 1e-3
    assert not st.valid  # needs 3 good frames
    rx.receive(frames[2], t)
    assert st.valid
    rx.update(t + st.spec.timeout * 0.9)
    assert st.valid
    rx.update(t + st.spec.timeout + 1e-3)
    assert not st.valid
    assert st.spec.timeout == pytest.approx(0.010)  # 10 cycles of 1 ms, from the DBC
    for i, f in enumerate(frames[3:6]):
        rx.receive(f, t + 0.02 + i * 1e-3)
    assert st.valid


def test_foreign_own_id_unknown_error_and_remote(contract):
    rx = Receiver(contract, "TCU")
    cmd = Transmitter(contract, ["TCC_COMMAND"]).frame("TCC_COMMAND", {"ClutchPressureCmd": 1500.0})
    assert rx.receive(cmd, 0) == Classification.FOREIGN_TX
    assert rx.receive(can.Message(arbitration_id=0x000, data=b"\0" * 8), 0) == Classification.UNKNOWN_ID
    assert rx.receive(can.Message(is_error_frame=True), 0) == Classification.ERROR_FRAME
    assert rx.receive(can.Message(arbitration_id=200, is_remote_frame=True, dlc=6), 0) == Classification.REMOTE_FRAME
    assert (
        rx.receive(can.Message(arbitration_id=200, data=b"\0" * 3, is_extended_id=False), 0)
        == Classification.WRONG_LENGTH
    )
    assert (
        rx.receive(can.Message(arbitration_id=200, data=b"\0" * 6, is_extended_id=True), 0) == Classification.UNKNOWN_ID
    )
    assert rx.rejected_total == 6


def test_out_of_range_value_with_valid_crc_is_rejected(contract):
    spec = contract.spec("SPEED_SENSORS")
    raw = bytearray(
        spec.message.encode(
            {
                "SPD_CRC": 0,
                "SPD_Counter": 0,
                "PumpSpeedValid": 1,
                "TurbineSpeedValid": 1,
                "PumpSpeed": 0,
                "TurbineSpeed": 0,
            },
            strict=False,
        )
    )
    raw[2], raw[3] = 0xFF, 0xFF  # 16383.75 RPM, above the DBC's 8000
    from e2e import p01

    p01.e2e_p01_protect(raw, spec.data_id, increment_counter=False)
    msg = can.Message(arbitration_id=spec.frame_id, data=bytes(raw), is_extended_id=False)
    assert Receiver(contract, "TCU").receive(msg, 0) == Classification.OUT_OF_RANGE


@settings(max_examples=3000, deadline=None)
@given(
    fid=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=8), ext=st.booleans(), err=st.booleans(), rtr=st.booleans()
)
def test_receiver_never_raises(contract, fid, data, ext, err, rtr):
    rx = Receiver(contract, "TCU")
    if not ext:
        fid &= 0x7FF
    msg = can.Message(
        arbitration_id=fid,
        data=data,
        is_extended_id=ext,
        is_error_frame=err,
        is_remote_frame=rtr and not err,
        dlc=len(data),
    )
    c = rx.receive(msg, 0.0)
    assert isinstance(c, Classification)
    assert sum(rx.counts.values()) == 1


def test_missing_or_broken_dbc_is_a_clear_error(tmp_path):
    with pytest.raises(DbcError, match="not found"):
        Contract(tmp_path / "nope.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc")
    with pytest.raises(DbcError, match="cannot parse"):
        Contract(bad)


def test_cantools_reads_our_candump_log_and_dumps_the_dbc(contract, tmp_path):
    cantools = shutil.which("cantools") or f"{sys.executable} -m cantools"
    log = tmp_path / "frames.log"
    writer = can.CanutilsLogWriter(str(log), channel="vcan0")
    for i, f in enumerate(sensor_frames(contract, 3)):
        f.timestamp = i * 1e-3
        writer.on_message_received(f)
    writer.stop()
    dbc = str(contract.path)
    out = subprocess.run(
        f"{cantools} decode {dbc}", shell=True, input=log.read_text(), capture_output=True, text=True, check=True
    ).stdout
    assert "SPEED_SENSORS" in out and "PumpSpeed: 1501.0 rpm" in out
    dump = subprocess.run(f"{cantools} dump {dbc}", shell=True, capture_output=True, text=True, check=True).stdout
    for spec in contract.by_id.values():
        assert spec.name in dump
    assert dump.count("Cycle time:") == len(contract.by_id)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_packed_layout_encodes_and_decodes_exactly_as_cantools(contract, data):
    """The int-packing codec against cantools itself: the same payload for the same values (within the
    DBC ranges), the same values for any payload."""
    spec = data.draw(st.sampled_from(sorted(contract.by_name.values(), key=lambda s: s.name)))
    assert spec.layout is not None  # every message of our DBC is Intel integers
    values = {}
    for sig in spec.message.signals:
        lo, hi = spec.ranges[sig.name]
        raw = data.draw(st.integers(round((lo - sig.offset) / sig.scale), round((hi - sig.offset) / sig.scale)))
        values[sig.name] = data.draw(
            st.sampled_from([raw * sig.scale + sig.offset, raw * sig.scale + sig.offset + 0.37 * sig.scale])
        )
    values = {k: min(max(v, spec.ranges[k][0]), spec.ranges[k][1]) for k, v in values.items()}
    assert spec.layout.encode(values) == bytes(spec.message.encode(values, scaling=True, strict=False))
    payload = data.draw(st.binary(min_size=spec.length, max_size=spec.length))
    ours = spec.layout.decode(payload)
    theirs = spec.message.decode(payload, decode_choices=False, scaling=True)
    assert ours == theirs and all(type(ours[k]) is type(theirs[k]) for k in ours)


def test_packed_layout_refuses_what_it_cannot_represent(tmp_path):
    from tcc_shared.contract.codec import PackedLayout

    big_endian = cantools.database.can.Message(
        frame_id=1,
        name="M",
        length=2,
        signals=[cantools.database.can.Signal("S", start=7, length=16, byte_order="big_endian")],
    )
    assert PackedLayout.of(big_endian) is None
    intel = cantools.database.can.Message(
        frame_id=2, name="N", length=1, signals=[cantools.database.can.Signal("S", start=0, length=4, is_signed=True)]
    )
    layout = PackedLayout.of(intel)
    assert layout is not None and layout.decode(b"\x0f") == {"S": -1}
    with pytest.raises(ValueError, match="does not fit"):
        layout.encode({"S": 8})


def test_the_repository_dbc_is_the_packaged_contract():
    """``dbc/tcc.dbc`` (what the README's cantools and SavvyCAN commands open) is the file the package ships
    and loads: one contract, two paths."""
    from pathlib import Path

    import cantools

    import tcc_shared.contract

    repo_dbc = Path(__file__).resolve().parents[1] / "dbc" / "tcc.dbc"
    packaged = Path(tcc_shared.contract.__file__).parent / "dbc" / "tcc.dbc"
    assert repo_dbc.is_file(), f"{repo_dbc} does not resolve"
    assert repo_dbc.read_bytes() == packaged.read_bytes()
    names = {m.name for m in cantools.database.load_file(str(repo_dbc)).messages}
    assert {"SPEED_SENSORS", "TCU_STATUS", "TCC_COMMAND"} <= names

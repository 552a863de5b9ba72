"""The trace inspector's fast paths against the straightforward ones, frame for frame: the byte-wise
CRC and stuff-bit count against the bit walk, and the candump reader against python-can's."""

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_tools.trace import _CandumpReader, frame_wire_bits, frame_wire_bits_reference

ATTRS = (
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
    "dlc",
    "channel",
    "is_error_frame",
)


@st.composite
def classic_frames(draw):
    ext = draw(st.booleans())
    fid = draw(st.integers(0, (1 << 29) - 1 if ext else 0x7FF))
    dlc = draw(st.integers(0, 8))
    remote = draw(st.booleans())
    byte = st.one_of(st.sampled_from([0x00, 0xFF, 0x55, 0xAA, 0x0F, 0xF0]), st.integers(0, 255))
    n = draw(st.integers(0, dlc))  # a payload shorter than its DLC too
    data = bytes(draw(st.lists(byte, min_size=n, max_size=n)))
    return can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=remote, dlc=dlc, data=data)


@settings(max_examples=3000, deadline=None)
@given(classic_frames())
def test_wire_bits_bytewise_equal_the_bit_walk(msg):
    assert frame_wire_bits(msg) == frame_wire_bits_reference(msg)


def test_wire_bits_runs_of_equal_bits():
    """Long runs across the header, the payload and the CRC: every stuff-table state is reached."""
    for fid in (0, 0x7FF, 0x555, 0x1F):
        for fill in (0x00, 0xFF, 0xF8, 0x07, 0x83):
            for dlc in range(9):
                for ext in (False, True):
                    m = can.Message(arbitration_id=fid, is_extended_id=ext, data=bytes([fill]) * dlc)
                    assert frame_wire_bits(m) == frame_wire_bits_reference(m)
    error = can.Message(is_error_frame=True)
    assert frame_wire_bits(error) == frame_wire_bits_reference(error) == 20


LINES = [
    "(1767225600.000000) vcan0 0D0#0B10C801 T",
    "(1767225600.000100) vcan0 300#4D00F401 R",
    "(1767225600.000200) vcan0 7F0#C43AE02E00000000 t",
    "(1767225600.000300) vcan0 7F0#C43AE02E00000000 r",
    "(1.0) vcan0 123#0011223344556677",
    "",
    "(1.5) vcan0 123#R",
    "(1.6) vcan0 123#R4",
    "(1.65) vcan0 123#r",
    "(1.7) can1 12345678##1AABB",
    "(1.75) can1 123##0",
    "(1.8) 0 20000080#0000000000000000",
    "(1.85) 0 20000001#00",
    "(1.9) vcan0 7FF#",
    "(2.0) vcan0 100#+1+2",
    "(2.1) vcan0 100#abcdef",
    "(2.2) 3 0A0#00FF",
    "(2.3) vcan0 00000123#DEADBEEF T",
]


def test_candump_reader_gives_python_cans_frames(tmp_path):
    path = tmp_path / "mixed.log"
    path.write_text("\n".join(LINES) + "\n")
    ref = list(can.CanutilsLogReader(str(path)))
    fast = list(_CandumpReader(str(path)))
    assert len(fast) == len(ref) == len([line for line in LINES if line])
    for a, b in zip(ref, fast, strict=True):
        for attr in ATTRS:
            va, vb = getattr(a, attr), getattr(b, attr)
            assert va == vb and type(va) is type(vb), (attr, a, b)
        assert a.data == b.data and type(a.data) is type(b.data)


def test_candump_reader_raises_where_python_can_does(tmp_path):
    import pytest

    from tcc_shared.errors import ConfigError
    from tcc_tools.trace import read_log

    path = tmp_path / "bad.log"
    path.write_text("(1.0) vcan0 123#0011\n(1.1) vcan0 12G#00\n")
    with pytest.raises(ConfigError, match="after 1 frames"):
        list(read_log(path))

"""The CAN contract, read from the DBC: one codec both nodes use.

Everything a frame needs -- ID, length, scaling, ranges, cycle time, start values, which bytes carry the
E2E CRC and alive counter, the 16-bit E2E data ID, the receive timeout -- comes from the DBC.  No ID,
factor or offset is written anywhere else.

E2E: AUTOSAR Profile 1 (data-ID mode BOTH), as implemented by the maintained ``autosar-e2e`` package:
CRC-8 with the SAE J1850 polynomial 0x1D, MSB first, over [data ID low byte, data ID high byte, payload
bytes 1..n-1] (the payload without the CRC byte 0), with an *effective start value 0x00 and no final XOR*
-- Profile 1 chains ``Crc_CalculateCRC8`` calls and XORs with 0xFF at each end, which cancels the
textbook J1850 init/xor-out 0xFF (check 0x4B; a CRC computed that way is WRONG_CRC here).  Worked example
and an independent bitwise implementation: ``docs/contract.md``, ``tests/test_contract_e2e.py``.  A 4-bit
alive counter 0..14 in the low nibble of byte 1.  A message is
E2E protected when the DBC gives it an ``E2EDataId`` attribute; the codec then requires the signals
``*_CRC`` at bits 0..7 and ``*_Counter`` at bits 8..11 (checked at load).

Receive side: :meth:`Receiver.receive` classifies every frame, never raises, takes the timestamp from the
caller and keeps per-message validity with a timeout of ``E2ETimeoutCycles x GenMsgCycleTime`` and
hysteresis (``invalid_after`` bad frames in a row -> invalid, ``valid_after`` good frames -> valid).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import can
import cantools
import cantools.database
from e2e import crc as e2e_crc
from e2e import p01

from tcu.errors import DbcError

COUNTER_MODULO = 15  # Profile 1 alive counter runs 0..14


def packaged_dbc_path() -> Path:
    """Path of the DBC shipped with the package."""
    return Path(str(resources.files("tcu") / "dbc" / "tcc.dbc"))


def crc8_sae_j1850(data: bytes) -> int:
    """Textbook CRC-8 SAE J1850 (0x1D, init 0xFF, xor-out 0xFF) of ``data`` -- AUTOSAR
    ``Crc_CalculateCRC8``.  Not the value an E2E frame carries: see :func:`e2e_p01_crc`."""
    return int(e2e_crc.calculate_crc8(bytes(data)))


def e2e_p01_crc(data_id: int, payload: bytes | bytearray) -> int:
    """The CRC byte an E2E Profile 1 frame carries (data-ID mode BOTH), as ``autosar-e2e`` computes it:
    CRC-8 poly 0x1D, start 0x00, no final XOR over ``[data_id & 0xFF, data_id >> 8, *payload[1:]]``."""
    buf = bytearray(payload)
    p01.e2e_p01_protect(buf, data_id, increment_counter=False)
    return buf[0]


class Classification(enum.IntEnum):
    """What the receiver made of one frame.  The first three are accepted."""

    OK = 0
    OK_SOME_LOST = 1
    REPEATED = 2
    WRONG_SEQUENCE = 3
    WRONG_CRC = 4
    WRONG_LENGTH = 5
    OUT_OF_RANGE = 6
    UNKNOWN_ID = 7
    ERROR_FRAME = 8
    REMOTE_FRAME = 9
    FOREIGN_TX = 10
    """A frame carrying one of this node's own transmit IDs: somebody else sends it (forgery)."""
    NOT_SUBSCRIBED = 11
    """Known in the DBC but not addressed to this node (e.g. debug truth at the TCU): ignored, valid."""

    @property
    def accepted(self) -> bool:
        return self in (Classification.OK, Classification.OK_SOME_LOST)

    @property
    def rejected(self) -> bool:
        return self not in (Classification.OK, Classification.OK_SOME_LOST, Classification.NOT_SUBSCRIBED)


class FramePayload(bytearray):
    """A frame's data bytes.  python-can's virtual bus deep-copies every frame once per receiver, and
    ``copy.deepcopy`` of a plain bytearray goes through ``__reduce_ex__`` -- the largest single cost of a
    lockstep run in the profile; this one copies itself directly.  Otherwise a plain bytearray."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any]) -> FramePayload:
        return FramePayload(self)


class PackedLayout:
    """A message's signals packed into one Python int: what cantools does through bitstruct, without its
    per-call dictionaries and format objects (encode 1.8x, decode 1.7x faster on an 8-byte frame,
    measured by ``tools/bench.py``).  Scaling is cantools' own conversion object per signal, so values and rounding
    are identical (``tests/test_codec.py`` compares both on random payloads); only the bit packing is
    here.  Built for messages whose signals are all little-endian (Intel) integers and not multiplexed;
    :meth:`of` returns None for any other message, which then goes through cantools."""

    __slots__ = ("fields", "length")

    def __init__(self, fields: tuple[tuple[str, int, int, int, Any], ...], length: int) -> None:
        self.fields = fields  # (name, start bit, mask, sign bit or 0, cantools conversion)
        self.length = length

    @classmethod
    def of(cls, message: Any) -> PackedLayout | None:
        if message.is_multiplexed():
            return None
        fields = []
        for sig in message.signals:
            if sig.byte_order != "little_endian" or sig.conversion.is_float:
                return None
            sign = 1 << (sig.length - 1) if sig.is_signed else 0
            fields.append((sig.name, sig.start, (1 << sig.length) - 1, sign, sig.conversion))
        return cls(tuple(fields), message.length)

    def encode(self, values: dict[str, float]) -> bytes:
        """Physical values -> payload; ValueError when a raw value does not fit its bits (as cantools)."""
        word = 0
        for name, start, mask, sign, conv in self.fields:
            raw = conv.numeric_scaled_to_raw(values[name])
            if not (-sign <= raw <= (mask >> 1 if sign else mask)):
                raise ValueError(f"signal {name}: raw value {raw} does not fit")
            word |= (raw & mask) << start
        return word.to_bytes(self.length, "little")

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """Payload (exactly ``length`` bytes) -> physical values, choices not decoded."""
        word = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, sign, conv in self.fields:
            raw = (word >> start) & mask
            if raw & sign:
                raw -= mask + 1
            out[name] = conv.raw_to_scaled(raw, False)
        return out


@dataclass
class MessageSpec:
    """Everything the codec derived from the DBC for one message."""

    message: Any  # cantools Message
    frame_id: int
    name: str
    length: int
    cycle_time: float  # s
    data_id: int | None
    crc_signal: str | None
    counter_signal: str | None
    timeout_cycles: int
    ranges: dict[str, tuple[float, float]]
    start_values: dict[str, float]
    layout: PackedLayout | None = None

    def encode(self, values: dict[str, float]) -> bytes:
        """Physical values (every signal given) -> payload; raises on values that do not fit."""
        if self.layout is not None:
            return self.layout.encode(values)
        return bytes(self.message.encode(values, scaling=True, strict=False))

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """Payload of exactly ``length`` bytes -> physical values (choices as numbers); raises if shorter."""
        if self.layout is not None:
            if len(data) != self.length:
                raise ValueError(f"{self.name}: {len(data)} bytes, not {self.length}")
            return self.layout.decode(data)
        return dict(self.message.decode(bytes(data), decode_choices=False, scaling=True))

    @property
    def e2e(self) -> bool:
        return self.data_id is not None

    @property
    def timeout(self) -> float:
        return self.timeout_cycles * self.cycle_time


def _attr(message: Any, name: str) -> Any:
    attrs = message.dbc.attributes if message.dbc is not None else {}
    if name in attrs:
        return attrs[name].value
    definition = message.dbc.attribute_definitions.get(name) if message.dbc is not None else None
    return definition.default_value if definition is not None else None


class Contract:
    """The parsed DBC: message specs by name and by ID, nodes, bus parameters."""

    def __init__(self, path: str | Path | None = None) -> None:
        path = Path(path) if path is not None else packaged_dbc_path()
        try:
            self.db = cantools.database.load_file(str(path), strict=True)
        except FileNotFoundError as exc:
            raise DbcError(f"DBC file not found: {path}") from exc
        except OSError as exc:
            raise DbcError(f"cannot read DBC file {path}: {exc.strerror or exc}") from exc
        except Exception as exc:  # cantools raises many parser exception types
            raise DbcError(f"cannot parse DBC file {path}: {exc}") from exc
        if not isinstance(self.db, cantools.database.can.Database):
            raise DbcError(f"{path} is not a CAN database")
        self.path = path
        self.by_id: dict[int, MessageSpec] = {}
        self.by_name: dict[str, MessageSpec] = {}
        for m in self.db.messages:
            spec = self._spec(m)
            self.by_id[spec.frame_id] = spec
            self.by_name[spec.name] = spec
        bus_attrs = self.db.dbc.attributes if self.db.dbc is not None else {}
        self.bitrate = int(bus_attrs["Baudrate"].value) if "Baudrate" in bus_attrs else 500_000

    @staticmethod
    def _spec(m: Any) -> MessageSpec:
        if not m.cycle_time:
            raise DbcError(f"message {m.name} has no GenMsgCycleTime")
        data_id = _attr(m, "E2EDataId")
        data_id = int(data_id) if data_id else None
        crc_sig = next((s.name for s in m.signals if s.name.endswith("_CRC")), None)
        ctr_sig = next((s.name for s in m.signals if s.name.endswith("_Counter")), None)
        if data_id is not None:
            if crc_sig is None or ctr_sig is None:
                raise DbcError(f"E2E message {m.name} needs *_CRC and *_Counter signals")
            c, k = m.get_signal_by_name(crc_sig), m.get_signal_by_name(ctr_sig)
            if (c.start, c.length, k.start, k.length) != (0, 8, 8, 4) or c.byte_order != "little_endian":
                raise DbcError(f"E2E message {m.name}: CRC must be bits 0..7 and counter bits 8..11 (profile 1)")
        ranges = {}
        starts = {}
        for s in m.signals:
            lo = s.minimum if s.minimum is not None else -math.inf
            hi = s.maximum if s.maximum is not None else math.inf
            ranges[s.name] = (float(lo), float(hi))
            raw0 = s.raw_initial if s.raw_initial is not None else 0
            starts[s.name] = float(raw0 * s.scale + s.offset)
        cycles = _attr(m, "E2ETimeoutCycles")
        timeout_cycles = 10 if cycles is None else int(cycles)  # 10: no attribute definition at all
        if timeout_cycles < 1:
            raise DbcError(
                f"message {m.name}: E2ETimeoutCycles must be at least 1 (the receive timeout is E2ETimeoutCycles x "
                f"GenMsgCycleTime), got {cycles}"
            )
        return MessageSpec(
            message=m,
            frame_id=m.frame_id,
            name=m.name,
            length=m.length,
            cycle_time=m.cycle_time / 1000.0,
            data_id=data_id,
            crc_signal=crc_sig,
            counter_signal=ctr_sig,
            timeout_cycles=timeout_cycles,
            ranges=ranges,
            start_values=starts,
            layout=PackedLayout.of(m),
        )

    def spec(self, name: str) -> MessageSpec:
        """The spec of message ``name``; :class:`DbcError` if the DBC lacks it."""
        try:
            return self.by_name[name]
        except KeyError:
            raise DbcError(f"DBC {self.path} defines no message {name!r}") from None

    def rx_ids(self, node: str) -> set[int]:
        return {s.frame_id for s in self.by_id.values() if node in s.message.receivers}

    def tx_ids(self, node: str) -> set[int]:
        return {s.frame_id for s in self.by_id.values() if node in s.message.senders}


# -- transmit ----------------------------------------------------------------------------------------


class Transmitter:
    """Builds frames from the DBC with alive counter and CRC filled in.  Never raises in :meth:`frame`:
    values are clamped into the DBC range (non-finite values become the start value) and counted."""

    def __init__(self, contract: Contract, names: Iterable[str]) -> None:
        self.contract = contract
        self.specs = {n: contract.spec(n) for n in names}
        self._signals = {
            n: tuple((sig, lo, hi, spec.start_values[sig]) for sig, (lo, hi) in spec.ranges.items())
            for n, spec in self.specs.items()
        }
        self._counters = dict.fromkeys(self.specs, COUNTER_MODULO - 1)  # first frame carries 0
        self.clamped = 0
        self.encode_errors = 0

    def reset(self) -> None:
        for n in self._counters:
            self._counters[n] = COUNTER_MODULO - 1

    def payload(self, name: str, values: dict[str, float]) -> bytes:
        """Encode ``values`` (physical units) of message ``name``; counter and CRC filled in."""
        spec = self.specs[name]
        data: dict[str, float] = {}
        get = values.get
        for sig, lo, hi, start in self._signals[name]:
            v = get(sig, start)
            if not lo <= v <= hi:  # also catches NaN
                v = start if v != v or v in (math.inf, -math.inf) else (lo if v < lo else hi)
                self.clamped += 1
            data[sig] = v
        if spec.e2e:
            counter = (self._counters[name] + 1) % COUNTER_MODULO
            self._counters[name] = counter
            data[spec.counter_signal] = counter  # type: ignore[index]
            data[spec.crc_signal] = 0  # type: ignore[index]
        try:
            raw = bytearray(spec.encode(data))
        except Exception:
            self.encode_errors += 1
            raw = bytearray(spec.length)
        if spec.e2e:
            p01.e2e_p01_protect(raw, spec.data_id or 0, increment_counter=False)
        return bytes(raw)

    def frame(self, name: str, values: dict[str, float], timestamp: float = 0.0) -> can.Message:
        spec = self.specs[name]
        return can.Message(
            arbitration_id=spec.frame_id,
            data=FramePayload(self.payload(name, values)),
            is_extended_id=False,
            timestamp=timestamp,
            dlc=spec.length,
        )


# -- receive -----------------------------------------------------------------------------------------


@dataclass
class RxState:
    """Per-message receive state."""

    spec: MessageSpec
    last_counter: int | None = None
    candidate: int | None = None
    """Counter of the last WRONG_SEQUENCE frame: the next frame decides if it was a gap or a stray."""
    last_ok_time: float = -math.inf
    valid: bool = False
    bad_in_row: int = 0
    good_in_row: int = 0
    values: dict[str, float] = field(default_factory=dict)
    fresh: bool = False
    """A new accepted frame arrived since the consumer last cleared this flag."""


@dataclass(frozen=True)
class ValidityPolicy:
    """Hysteresis of per-message validity: ``invalid_after`` bad in a row, ``valid_after`` good in a row.

    Defaults follow opendbc (invalid after 5 counter faults) with a 3-frame re-validation.  ``max_lost``:
    counter jumps of up to this many lost frames are OK_SOME_LOST, larger ones WRONG_SEQUENCE
    (AUTOSAR Profile 1 MaxDeltaCounter = max_lost + 1).
    """

    invalid_after: int = 5
    valid_after: int = 3
    max_lost: int = 2


class Receiver:
    """Classifies received frames for one node and keeps per-message validity.

    Never raises on a frame.  ``counts`` holds how many frames got each classification.
    """

    def __init__(self, contract: Contract, node: str | None, policy: ValidityPolicy | None = None) -> None:
        """``node=None`` is a bus monitor: it checks every message of the DBC and sends nothing."""
        self.contract = contract
        self.node = node
        self.policy = policy or ValidityPolicy()
        ids = set(contract.by_id) if node is None else contract.rx_ids(node)
        self.rx: dict[int, RxState] = {fid: RxState(contract.by_id[fid]) for fid in ids}
        self.own_tx = set() if node is None else contract.tx_ids(node)
        self.counts: dict[Classification, int] = dict.fromkeys(Classification, 0)

    def reset(self) -> None:
        for st in self.rx.values():
            st.last_counter = None
            st.candidate = None
            st.last_ok_time = -math.inf
            st.valid = False
            st.bad_in_row = st.good_in_row = 0
            st.values = {}
            st.fresh = False
        self.counts = dict.fromkeys(Classification, 0)

    @property
    def rejected_total(self) -> int:
        return sum(n for c, n in self.counts.items() if c.rejected)

    def state(self, name: str) -> RxState:
        spec = self.contract.spec(name)
        return self.rx[spec.frame_id]

    def receive(self, msg: can.Message, now: float) -> Classification:
        """Classify ``msg`` received at ``now`` (s, caller's clock) and update validity."""
        try:
            c = self._classify(msg, now)
        except Exception:  # defensive: a codec bug must not take the loop down
            c = Classification.WRONG_LENGTH
        self.counts[c] += 1
        return c

    def _classify(self, msg: can.Message, now: float) -> Classification:
        if msg.is_error_frame:
            return Classification.ERROR_FRAME
        if msg.is_remote_frame:
            return Classification.REMOTE_FRAME
        fid = msg.arbitration_id
        if msg.is_extended_id or fid not in self.contract.by_id:
            return Classification.UNKNOWN_ID
        if fid in self.own_tx:
            return Classification.FOREIGN_TX
        st = self.rx.get(fid)
        if st is None:
            return Classification.NOT_SUBSCRIBED
        spec = st.spec
        data = msg.data
        if len(data) != spec.length or msg.dlc != spec.length:
            return self._bad(st, Classification.WRONG_LENGTH)
        if spec.data_id is not None and not p01.e2e_p01_check(bytearray(data), spec.data_id):
            return self._bad(st, Classification.WRONG_CRC)
        try:
            values = spec.decode(data)
        except Exception:
            return self._bad(st, Classification.WRONG_LENGTH)
        for sig, (lo, hi) in spec.ranges.items():
            v = values[sig]
            if not (lo <= v <= hi):
                return self._bad(st, Classification.OUT_OF_RANGE)
        result = Classification.OK
        if spec.counter_signal is not None:
            counter = int(values[spec.counter_signal])
            last = st.last_counter
            if last is not None:
                delta = (counter - last) % COUNTER_MODULO
                if delta == 0:
                    return self._bad(st, Classification.REPEATED)
                ok_step = 1 <= delta <= self.policy.max_lost + 1
                cand = st.candidate
                if (
                    not ok_step
                    and cand is not None
                    and 1 <= (counter - cand) % COUNTER_MODULO <= self.policy.max_lost + 1
                ):
                    # the out-of-sequence frame before this one was the sender's real sequence after a
                    # gap (burst loss): follow it
                    ok_step, delta = True, 2
                if not ok_step:
                    # a replayed or stray frame must not move the reference: remember it as a candidate
                    st.candidate = counter
                    return self._bad(st, Classification.WRONG_SEQUENCE)
                st.candidate = None
                if delta > 1:
                    result = Classification.OK_SOME_LOST
            st.last_counter = counter
        st.values = values
        st.fresh = True
        st.last_ok_time = now
        st.bad_in_row = 0
        st.good_in_row += 1
        if not st.valid and st.good_in_row >= self.policy.valid_after:
            st.valid = True
        return result

    def _bad(self, st: RxState, c: Classification) -> Classification:
        st.good_in_row = 0
        st.bad_in_row += 1
        if st.bad_in_row >= self.policy.invalid_after:
            st.valid = False
        return c

    def update(self, now: float) -> None:
        """Apply receive timeouts at ``now``: a message silent for its timeout turns invalid."""
        for st in self.rx.values():
            if st.valid and now - st.last_ok_time > st.spec.timeout + 1e-9:
                st.valid = False
                st.good_in_row = 0


# -- bus load ----------------------------------------------------------------------------------------


def frame_bits(length: int, extended: bool = False, stuffing: str = "worst") -> float:
    """Bits of one classic CAN data frame on the wire (interframe space included).

    ``stuffing="worst"``: the worst-case stuff bits of Davis et al. (2007), ``floor((g + 8n - 1)/4)``
    with ``g = 34`` stuffable header bits (54 extended); ``"none"``: no stuffing.  Fixed bits: 47 (67).
    """
    g, fixed = (54, 67) if extended else (34, 47)
    stuff = math.floor((g + 8 * length - 1) / 4) if stuffing == "worst" else 0
    return fixed + 8 * length + stuff


def bus_load(contract: Contract, bitrate: float | None = None, exclude_senders: Iterable[str] = ("DEBUG",)) -> float:
    """Fraction of the bus the DBC's periodic messages occupy (worst-case stuffing)."""
    bitrate = bitrate or contract.bitrate
    excluded = set(exclude_senders)
    total = 0.0
    for spec in contract.by_id.values():
        if excluded & set(spec.message.senders):
            continue
        total += frame_bits(spec.length) / spec.cycle_time
    return total / bitrate

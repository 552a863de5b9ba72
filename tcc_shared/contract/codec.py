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
caller and keeps per-message validity over a window of ``E2ETimeoutCycles x GenMsgCycleTime``: valid once
``valid_after`` frames were accepted within one window, invalid when none was for a whole window.  Rejected
frames are counted but do not count against the message: anyone on the bus can send a bad frame on any ID,
and a bad frame after each good one must not starve the genuine sender.  Instead, more rejected frames on
an ID within a window than its sender can send (``flood_factor`` x the cycles of the window) flag a flood
on that ID.  Optionally (a time base set by the real-time scheduler), frames older than their timeout when
they reach the receiver -- queued during a stall -- are STALE; the first fresh frame after them starts a
new alive-counter reference (the sender counted on through the stall).

SecOC (``tcc_shared.contract.secoc``): a message whose DBC ``SecOCKeyId`` is set carries freshness and a truncated CMAC
after its payload when the nodes are given keys; the frame is then ``SecOCFrameLength`` bytes long, CAN
FD above 8 bytes.  Without keys the frame is the DBC payload alone.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import can
import cantools
import cantools.database
from cantools.database import conversion as cantools_conversion
from e2e import crc as e2e_crc
from e2e import p01

from tcc_shared.contract import secoc as secoc_mod
from tcc_shared.errors import ConfigError, DbcError

COUNTER_MODULO = 15  # Profile 1 alive counter runs 0..14


def packaged_dbc_path() -> Path:
    """Path of the DBC shipped with the package."""
    return Path(str(resources.files("tcc_shared.contract") / "dbc" / "tcc.dbc"))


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
    STALE = 12
    """Older than its receive timeout when it reached the receiver (queued during a stall)."""
    WRONG_MAC = 13
    """SecOC: the MAC does not verify with any freshness value above the last accepted (forged or replayed)."""
    WRONG_FORMAT = 14
    """CAN FD frame where the contract has a classic one, or the reverse."""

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
    per-call dictionaries and format objects.  Scaling follows cantools' own conversion object per
    signal, so values and rounding are identical (``tests/test_codec.py`` compares both on random
    payloads); only the bit packing is here.  Built for messages whose signals are all little-endian
    (Intel) integers and not multiplexed; :meth:`of` returns None for any other message, which then goes
    through cantools.

    :meth:`encode` and :meth:`decode` walk the fields; :attr:`pack` and :attr:`unpack` do the same for
    this one message as straight-line code generated once from the fields (:func:`_generate`): each
    signal's shift, mask, sign and scaling written out, the scaling of cantools' linear and identity
    conversions inlined with the same operations in the same order (other conversions are called).
    The codec uses the generated pair; both pairs give the same bytes and values
    (``tests/test_kernels.py`` against cantools)."""

    __slots__ = ("fields", "length", "pack", "unpack")

    def __init__(self, fields: tuple[tuple[str, int, int, int, Any], ...], length: int) -> None:
        self.fields = fields  # (name, start bit, mask, sign bit or 0, cantools conversion)
        self.length = length
        self.pack, self.unpack = _generate(fields, length)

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

    def reader(self, names: Iterable[str]) -> Any:
        """``read(data) -> tuple``: the physical values of the signals ``names`` (in that order) from a
        payload of exactly ``length`` bytes, the same expressions as :attr:`unpack` for only those fields
        (for a consumer that wants a few signals of a frame, such as the recorder)."""
        return _generate_reader(self.fields, tuple(names))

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


def _numeric(conv: Any) -> Any:
    """The conversion that does a signal's numeric scaling: a value table's inner one (cantools'
    ``NamedSignalConversion`` delegates numbers to it), else the conversion itself."""
    if type(conv) is cantools_conversion.NamedSignalConversion:
        return getattr(conv, "_conversion", conv)
    return conv


def _raw_lines(i: int, conv: Any, ns: dict[str, Any]) -> tuple[list[str], str]:
    """Source lines turning ``v`` (physical) into ``raw`` for field ``i``, and the expression turning
    ``r{i}`` (raw) into the physical value: cantools' ``numeric_scaled_to_raw`` / ``raw_to_scaled`` of
    its identity, linear and integer-linear conversions, the same operations in the same order; any
    other conversion object is called."""
    num = _numeric(conv)
    kind = type(num)
    ns[f"_c{i}"] = conv
    ns[f"_sc{i}"], ns[f"_off{i}"] = getattr(num, "scale", 1), getattr(num, "offset", 0)
    if kind is cantools_conversion.IdentityConversion and not num.is_float:
        return ["    raw = round(v)"], f"r{i}"
    if kind is cantools_conversion.LinearConversion and not num.is_float:
        return [f"    raw = round((v - _off{i}) / _sc{i})"], f"r{i} * _sc{i} + _off{i}"
    if kind is cantools_conversion.LinearIntegerConversion:
        lines = [
            f"    raw = v - _off{i}",
            f"    q, rem = divmod(raw, _sc{i})",
            f"    raw = round(q if rem == 0 else raw / _sc{i})",
        ]
        return lines, f"r{i} * _sc{i} + _off{i}"
    return [f"    raw = _c{i}.numeric_scaled_to_raw(v)"], f"_c{i}.raw_to_scaled(r{i}, False)"


def _pack_lines(fields: tuple[tuple[str, int, int, int, Any], ...], ns: dict[str, Any], value: Any) -> list[str]:
    """Source lines packing every field into ``word``; ``value(i)`` is the expression of field ``i``'s
    physical value."""
    ns["_ValueError"] = ValueError
    lines = ["    word = 0"]
    for i, (name, start, mask, sign, conv) in enumerate(fields):
        ns[f"_n{i}"] = name
        raw, _ = _raw_lines(i, conv, ns)
        hi = mask >> 1 if sign else mask
        lines += [
            f"    v = {value(i)}",
            *raw,
            f"    if not ({-sign} <= raw <= {hi}):",
            f"        raise _ValueError(f'signal {{_n{i}}}: raw value {{raw}} does not fit')",
            f"    word |= (raw & {mask}) << {start}",
        ]
    return lines


def _compile(lines: list[str], ns: dict[str, Any], name: str) -> Any:
    exec("\n".join(lines) + "\n", ns)  # source generated from the DBC's fields, nothing else
    return ns[name]


def _generate(fields: tuple[tuple[str, int, int, int, Any], ...], length: int) -> tuple[Any, Any]:
    """``(pack, unpack)`` for one message: :meth:`PackedLayout.encode` / :meth:`PackedLayout.decode`
    written out for these fields (:func:`_raw_lines`) and compiled once."""
    ns: dict[str, Any] = {}
    enc = ["def pack(values):", *_pack_lines(fields, ns, lambda i: f"values[_n{i}]")]
    enc.append(f"    return word.to_bytes({length}, 'little')")
    dec = ["def unpack(data):", "    word = int.from_bytes(data, 'little')"]
    items = []
    for i, (_name, start, mask, sign, conv) in enumerate(fields):
        _, scaled = _raw_lines(i, conv, ns)
        dec.append(f"    r{i} = (word >> {start}) & {mask}")
        if sign:
            dec += [f"    if r{i} & {sign}:", f"        r{i} -= {mask + 1}"]
        items.append(f"_n{i}: {scaled}")
    dec.append("    return {" + ", ".join(items) + "}")
    return _compile(enc, ns, "pack"), _compile(dec, ns, "unpack")


def _generate_reader(fields: tuple[tuple[str, int, int, int, Any], ...], names: tuple[str, ...]) -> Any:
    """``read(data) -> tuple`` of the physical values of ``names``: :func:`_generate`'s unpack for those
    fields only, compiled once."""
    ns: dict[str, Any] = {}
    index = {f[0]: i for i, f in enumerate(fields)}
    lines = ["def read(data):", "    word = int.from_bytes(data, 'little')"]
    items = []
    for name in names:
        i = index[name]
        _name, start, mask, sign, conv = fields[i]
        _, scaled = _raw_lines(i, conv, ns)
        lines.append(f"    r{i} = (word >> {start}) & {mask}")
        if sign:
            lines += [f"    if r{i} & {sign}:", f"        r{i} -= {mask + 1}"]
        items.append(scaled)
    lines.append("    return (" + "".join(f"{x}, " for x in items) + ")")
    return _compile(lines, ns, "read")


def _generate_build(spec: MessageSpec, tx: Transmitter) -> Any:
    """``build(values, counter) -> bytes`` for one message of ``tx``: what :meth:`Transmitter.payload`
    does before the CRC -- every signal clamped into its DBC range (a non-finite value to its start
    value, each clamp counted on ``tx.clamped``), the alive counter and a zero CRC put in (E2E), then
    packed -- as straight-line code compiled once."""
    assert spec.layout is not None
    fields = spec.layout.fields
    ns: dict[str, Any] = {"_inf": math.inf, "_ninf": -math.inf, "_tx": tx}
    lines = ["def build(values, counter):", "    get = values.get"]
    for i, (name, _start, _mask, _sign, _conv) in enumerate(fields):
        lo, hi = spec.ranges[name]
        ns[f"_n{i}"], ns[f"_lo{i}"], ns[f"_hi{i}"], ns[f"_s{i}"] = name, lo, hi, spec.start_values[name]
        lines += [
            f"    x{i} = get(_n{i}, _s{i})",
            f"    if not _lo{i} <= x{i} <= _hi{i}:  # also NaN",
            f"        x{i} = _s{i} if x{i} != x{i} or x{i} in (_inf, _ninf) else (_lo{i} if x{i} < _lo{i} else _hi{i})",
            "        _tx.clamped += 1",
        ]
    if spec.e2e:
        for i, f in enumerate(fields):
            if f[0] == spec.counter_signal:
                lines.append(f"    x{i} = counter")
            elif f[0] == spec.crc_signal:
                lines.append(f"    x{i} = 0")
    lines += _pack_lines(fields, ns, lambda i: f"x{i}")
    lines.append(f"    return word.to_bytes({spec.layout.length}, 'little')")
    return _compile(lines, ns, "build")


def _generate_range_check(spec: MessageSpec) -> Any:
    """``in_range(values) -> bool`` for one message: every signal of the decoded ``values`` within its DBC
    range (NaN is not), tested in the DBC's signal order as one straight-line expression compiled once;
    a missing signal raises KeyError."""
    ns: dict[str, Any] = {}
    terms = []
    for i, (name, (lo, hi)) in enumerate(spec.ranges.items()):
        ns[f"_n{i}"], ns[f"_lo{i}"], ns[f"_hi{i}"] = name, lo, hi
        terms.append(f"_lo{i} <= values[_n{i}] <= _hi{i}")
    return _compile(["def in_range(values):", f"    return {' and '.join(terms) or 'True'}"], ns, "in_range")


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
    secoc_key_id: int | None = None
    """SecOC key ID (DBC ``SecOCKeyId``); None: the message is never authenticated."""
    secoc_length: int = 0
    """Bytes of the authenticated frame (DBC ``SecOCFrameLength``); CAN FD when above 8."""

    def encode(self, values: dict[str, float]) -> bytes:
        """Physical values (every signal given) -> payload; raises on values that do not fit."""
        if self.layout is not None:
            return self.layout.pack(values)
        return bytes(self.message.encode(values, scaling=True, strict=False))

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """Payload of exactly ``length`` bytes -> physical values (choices as numbers); raises if shorter."""
        if self.layout is not None:
            if len(data) != self.length:
                raise ValueError(f"{self.name}: {len(data)} bytes, not {self.length}")
            return self.layout.unpack(data)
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
        # A spontaneous message (GenMsgSendType "spontaneous": sent on an event, e.g. the UDS request and
        # response) has no cycle: its spec carries cycle_time 0.0 and it takes no part in the bus load or in
        # receive timeouts.  It cannot be E2E protected, since the receive timeout needs a cycle time.
        spontaneous = m.send_type == "spontaneous"
        if not m.cycle_time and not spontaneous:
            raise DbcError(f"message {m.name} has no GenMsgCycleTime (only a spontaneous message may have none)")
        data_id = _attr(m, "E2EDataId")
        data_id = int(data_id) if data_id else None
        if spontaneous and data_id is not None:
            raise DbcError(f"spontaneous message {m.name} cannot be E2E protected: its receive timeout needs a cycle")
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
        key_id = _attr(m, "SecOCKeyId")
        key_id = int(key_id) if key_id else None
        sec_len = 0
        if key_id is not None:
            sec_len = int(_attr(m, "SecOCFrameLength") or 0)
            need = secoc_mod.frame_length(m.length)
            if data_id is None:
                raise DbcError(f"SecOC message {m.name} needs an E2EDataId (the MAC covers the data ID)")
            if sec_len != need:
                raise DbcError(
                    f"SecOC message {m.name}: SecOCFrameLength must be {need} ({m.length} payload + "
                    f"{secoc_mod.TRAILER} freshness/MAC bytes, rounded up to a CAN FD length), got {sec_len}"
                )
        return MessageSpec(
            message=m,
            frame_id=m.frame_id,
            name=m.name,
            length=m.length,
            cycle_time=(m.cycle_time or 0) / 1000.0,
            data_id=data_id,
            crc_signal=crc_sig,
            counter_signal=ctr_sig,
            timeout_cycles=timeout_cycles,
            ranges=ranges,
            start_values=starts,
            layout=PackedLayout.of(m),
            secoc_key_id=key_id,
            secoc_length=sec_len,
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

    def filter_ids(self, node: str) -> set[int]:
        """IDs ``node`` must hear: what it receives (DBC receivers), its own transmit IDs (a copy sent by
        another node is forgery, to be seen and flagged), and messages without signals that it does not send
        (raw-byte messages such as a UDS request name no receiver in the DBC)."""
        raw = {s.frame_id for s in self.by_id.values() if not s.message.signals and node not in s.message.senders}
        return self.rx_ids(node) | self.tx_ids(node) | raw

    def can_filters(self, node: str) -> list[dict[str, Any]]:
        """python-can ``can_filters`` for :meth:`filter_ids` (exact 11-bit matches): applied in the kernel
        on SocketCAN, in python-can elsewhere, so a flood on other IDs never reaches the node's loop."""
        return [{"can_id": fid, "can_mask": 0x7FF, "extended": False} for fid in sorted(self.filter_ids(node))]

    def secoc_needs_fd(self) -> bool:
        """Whether an authenticated message is longer than a classic frame (the bus must be opened for FD)."""
        return any(s.secoc_key_id is not None and s.secoc_length > 8 for s in self.by_id.values())

    def check_keys(self, keys: secoc_mod.KeyRing) -> None:
        """ConfigError when a key ID the DBC names is missing from ``keys``."""
        missing = sorted(
            {s.secoc_key_id for s in self.by_id.values() if s.secoc_key_id is not None} - set(keys.key_ids)
        )
        if missing:
            raise ConfigError(f"SecOC key file lacks key IDs {missing} that the DBC {self.path} names")


# -- transmit ----------------------------------------------------------------------------------------


class Transmitter:
    """Builds frames from the DBC with alive counter and CRC filled in.  Never raises in :meth:`frame`:
    values are clamped into the DBC range (non-finite values become the start value) and counted.

    With ``keys``, messages the DBC marks for SecOC also get freshness and MAC (:mod:`tcc_shared.contract.secoc`)."""

    def __init__(self, contract: Contract, names: Iterable[str], keys: secoc_mod.KeyRing | None = None) -> None:
        self.contract = contract
        self.specs = {n: contract.spec(n) for n in names}
        self._signals = {
            n: tuple((sig, lo, hi, spec.start_values[sig]) for sig, (lo, hi) in spec.ranges.items())
            for n, spec in self.specs.items()
        }
        self._counters = dict.fromkeys(self.specs, COUNTER_MODULO - 1)  # first frame carries 0
        self._build = {n: _generate_build(spec, self) for n, spec in self.specs.items() if spec.layout is not None}
        self.keys = keys
        self._secoc: dict[str, secoc_mod.SecOCSender] = {}
        if keys is not None:
            for n, spec in self.specs.items():
                if spec.secoc_key_id is not None:
                    if spec.secoc_key_id not in keys:
                        raise ConfigError(f"SecOC: no key with ID {spec.secoc_key_id} for message {n}")
                    self._secoc[n] = secoc_mod.SecOCSender(
                        keys, spec.secoc_key_id, spec.data_id or 0, spec.secoc_length
                    )
        self.clamped = 0
        self.encode_errors = 0
        # per message: (spec, generated builder or None, E2E data ID or None, SecOC sender or None)
        self._plans = {
            n: (spec, self._build.get(n), spec.data_id, self._secoc.get(n)) for n, spec in self.specs.items()
        }

    def reset(self) -> None:
        for n in self._counters:
            self._counters[n] = COUNTER_MODULO - 1

    def payload(self, name: str, values: dict[str, float]) -> bytes:
        """Encode ``values`` (physical units) of message ``name``; counter and CRC (and, with SecOC,
        freshness and MAC) filled in."""
        return bytes(self._data(name, values))

    def _data(self, name: str, values: dict[str, float]) -> FramePayload:
        """:meth:`payload` as the frame's own data buffer (one copy of the packed bytes, protected in
        place), what :meth:`frame` sends."""
        spec, build, data_id, sender = self._plans[name]
        counter = 0
        if data_id is not None:
            counter = (self._counters[name] + 1) % COUNTER_MODULO
            self._counters[name] = counter
        if build is not None:
            try:
                raw = FramePayload(build(values, counter))
            except Exception:
                self.encode_errors += 1
                raw = FramePayload(spec.length)
        else:
            raw = self._encode_fields(name, spec, values, counter)
        if data_id is not None:
            p01.e2e_p01_protect(raw, data_id, increment_counter=False)
        return raw if sender is None else FramePayload(sender.protect(raw))

    def _encode_fields(self, name: str, spec: MessageSpec, values: dict[str, float], counter: int) -> FramePayload:
        """The payload before the CRC of a message without a generated builder (cantools packs it):
        every signal clamped into its DBC range, counted, and the counter and a zero CRC put in."""
        data: dict[str, float] = {}
        get = values.get
        for sig, lo, hi, start in self._signals[name]:
            v = get(sig, start)
            if not lo <= v <= hi:  # also catches NaN
                v = start if v != v or v in (math.inf, -math.inf) else (lo if v < lo else hi)
                self.clamped += 1
            data[sig] = v
        if spec.e2e:
            data[spec.counter_signal] = counter  # type: ignore[index]
            data[spec.crc_signal] = 0  # type: ignore[index]
        try:
            return FramePayload(spec.encode(data))
        except Exception:
            self.encode_errors += 1
            return FramePayload(spec.length)

    def frame(self, name: str, values: dict[str, float], timestamp: float = 0.0) -> can.Message:
        data = self._data(name, values)
        n = len(data)
        return can.Message(
            arbitration_id=self.specs[name].frame_id,
            data=data,
            is_extended_id=False,
            timestamp=timestamp,
            dlc=n,
            is_fd=n > 8,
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
    good_times: deque[float] = field(default_factory=deque)
    """Times of the last ``valid_after`` accepted frames (s)."""
    good_in_row: int = 0
    """Accepted frames since the last rejected one (informational: validity does not use it)."""
    bad_in_row: int = 0
    """Rejected frames since the last accepted one (informational: validity does not use it)."""
    values: dict[str, float] = field(default_factory=dict)
    fresh: bool = False
    """A new accepted frame arrived since the consumer last cleared this flag."""
    window_start: float = -math.inf
    rejected_in_window: int = 0
    flooded_until: float = -math.inf
    """A flood of rejected frames on this ID was seen; flagged until this time (s)."""
    floods: int = 0
    """Windows in which this ID was flooded."""
    secoc: secoc_mod.SecOCReceiver | None = None
    length: int = 0
    """Expected frame length: the DBC's, or the SecOC frame length with SecOC on."""
    is_fd: bool = False
    timeout: float = 0.0
    """The message's receive timeout (``spec.timeout``), s."""
    in_range: Any = None
    """Whether decoded values are all within their DBC ranges (:func:`_generate_range_check`)."""


@dataclass(frozen=True)
class ValidityPolicy:
    """Per-message validity: ``valid_after`` accepted frames within one receive-timeout window make a
    message valid; a whole window without one makes it invalid.  Rejected frames do not count against a
    message (see the module doc); more than ``flood_factor`` x the window's cycles of them in one window
    flag a flood on its ID.  ``max_lost``: counter jumps of up to this many lost frames are OK_SOME_LOST,
    larger ones WRONG_SEQUENCE (AUTOSAR Profile 1 MaxDeltaCounter = max_lost + 1).
    """

    valid_after: int = 3
    max_lost: int = 2
    flood_factor: float = 2.0

    def __post_init__(self) -> None:
        if not (isinstance(self.valid_after, int) and self.valid_after >= 1):
            raise ConfigError(f"validity: valid_after must be a whole number >= 1, got {self.valid_after!r}")
        if not (isinstance(self.max_lost, int) and 0 <= self.max_lost <= 12):
            raise ConfigError(f"validity: max_lost must be 0..12, got {self.max_lost!r}")
        if not (math.isfinite(self.flood_factor) and self.flood_factor >= 1):
            raise ConfigError(f"validity: flood_factor must be >= 1, got {self.flood_factor!r}")


class Receiver:
    """Classifies received frames for one node and keeps per-message validity.

    Never raises on a frame.  ``counts`` holds how many frames got each classification.

    ``time_base``: when set (s), a frame's own time on the caller's clock is ``msg.timestamp - time_base``,
    and a frame older than its message's timeout at ``now`` is STALE (the real-time scheduler sets it; in
    lockstep and in tests frame timestamps are not on the node's clock and no age is judged).
    """

    def __init__(
        self,
        contract: Contract,
        node: str | None,
        policy: ValidityPolicy | None = None,
        keys: secoc_mod.KeyRing | None = None,
    ) -> None:
        """``node=None`` is a bus monitor: it checks every message of the DBC and sends nothing."""
        self.contract = contract
        self.node = node
        self.policy = policy or ValidityPolicy()
        self.keys = keys
        ids = set(contract.by_id) if node is None else contract.rx_ids(node)
        self.rx: dict[int, RxState] = {}
        for fid in ids:
            spec = contract.by_id[fid]
            st = RxState(spec, good_times=deque(maxlen=self.policy.valid_after), length=spec.length)
            if keys is not None and spec.secoc_key_id is not None:
                if spec.secoc_key_id not in keys:
                    raise ConfigError(f"SecOC: no key with ID {spec.secoc_key_id} for message {spec.name}")
                st.secoc = secoc_mod.SecOCReceiver(keys, spec.secoc_key_id, spec.data_id or 0, spec.length)
                st.length = spec.secoc_length
            st.is_fd = st.length > 8
            st.timeout = spec.timeout
            st.in_range = _generate_range_check(spec)
            self.rx[fid] = st
        self.own_tx = set() if node is None else contract.tx_ids(node)
        # where each DBC ID goes: a receive state to check the frame against, or a verdict without checks
        self._subscribed = {fid: st for fid, st in self.rx.items() if fid not in self.own_tx}
        self._verdicts = {
            fid: Classification.FOREIGN_TX if fid in self.own_tx else Classification.NOT_SUBSCRIBED
            for fid in contract.by_id
            if fid not in self._subscribed
        }
        self._max_step = self.policy.max_lost + 1
        self.counts: dict[Classification, int] = dict.fromkeys(Classification, 0)
        self.time_base: float | None = None
        self.floods = 0
        """Windows in which some subscribed ID was flooded with rejected frames (all IDs)."""

    def reset(self) -> None:
        for st in self.rx.values():
            st.last_counter = None
            st.candidate = None
            st.last_ok_time = -math.inf
            st.valid = False
            st.good_times.clear()
            st.good_in_row = st.bad_in_row = 0
            st.values = {}
            st.fresh = False
            st.window_start = -math.inf
            st.rejected_in_window = 0
            st.flooded_until = -math.inf
            st.floods = 0
            if st.secoc is not None:
                st.secoc.reset()
        self.counts = dict.fromkeys(Classification, 0)
        self.floods = 0

    @property
    def rejected_total(self) -> int:
        return sum(n for c, n in self.counts.items() if c.rejected)

    def state(self, name: str) -> RxState:
        spec = self.contract.spec(name)
        return self.rx[spec.frame_id]

    def flooded(self, now: float) -> bool:
        """Whether any subscribed ID is being flooded with rejected frames at ``now``."""
        return any(now < st.flooded_until for st in self.rx.values())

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
        if msg.is_extended_id:
            return Classification.UNKNOWN_ID
        fid = msg.arbitration_id
        st = self._subscribed.get(fid)
        if st is None:  # another node's message, this node's own (FOREIGN_TX), or not in the DBC
            return self._verdicts.get(fid, Classification.UNKNOWN_ID)
        spec = st.spec
        base = self.time_base
        t_frame = now
        if base is not None:
            ts = msg.timestamp
            if ts == ts:  # not NaN
                t_frame = min(now, ts - base)
                if now - t_frame > st.timeout + 1e-9 and spec.cycle_time:
                    # queued while this node stalled: the sender's data of then, not of now (not the
                    # sender's fault, so it does not count towards a flood either).  The sender's counter
                    # moved on meanwhile: the next fresh frame starts a new counter reference, as after
                    # an E2E timeout, rather than being judged against the frame before the stall
                    st.last_counter = None
                    st.candidate = None
                    return Classification.STALE
        data = msg.data
        if bool(msg.is_fd) != st.is_fd:
            return self._bad(st, Classification.WRONG_FORMAT, now)
        if len(data) != st.length or msg.dlc != st.length:
            return self._bad(st, Classification.WRONG_LENGTH, now)
        payload = data
        if st.secoc is not None:
            if not st.secoc.verify(data, now):
                return self._bad(st, Classification.WRONG_MAC, now)
            payload = data[: spec.length]
        # the check reads its buffer without changing it, but takes only a mutable one
        checked = payload if isinstance(payload, bytearray) else bytearray(payload)
        if spec.data_id is not None and not p01.e2e_p01_check(checked, spec.data_id):
            if payload[1] & 0x0F == 0x0F and e2e_p01_crc(spec.data_id, payload) == payload[0]:
                return self._bad(st, Classification.OUT_OF_RANGE, now)  # counter 15, never sent (0..14)
            return self._bad(st, Classification.WRONG_CRC, now)
        try:
            values = spec.decode(payload)
        except Exception:
            return self._bad(st, Classification.WRONG_LENGTH, now)
        if not st.in_range(values):
            return self._bad(st, Classification.OUT_OF_RANGE, now)
        result = Classification.OK
        if spec.counter_signal is not None:
            counter = int(values[spec.counter_signal])
            last = st.last_counter
            if last is not None:
                delta = (counter - last) % COUNTER_MODULO
                if delta == 0:
                    return self._bad(st, Classification.REPEATED, now)
                max_step = self._max_step
                ok_step = 1 <= delta <= max_step
                cand = st.candidate
                if not ok_step and cand is not None and 1 <= (counter - cand) % COUNTER_MODULO <= max_step:
                    # the out-of-sequence frame before this one was the sender's real sequence after a
                    # gap (burst loss): follow it
                    ok_step, delta = True, 2
                if not ok_step:
                    # a replayed or stray frame must not move the reference: remember it as a candidate
                    st.candidate = counter
                    return self._bad(st, Classification.WRONG_SEQUENCE, now)
                st.candidate = None
                if delta > 1:
                    result = Classification.OK_SOME_LOST
            st.last_counter = counter
        st.values = values
        st.fresh = True
        st.last_ok_time = t_frame
        st.good_in_row += 1
        st.bad_in_row = 0
        good = st.good_times
        good.append(t_frame)
        if not st.valid and len(good) == good.maxlen and t_frame - good[0] <= st.timeout + 1e-9:
            st.valid = True
        return result

    def _bad(self, st: RxState, c: Classification, now: float) -> Classification:
        """Count a rejected frame towards its ID's flood window (validity is not touched)."""
        st.bad_in_row += 1
        st.good_in_row = 0
        spec = st.spec
        window = spec.timeout
        if window <= 0:
            return c
        if now - st.window_start > window:
            st.window_start = now
            st.rejected_in_window = 0
        st.rejected_in_window += 1
        if st.rejected_in_window == math.ceil(self.policy.flood_factor * spec.timeout_cycles):
            st.floods += 1
            self.floods += 1
            st.flooded_until = now + window
        elif st.rejected_in_window > self.policy.flood_factor * spec.timeout_cycles:
            st.flooded_until = now + window
        return c

    def update(self, now: float) -> None:
        """Apply receive timeouts at ``now``: a message without an accepted frame for its timeout turns
        invalid."""
        for st in self.rx.values():
            if st.valid and now - st.last_ok_time > st.timeout + 1e-9:
                st.valid = False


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
        if excluded & set(spec.message.senders) or not spec.cycle_time:  # no cycle: spontaneous, no periodic load
            continue
        total += frame_bits(spec.length) / spec.cycle_time
    return total / bitrate

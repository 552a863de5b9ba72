"""Trace inspection: streams any log python-can reads (candump ``-L``/``.log``, ``.asc``, ``.blf``,
``.trc``, ``.csv``, ``.mf4``) with constant memory.

Per channel and ID: count, rate, period percentiles and jitter against the DBC cycle time (p50, p99 from
a fixed histogram with 10 us bins; max exact), E2E counter gaps and CRC failures (the codec's
classification, one receiver per channel); per channel: bus load at a bitrate with the *exact* stuff
bits of each classic frame (CAN FD: arbitration phase at the nominal, data phase at the data bitrate),
error frames (counted, never a data row); and the metric set -- from the truth frames when present,
from the measured speeds otherwise (the report says which), of the first channel carrying them.

Filters (``--channel``, ``--id``, ``--start``/``--end`` in s from the trace's first frame) select frames
before anything is counted.  Warnings (a truncated BLF, time running backwards) go into the report.
Every way a file can be unreadable -- empty, random bytes, a valid header with garbage, a corrupted
compressed container, a missing optional reader -- is a :class:`ConfigError` (exit 2, one line).
"""

from __future__ import annotations

import math
import os
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.io.canutils import CAN_ERR_BUSERROR, CAN_ERR_FLAG

from tcc_shared.contract.codec import Classification, Contract, Receiver
from tcc_shared.errors import ConfigError
from tcc_tools.metrics import SlipMetrics
from tcc_tools.recorder import Recorder

BIN_S = 10e-6
N_BINS = 100_000  # 10 us bins up to 1 s


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _dynamic_stuff_bits(bits: list[int]) -> int:
    stuff = 0
    run, last = 0, -1
    for b in bits:
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:
            stuff += 1
            run, last = 1, 1 - b  # the stuff bit starts a new run
    return stuff


def fd_frame_bits(msg: can.Message) -> tuple[int, int]:
    """(arbitration-phase bits, data-phase bits) of a CAN FD data frame (ISO 11898-1:2015), with the
    exact dynamic stuff bits over SOF..data and the fixed stuff bits of the stuff count and CRC field.
    The data phase (sent at the data bitrate when BRS is set) runs from BRS to the CRC delimiter."""
    n = len(msg.data)
    dlc = can.util.len2dlc(n)
    bits: list[int] = [0]  # SOF
    if msg.is_extended_id:
        fid = msg.arbitration_id & 0x1FFFFFFF
        base, ext = fid >> 18, fid & 0x3FFFF
        bits += [(base >> i) & 1 for i in range(10, -1, -1)] + [1, 1]  # SRR, IDE
        bits += [(ext >> i) & 1 for i in range(17, -1, -1)] + [0, 1, 0]  # RRS, FDF, res
    else:
        fid = msg.arbitration_id & 0x7FF
        bits += [(fid >> i) & 1 for i in range(10, -1, -1)] + [0, 0, 1, 0]  # RRS, IDE, FDF, res
    arb_head = len(bits)
    bits += [int(msg.bitrate_switch), int(msg.error_state_indicator)]
    bits += [(dlc >> i) & 1 for i in range(3, -1, -1)]
    for byte in bytes(msg.data):
        bits += [(byte >> i) & 1 for i in range(7, -1, -1)]
    stuff = _dynamic_stuff_bits(bits)
    crc_len = 17 if n <= 16 else 21
    fixed = 4 + crc_len + math.ceil((4 + crc_len) / 4)  # stuff count + CRC + fixed stuff bits
    data_phase = len(bits) - arb_head + fixed + stuff  # dynamic stuff bits counted with the data phase
    arbitration = arb_head + 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK, ACK delimiter, EOF, IFS
    return arbitration, data_phase


def _crc15_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        table.append(_crc15([(byte >> i) & 1 for i in range(7, -1, -1)]))
    return tuple(table)


_CRC15_TABLE = _crc15_table()
"""CRC-15/CAN of each byte from a zero register: :func:`_crc15` a byte at a time."""


def _stuff_table() -> tuple[tuple[int, int], ...]:
    """For each state ``(run 1..4, last bit)`` of :func:`_dynamic_stuff_bits` and each next byte: the
    state after the byte and the stuff bits in it; indexed ``((run - 1) * 2 + last) * 256 + byte``."""
    table = []
    for run0 in range(1, 5):
        for last0 in (0, 1):
            for byte in range(256):
                run, last, stuff = run0, last0, 0
                for i in range(7, -1, -1):
                    b = (byte >> i) & 1
                    if b == last:
                        run += 1
                    else:
                        run, last = 1, b
                    if run == 5:
                        stuff += 1
                        run, last = 1, 1 - b
                table.append((((run - 1) * 2 + last) * 256, stuff))
    return tuple(table)


_STUFF_TABLE = _stuff_table()
_STUFF_START = ((1 - 1) * 2 + 1) * 256
"""Index of the state (run 1, last bit 1) in :data:`_STUFF_TABLE`."""


def _classic_bits(msg: can.Message) -> tuple[int, int]:
    """(SOF..data as an integer, its length in bits) of a classic frame, SOF the most significant bit."""
    dlc = min(msg.dlc, 8)
    rtr = 1 if msg.is_remote_frame else 0
    if msg.is_extended_id:
        fid = msg.arbitration_id & 0x1FFFFFFF
        # SOF, 11 base ID bits, SRR, IDE, 18 extension bits, RTR, r1, r0, DLC
        v = ((fid >> 18) << 27) | (3 << 25) | ((fid & 0x3FFFF) << 7) | (rtr << 6) | dlc
        n = 39
    else:
        # SOF, 11 ID bits, RTR, IDE, r0, DLC
        v = ((msg.arbitration_id & 0x7FF) << 7) | (rtr << 6) | dlc
        n = 19
    if not rtr and dlc:
        data = bytes(msg.data[:dlc])
        v = (v << (8 * len(data))) | int.from_bytes(data, "big")
        n += 8 * len(data)
    return v, n


def frame_wire_bits(msg: can.Message) -> int:
    """Bits on the wire of a classic CAN data/remote frame, with the exact stuff bits, plus the
    3-bit interframe space (error frames: 20, a nominal flag + delimiter; CAN FD: both phases' bits).

    The CRC and the stuff bits a byte at a time (:data:`_CRC15_TABLE`, :data:`_STUFF_TABLE`): the same
    numbers as :func:`frame_wire_bits_reference`, which walks the bits (``tests/test_trace_speed.py``)."""
    if msg.is_error_frame:
        return 20
    if msg.is_fd:
        return sum(fd_frame_bits(msg))
    v, n = _classic_bits(msg)
    # CRC-15 over SOF..data: leading zero bits (the byte padding) leave the zero register as it is
    crc = 0
    table = _CRC15_TABLE
    for byte in v.to_bytes((n + 7) // 8, "big"):
        crc = ((crc << 8) & 0x7FFF) ^ table[(crc >> 7) ^ byte]
    v = (v << 15) | crc
    n += 15
    # stuff bits over SOF..CRC, from the state (run 1, last 1) behind a padding of alternating bits
    # ending in 1: it holds no stuff bit, and SOF (0) then starts a run of 1 as it does on the bus
    pad = -n % 8
    state, stuff = _STUFF_START, 0
    stuffing = _STUFF_TABLE
    for byte in (((0x55 & ((1 << pad) - 1)) << n) | v).to_bytes((n + pad) // 8, "big"):
        state, k = stuffing[state + byte]
        stuff += k
    return n + stuff + 1 + 1 + 1 + 7 + 3  # CRC delim, ACK, ACK delim, EOF, IFS


def frame_wire_bits_reference(msg: can.Message) -> int:
    """:func:`frame_wire_bits` walking the frame's bits one by one (the readable form)."""
    if msg.is_error_frame:
        return 20
    if msg.is_fd:
        return sum(fd_frame_bits(msg))
    dlc = min(msg.dlc, 8)
    data = b"" if msg.is_remote_frame else bytes(msg.data[:dlc])
    bits: list[int] = [0]  # SOF
    if msg.is_extended_id:
        fid = msg.arbitration_id & 0x1FFFFFFF
        base, ext = fid >> 18, fid & 0x3FFFF
        bits += [(base >> i) & 1 for i in range(10, -1, -1)] + [1, 1]  # SRR, IDE
        bits += [(ext >> i) & 1 for i in range(17, -1, -1)] + [int(msg.is_remote_frame), 0, 0]
    else:
        fid = msg.arbitration_id & 0x7FF
        bits += [(fid >> i) & 1 for i in range(10, -1, -1)] + [int(msg.is_remote_frame), 0, 0]
    bits += [(dlc >> i) & 1 for i in range(3, -1, -1)]
    for byte in data:
        bits += [(byte >> i) & 1 for i in range(7, -1, -1)]
    crc = _crc15(bits)
    bits += [(crc >> i) & 1 for i in range(14, -1, -1)]
    return len(bits) + _dynamic_stuff_bits(bits) + 1 + 1 + 1 + 7 + 3  # CRC delim, ACK, ACK delim, EOF, IFS


def frame_wire_time(msg: can.Message, bitrate: float, data_bitrate: float) -> float:
    """Seconds the frame occupies the bus."""
    if msg.is_fd and not msg.is_error_frame:
        arb, data = fd_frame_bits(msg)
        return arb / bitrate + data / (data_bitrate if msg.bitrate_switch else bitrate)
    return frame_wire_bits(msg) / bitrate


@dataclass
class IdStats:
    count: int = 0
    first: float = math.nan
    last: float = math.nan
    busy: float = 0.0
    """Seconds of bus time the frames took."""
    fd: int = 0
    period_hist: dict[int, int] = field(default_factory=dict)
    """Counts per 10 us bin (0..N_BINS), the bins seen only: a dict update costs less than numpy's."""
    jitter_hist: dict[int, int] = field(default_factory=dict)
    period_max: float = 0.0
    jitter_max: float = 0.0

    def add(self, t: float, busy: float, nominal: float | None) -> None:
        self.count += 1
        self.busy += busy
        if self.count > 1:
            period = t - self.last
            i = int((period if period > 0.0 else 0.0) / BIN_S)
            i = N_BINS if i > N_BINS else i
            hist = self.period_hist
            hist[i] = hist.get(i, 0) + 1
            if period > self.period_max:
                self.period_max = period
            if nominal:
                j = abs(period - nominal)
                i = int(j / BIN_S)
                i = N_BINS if i > N_BINS else i
                hist = self.jitter_hist
                hist[i] = hist.get(i, 0) + 1
                if j > self.jitter_max:
                    self.jitter_max = j
        else:
            self.first = t
        self.last = t


def _hist_quantile(counts: dict[int, int] | np.ndarray, q: float, maximum: float) -> float:
    """Quantile from the histogram (counts per bin, or the bins seen with their counts): the bin's
    centre, never above the exact maximum."""
    if isinstance(counts, dict):
        hist = np.zeros(N_BINS + 1, dtype=np.int64)
        if counts:
            hist[np.fromiter(counts.keys(), dtype=np.int64)] = np.fromiter(counts.values(), dtype=np.int64)
    else:
        hist = counts
    total = int(hist.sum())
    if total == 0:
        return math.nan
    idx = int(np.searchsorted(np.cumsum(hist), q * total))
    return min((idx + 0.5) * BIN_S, maximum)


def _install_hint(p: Path) -> str:
    return " (install it: pip install 'python-can[mf4]')" if p.suffix.lower() == ".mf4" else ""


_RX_TX = frozenset("rRtT")


class _CandumpReader(can.CanutilsLogReader):
    """python-can's candump ``-L`` reader with the payload parsed by ``bytearray.fromhex``: the same
    frames (a payload ``fromhex`` refuses goes through python-can's own parsing, errors included)."""

    def __iter__(self) -> Generator[can.Message, None, None]:
        lines = self.file
        message = can.Message
        for line in lines:
            temp = line.strip()
            if not temp:
                continue
            parts = temp.split()
            is_rx = True
            if len(parts) == 4 and parts[3] in _RX_TX:
                is_rx = parts.pop() in "rR"
            if len(parts) != 3 or "#" not in parts[2]:
                yield from self._slow(line)
                continue
            timestamp_string, channel_string, frame = parts
            can_id_string, data = frame.split("#", maxsplit=1)
            if not data or data[0] in "#rR" or len(data) % 2:
                yield from self._slow(line)  # FD, remote or odd: python-can's parsing
                continue
            can_id = int(can_id_string, 16)
            if can_id & CAN_ERR_FLAG and can_id & CAN_ERR_BUSERROR:
                yield from self._slow(line)
                continue
            try:
                data_bin = bytearray.fromhex(data)
            except ValueError:
                yield from self._slow(line)
                continue
            yield message(
                timestamp=float(timestamp_string[1:-1]),
                arbitration_id=can_id & 0x1FFFFFFF,
                is_extended_id=len(can_id_string) > 3,
                is_remote_frame=False,
                is_fd=False,
                is_rx=is_rx,
                bitrate_switch=False,
                error_state_indicator=False,
                dlc=len(data) // 2,
                data=data_bin,
                channel=int(channel_string) if channel_string.isdigit() else channel_string,
            )

    def _slow(self, line: str) -> Generator[can.Message, None, None]:
        """One line through python-can's reader."""
        import io

        reader = can.CanutilsLogReader(io.StringIO(line))
        try:
            yield from reader
        finally:
            reader.stop()


def _open_reader(p: Path) -> Any:
    if p.suffix.lower() == ".log":
        return _CandumpReader(str(p))
    return can.LogReader(str(p))


def read_log(path: str | Path, warnings: list[str] | None = None) -> Iterator[can.Message]:
    """Frames of any log python-can reads, streamed.  Any unreadable file is a :class:`ConfigError`
    (one line), never a traceback; a BLF whose header disagrees with its length (truncated, or never
    closed by its writer) adds a line to ``warnings``."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"trace {p} does not exist")
    try:
        reader = _open_reader(p)
    except (ImportError, NotImplementedError) as exc:
        raise ConfigError(f"cannot read trace {p}: {exc}{_install_hint(p)}") from exc
    except Exception as exc:  # every reader has its own exceptions (struct.error, BLFParseError, ...)
        raise ConfigError(f"cannot read trace {p}: not a valid {p.suffix} file ({_why(exc)})") from exc
    n = 0
    try:
        for msg in reader:
            t = msg.timestamp
            if not (isinstance(t, (int, float)) and math.isfinite(t)):
                raise ConfigError(f"trace {p}: frame {n + 1} has a non-finite timestamp ({t})")
            n += 1
            yield msg
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"trace {p} is malformed or corrupted after {n} frames ({_why(exc)})") from exc
    finally:
        reader.stop()
    if warnings is not None and isinstance(reader, can.BLFReader):
        size = os.path.getsize(p)
        if reader.file_size != size or getattr(reader, "_tail", b""):
            warnings.append(
                f"{p}: BLF header gives {reader.file_size} bytes and {reader.object_count} objects, the file has "
                f"{size} bytes and {n} frames were read: truncated, or not closed by its writer"
            )


def _why(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def parse_ids(text: str) -> set[int]:
    """``--id`` values: a comma list of IDs, hex with 0x or decimal (``0x0C8,0x100`` or ``200``)."""
    ids = set()
    for part in text.split(","):
        part = part.strip()
        try:
            value = int(part, 0)
        except ValueError:
            raise ConfigError(f"--id: {part!r} is not an ID (use 0x0C8 or 200, comma-separated)") from None
        if not 0 <= value <= 0x1FFFFFFF:
            raise ConfigError(f"--id: {part} is outside 0..0x1FFFFFFF")
        ids.add(value)
    return ids


@dataclass(frozen=True)
class TraceFilter:
    """Which frames count: channels (as the log names them), IDs, and a window in s from the first frame."""

    channels: frozenset[str] | None = None
    ids: frozenset[int] | None = None
    start: float | None = None
    end: float | None = None

    def __post_init__(self) -> None:
        for name in ("start", "end"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"--{name} must be a finite number of seconds >= 0, got {v}")
        if self.start is not None and self.end is not None and self.end <= self.start:
            raise ConfigError(f"--end ({self.end}) must be after --start ({self.start})")


def channel_name(msg: can.Message) -> str:
    return "-" if msg.channel is None else str(msg.channel)


def format_id(fid: int, extended: bool) -> str:
    """Standard (11-bit) IDs as 0x123, extended (29-bit) IDs with all eight digits, 0x00000123, as candump."""
    return f"0x{fid:08X}" if extended else f"0x{fid:03X}"


class _Channel:
    def __init__(self, contract: Contract) -> None:
        self.receiver = Receiver(contract, None)
        self.frames = 0
        self.error_frames = 0
        self.fd_frames = 0
        self.busy = 0.0
        self.production_busy = 0.0


class Inspector:
    """One pass over a trace; feed frames, then :meth:`report`."""

    def __init__(
        self,
        contract: Contract,
        bitrate: int = 500_000,
        data_bitrate: int = 2_000_000,
        selection: TraceFilter | None = None,
    ) -> None:
        for name, v in (("bitrate", bitrate), ("data bitrate", data_bitrate)):
            if not (isinstance(v, int) and v > 0):
                raise ConfigError(f"{name} must be a positive whole number of bit/s")
        self.contract = contract
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.selection = selection or TraceFilter()
        sel = self.selection
        self._filtering = not (sel.channels is None and sel.ids is None and sel.start is None and sel.end is None)
        self.channels: dict[str, _Channel] = {}
        self.ids: dict[tuple[str, int, bool], IdStats] = {}
        self.by_kind: dict[tuple[str, int, bool, Classification], int] = {}
        self.metrics = SlipMetrics()
        self._rec = Recorder(contract, keep_rows=False)
        self._metrics_channel: str | None = None
        self._sample_ids = {
            contract.by_name[n].frame_id for n in ("SPEED_SENSORS", "PLANT_TRUTH_SPEEDS") if n in contract.by_name
        }
        self._debug_ids = {spec.frame_id for spec in contract.by_id.values() if "DEBUG" in spec.message.senders}
        self.frames = 0
        self.frames_read = 0
        self.t0 = math.nan
        self.t1 = math.nan
        self.first_in_file = math.nan
        self.error_frames = 0
        self.backwards = 0
        self.backwards_max = 0.0
        self._backwards_first: tuple[int, float, float] | None = None
        self._last_t_in_file = -math.inf
        self.warnings: list[str] = []

    def _selected(self, msg: can.Message, t: float) -> bool:
        sel = self.selection
        if sel.start is not None or sel.end is not None:
            rel = t - self.first_in_file
            if sel.start is not None and rel < sel.start:
                return False
            if sel.end is not None and rel > sel.end:
                return False
        if sel.channels is not None and channel_name(msg) not in sel.channels:
            return False
        return sel.ids is None or (not msg.is_error_frame and msg.arbitration_id in sel.ids)

    def feed(self, msg: can.Message) -> None:
        t = float(msg.timestamp)
        self.frames_read += 1
        if self.first_in_file != self.first_in_file:
            self.first_in_file = t
        last = self._last_t_in_file
        if t < last:
            self.backwards += 1
            self.backwards_max = max(self.backwards_max, last - t)
            if self._backwards_first is None:
                self._backwards_first = (self.frames_read, last, t)
        else:
            self._last_t_in_file = t  # max(last, t)
        if self._filtering and not self._selected(msg, t):
            return
        self.frames += 1
        if self.t0 != self.t0:
            self.t0 = t
        t1 = self.t1
        self.t1 = (t if t > t1 else t1) if t1 == t1 else t
        raw = msg.channel
        name = "-" if raw is None else str(raw)  # channel_name
        ch = self.channels.get(name)
        if ch is None:
            ch = self.channels[name] = _Channel(self.contract)
        ch.frames += 1
        if msg.is_fd and not msg.is_error_frame:
            busy = frame_wire_time(msg, self.bitrate, self.data_bitrate)
        else:
            busy = frame_wire_bits(msg) / self.bitrate
        ch.busy += busy
        if msg.is_error_frame:
            # counted and on the bus, but no data row and nothing to decode
            ch.error_frames += 1
            self.error_frames += 1
            ch.production_busy += busy
            return
        fid, ext = msg.arbitration_id, bool(msg.is_extended_id)
        if ext or fid not in self._debug_ids:
            ch.production_busy += busy
        if msg.is_fd:
            ch.fd_frames += 1
        key = (name, fid, ext)
        st = self.ids.get(key)
        if st is None:
            st = self.ids[key] = IdStats()
        if msg.is_fd:
            st.fd += 1
        spec = None if ext else self.contract.by_id.get(fid)
        st.add(t, busy, spec.cycle_time if spec else None)
        c = ch.receiver.receive(msg, t)
        k = (name, fid, ext, c)
        self.by_kind[k] = self.by_kind.get(k, 0) + 1
        if self._metrics_channel is None and not ext and fid in self._sample_ids:
            self._metrics_channel = name
        if name == self._metrics_channel and self._rec.feed(msg):
            r = self._rec.latest
            self.metrics.add(
                r["t"],
                r["pump_rpm"],
                r["turbine_rpm"],
                r["target_rpm"],
                r["mode"],
                r["pressure_cmd_kpa"],
                r["clutch_torque_nm"],
            )

    def feed_all(self, frames: Iterable[can.Message]) -> None:
        for m in frames:
            self.feed(m)

    def report(self) -> dict[str, Any]:
        duration = self.t1 - self.t0 if self.frames > 1 else math.nan
        has_span = duration == duration and duration > 0
        ids = []
        for (chan, fid, ext), st in sorted(self.ids.items()):
            spec = None if ext else self.contract.by_id.get(fid)
            kinds = {
                c.name: n
                for (ch, i, e, c), n in self.by_kind.items()
                if (ch, i, e) == (chan, fid, ext) and c != Classification.OK
            }
            span = st.last - st.first
            ids.append(
                {
                    "channel": chan,
                    "id": format_id(fid, ext),
                    "extended": ext,
                    "fd_frames": st.fd,
                    "name": spec.name if spec else None,
                    "count": st.count,
                    "rate_hz": (st.count - 1) / span if span > 0 else math.nan,
                    "cycle_ms": spec.cycle_time * 1e3 if spec else None,
                    "period_ms": {
                        "p50": _hist_quantile(st.period_hist, 0.5, st.period_max) * 1e3,
                        "p99": _hist_quantile(st.period_hist, 0.99, st.period_max) * 1e3,
                        "max": st.period_max * 1e3,
                    },
                    "jitter_ms": {
                        "p50": _hist_quantile(st.jitter_hist, 0.5, st.jitter_max) * 1e3,
                        "p99": _hist_quantile(st.jitter_hist, 0.99, st.jitter_max) * 1e3,
                        "max": st.jitter_max * 1e3,
                    }
                    if spec
                    else None,
                    "counter_gaps": kinds.get("OK_SOME_LOST", 0) + kinds.get("WRONG_SEQUENCE", 0),
                    "repeated": kinds.get("REPEATED", 0),
                    "crc_failures": kinds.get("WRONG_CRC", 0),
                    "classifications": kinds,
                }
            )
        channels = [
            {
                "channel": name,
                "frames": ch.frames,
                "error_frames": ch.error_frames,
                "fd_frames": ch.fd_frames,
                "bus_load": ch.busy / duration if has_span else math.nan,
                "bus_load_production": ch.production_busy / duration if has_span else math.nan,
            }
            for name, ch in sorted(self.channels.items())
        ]
        warnings = list(self.warnings)
        if self._backwards_first is not None:
            k, before, after = self._backwards_first
            warnings.append(
                f"time runs backwards {self.backwards} times (largest step back {self.backwards_max * 1e3:.3f} ms; "
                f"first at frame {k}: {before:.6f} -> {after:.6f}): periods and rates there are not meaningful"
            )
        one = channels[0] if len(channels) == 1 else None
        return {
            "frames": self.frames,
            "frames_in_file": self.frames_read,
            "duration_s": duration,
            "error_frames": self.error_frames,
            "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate,
            # one figure only when there is one bus: loads of different channels do not add up
            "bus_load": one["bus_load"] if one else None,
            "bus_load_production": one["bus_load_production"] if one else None,
            "channels": channels,
            "ids": ids,
            "time_backwards": self.backwards,
            "warnings": warnings,
            "metrics_channel": self._metrics_channel,
            "metrics_source": "truth frames" if self._rec.has_truth else "measured speeds (no truth frames)",
            "metrics": self.metrics.result(),
        }


def inspect_file(
    path: str | Path,
    contract: Contract,
    bitrate: int = 500_000,
    progress: bool = False,
    selection: TraceFilter | None = None,
    data_bitrate: int = 2_000_000,
) -> dict[str, Any]:
    insp = Inspector(contract, bitrate, data_bitrate, selection)
    frames: Iterable[can.Message] = read_log(path, insp.warnings)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, unit=" frames", mininterval=0.5)
    insp.feed_all(frames)
    if insp.frames_read == 0:
        raise ConfigError(f"trace {path} holds no frames")
    if insp.frames == 0:
        raise ConfigError(f"trace {path}: no frame matches the --channel/--id/--start/--end selection")
    return insp.report()


def strict_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None: strict JSON (RFC 8259) has no NaN."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.generic):
        return strict_json(value.item())
    return value


def check_figure_path(path: str | Path) -> Path:
    """A figure file name matplotlib can write, in a folder that exists: checked before any work."""
    from matplotlib.backend_bases import FigureCanvasBase

    p = Path(path)
    kinds = FigureCanvasBase.get_supported_filetypes()
    if p.suffix.lower().lstrip(".") not in kinds:
        raise ConfigError(f"figure {p}: unknown format {p.suffix!r}; use one of .{', .'.join(sorted(kinds))}")
    if not p.parent.exists():
        raise ConfigError(f"figure {p}: folder {p.parent} does not exist")
    return p


SLIP_MODE = 2  # TccState.SLIP, the DBC's TccMode value


def slip_control_window(t: np.ndarray, mode: np.ndarray) -> tuple[float, float] | None:
    """First to last sample in slip control (TccMode SLIP), or None when the run never got there."""
    idx = np.flatnonzero(mode == SLIP_MODE)
    if len(idx) == 0:
        return None
    return float(t[idx[0]]), float(t[idx[-1]])


def plot_trace(data: dict[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """Figure of a recorded run: speeds; slip over its whole range (nothing clipped); the slip-control
    phase zoomed in (time window of TccMode SLIP, y range around the target); pressure; TCU state."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = data["t"]
    slip = data["pump_rpm"] - data["turbine_rpm"]
    target = np.where(data["enabled"] > 0.5, data["target_rpm"], np.nan)
    fig, axs = plt.subplots(5, 1, figsize=(10, 12), gridspec_kw={"height_ratios": [2, 2, 2, 1.3, 0.8]})
    ax = axs[0]
    ax.plot(t, data["pump_rpm"], lw=0.8, label="pump (engine)")
    ax.plot(t, data["turbine_rpm"], lw=0.8, label="turbine")
    ax.set_ylabel("speed [RPM]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "recorded run")

    def slip_panel(ax: Any) -> None:
        ax.plot(t, slip, lw=0.6, color="C0", label="slip (pump − turbine)")
        ax.plot(t, target, color="k", lw=1.2, label="slip target")
        ax.axhline(5, color="C3", ls=":", lw=0.8, label="lock-up (< 5 RPM)")
        ax.axhline(100, color="C1", ls=":", lw=0.8, label="coupled (> 100 RPM)")
        ax.set_ylabel("slip [RPM]")

    ax = axs[1]
    slip_panel(ax)  # autoscaled: a run away to 1000 RPM shows as such
    ax.set_title("slip, whole run (full range)", fontsize=9)
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax = axs[2]
    slip_panel(ax)
    window = slip_control_window(t, data["mode"])
    if window is None:
        ax.set_title("slip control phase: the TCU never entered SLIP", fontsize=9)
    else:
        a, b = window
        pad = max(0.02 * (b - a), 0.05)
        ax.set_xlim(a - pad, b + pad)
        inside = (t >= a) & (t <= b)
        values = np.concatenate([slip[inside], target[inside]])
        values = values[np.isfinite(values)]
        if len(values):
            lo, hi = float(np.min(values)), float(np.max(values))
            margin = max(0.1 * (hi - lo), 5.0)
            ax.set_ylim(min(lo - margin, 0.0), hi + margin)
        ax.set_title(f"slip control phase, zoomed: {a:.2f}-{b:.2f} s (TCU state SLIP)", fontsize=9)
    ax = axs[3]
    ax.plot(t, data["pressure_cmd_kpa"], lw=0.8, label="commanded")
    if np.any(np.isfinite(data["clutch_pressure_kpa"])):
        ax.plot(t, data["clutch_pressure_kpa"], lw=0.8, label="at the clutch")
    ax.set_ylabel("pressure [kPa]")
    ax.legend(loc="upper right", fontsize=8)
    ax = axs[4]
    ax.step(t, data["mode"], where="post", color="C2")
    names = ("OPEN", "ENGAGING", "SLIP", "LOCKED", "FAIL_SAFE")
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.set_ylabel("TCU state")
    for a_ in axs:
        a_.grid(alpha=0.3)
        a_.set_xlabel("time [s]")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

"""Trace inspection: streams any log python-can reads (candump ``-L``/``.log``, ``.asc``, ``.blf``,
``.trc``, ``.csv``, ``.mf4``) with constant memory.

Per ID: count, rate, period percentiles and jitter against the DBC cycle time (p50, p99 from a fixed
histogram with 10 us bins; max exact), E2E counter gaps and CRC failures (the codec's classification),
bus load at a bitrate with the *exact* stuff bits of each frame, and the metric set -- from the truth
frames when present, from the measured speeds otherwise (the report says which).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from tcc_tools.metrics import SlipMetrics
from tcc_tools.recorder import Recorder
from tcu.codec import Classification, Contract, Receiver
from tcu.errors import ConfigError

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


def frame_wire_bits(msg: can.Message) -> int:
    """Bits on the wire of a classic CAN data/remote frame, with the exact stuff bits, plus the
    3-bit interframe space (error frames: 20, a nominal flag + delimiter)."""
    if msg.is_error_frame:
        return 20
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
    return len(bits) + stuff + 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, IFS


@dataclass
class IdStats:
    count: int = 0
    first: float = math.nan
    last: float = math.nan
    bits: int = 0
    period_hist: np.ndarray = field(default_factory=lambda: np.zeros(N_BINS + 1, dtype=np.int64))
    jitter_hist: np.ndarray = field(default_factory=lambda: np.zeros(N_BINS + 1, dtype=np.int64))
    period_max: float = 0.0
    jitter_max: float = 0.0

    def add(self, t: float, bits: int, nominal: float | None) -> None:
        self.count += 1
        self.bits += bits
        if self.count > 1:
            period = t - self.last
            self.period_hist[min(int(max(period, 0.0) / BIN_S), N_BINS)] += 1
            self.period_max = max(self.period_max, period)
            if nominal:
                j = abs(period - nominal)
                self.jitter_hist[min(int(j / BIN_S), N_BINS)] += 1
                self.jitter_max = max(self.jitter_max, j)
        else:
            self.first = t
        self.last = t


def _hist_quantile(hist: np.ndarray, q: float, maximum: float) -> float:
    """Quantile from the histogram: the bin's centre, never above the exact maximum."""
    total = int(hist.sum())
    if total == 0:
        return math.nan
    idx = int(np.searchsorted(np.cumsum(hist), q * total))
    return min((idx + 0.5) * BIN_S, maximum)


def read_log(path: str | Path) -> Iterator[can.Message]:
    """Frames of any log python-can reads, streamed."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"trace {p} does not exist")
    try:
        reader = can.LogReader(str(p))
    except ValueError as exc:
        raise ConfigError(f"cannot read trace {p}: {exc}") from exc
    try:
        yield from reader
    except (ValueError, IndexError) as exc:
        raise ConfigError(f"trace {p} is malformed: {exc}") from exc
    finally:
        reader.stop()


class Inspector:
    """One pass over a trace; feed frames, then :meth:`report`."""

    def __init__(self, contract: Contract, bitrate: int = 500_000) -> None:
        if not (isinstance(bitrate, int) and bitrate > 0):
            raise ConfigError("bitrate must be a positive whole number of bit/s")
        self.contract = contract
        self.bitrate = bitrate
        self.receiver = Receiver(contract, None)
        self.ids: dict[tuple[int, bool], IdStats] = {}
        self.by_kind: dict[tuple[int, Classification], int] = {}
        self.metrics = SlipMetrics()
        self._rec = Recorder(contract, keep_rows=False)
        self.frames = 0
        self.t0 = math.nan
        self.t1 = math.nan
        self.error_frames = 0

    def feed(self, msg: can.Message) -> None:
        self.frames += 1
        t = float(msg.timestamp)
        if self.t0 != self.t0:
            self.t0 = t
        self.t1 = t
        if msg.is_error_frame:
            self.error_frames += 1
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        st = self.ids.get(key)
        if st is None:
            st = self.ids[key] = IdStats()
        spec = None if msg.is_extended_id else self.contract.by_id.get(msg.arbitration_id)
        st.add(t, frame_wire_bits(msg), spec.cycle_time if spec else None)
        c = self.receiver.receive(msg, t)
        k = (msg.arbitration_id, c)
        self.by_kind[k] = self.by_kind.get(k, 0) + 1
        if self._rec.feed(msg):
            r = self._rec.latest
            self.metrics.add(r["t"], r["pump_rpm"], r["turbine_rpm"], r["target_rpm"], r["mode"], r["pressure_cmd_kpa"])

    def feed_all(self, frames: Iterable[can.Message]) -> None:
        for m in frames:
            self.feed(m)

    def report(self) -> dict[str, Any]:
        duration = self.t1 - self.t0 if self.frames > 1 else math.nan
        ids = []
        for (fid, ext), st in sorted(self.ids.items()):
            spec = None if ext else self.contract.by_id.get(fid)
            kinds = {c.name: n for (i, c), n in self.by_kind.items() if i == fid and c != Classification.OK}
            span = st.last - st.first
            ids.append(
                {
                    "id": f"0x{fid:08X}" if ext else f"0x{fid:03X}",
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
        bits = sum(st.bits for st in self.ids.values())
        debug = {spec.frame_id for spec in self.contract.by_id.values() if "DEBUG" in spec.message.senders}
        production_bits = sum(st.bits for (fid, ext), st in self.ids.items() if ext or fid not in debug)
        return {
            "frames": self.frames,
            "duration_s": duration,
            "error_frames": self.error_frames,
            "bitrate": self.bitrate,
            "bus_load": bits / duration / self.bitrate if duration and duration > 0 else math.nan,
            "bus_load_production": production_bits / duration / self.bitrate if duration and duration > 0 else math.nan,
            "ids": ids,
            "metrics_source": "truth frames" if self._rec.has_truth else "measured speeds (no truth frames)",
            "metrics": self.metrics.result(),
        }


def inspect_file(
    path: str | Path, contract: Contract, bitrate: int = 500_000, progress: bool = False
) -> dict[str, Any]:
    insp = Inspector(contract, bitrate)
    frames: Iterable[can.Message] = read_log(path)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, unit=" frames", mininterval=0.5)
    insp.feed_all(frames)
    if insp.frames == 0:
        raise ConfigError(f"trace {path} holds no frames")
    return insp.report()

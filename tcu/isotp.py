"""ISO-TP (ISO 15765-2) on classic CAN, as a pure state machine: frames and time come from the caller.

Why our own: can-isotp's :class:`isotp.TransportLayerLogic` has the right shape (injected rx/tx
functions, tested by feeding frames), but its timers (:class:`isotp.tools.Timer`) read
``time.perf_counter_ns`` themselves (can-isotp 2.0.7), so its STmin, N_Bs and N_Cr cannot run
on the lockstep scheduler's simulated time.  This module implements what a UDS server needs, with the
same division of labour: :meth:`IsoTpLink.on_frame` takes a received frame's data, :meth:`IsoTpLink.send`
queues a message, :meth:`IsoTpLink.poll` returns the frames due at ``now`` and applies the timeouts.

Scope: normal 11-bit addressing, 8-byte CAN frames padded with ``padding`` (the DBC's length),
single frames (SF), first frames (FF, up to 4095 bytes), consecutive frames (CF), flow control (FC:
clear-to-send, wait, overflow) with block size and STmin in both directions.  Not supported (dropped and
counted): CAN FD escape sequences (SF_DL 0, FF_DL 0 with a 32-bit length).

Nothing here raises on received data: a malformed or unexpected frame is dropped and counted in
:attr:`IsoTpLink.counts` (ISO 15765-2 9.8.3 tells a receiver to ignore such frames, or to abort a
reception on a wrong sequence number).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from tcc_shared.errors import ConfigError

MAX_MESSAGE = 4095
"""Largest message with a 12-bit FF_DL (classic CAN without the 32-bit escape), bytes."""

SF, FF, CF, FC = 0, 1, 2, 3
"""N_PCI types (high nibble of byte 0)."""
FC_CTS, FC_WAIT, FC_OVERFLOW = 0, 1, 2
"""Flow status values (low nibble of a flow-control frame's byte 0)."""


def stmin_seconds(raw: int) -> float:
    """Decode an STmin byte (ISO 15765-2 table 20) to seconds.

    0x00..0x7F are milliseconds, 0xF1..0xF9 are 100..900 us; reserved values are to be taken as the
    longest, 127 ms (9.6.5.5).
    """
    if raw <= 0x7F:
        return raw * 1e-3
    if 0xF1 <= raw <= 0xF9:
        return (raw - 0xF0) * 1e-4
    return 0.127


def stmin_byte(seconds: float) -> int:
    """Encode a minimum separation time (s) as an STmin byte, rounded up to what the byte can say."""
    if seconds <= 0:
        return 0
    if seconds < 1e-3:
        return 0xF0 + min(9, max(1, math.ceil(seconds * 1e4 - 1e-9)))
    return min(0x7F, math.ceil(seconds * 1e3 - 1e-9))


@dataclass(frozen=True)
class IsoTpConfig:
    """Parameters of one ISO-TP link end, validated at construction.  Times in seconds."""

    block_size: int = 0
    """BS this end announces in its flow control: CFs the peer may send before waiting for the next FC
    (0: all of them)."""
    st_min: float = 0.0
    """STmin this end announces: the least time between the peer's CFs, s."""
    padding: int = 0xCC
    """Fill byte of every frame sent (ISO 15765-2 recommends 0xCC); frames are always 8 bytes."""
    n_bs: float = 1.0
    """N_Bs: how long the sender waits for a flow-control frame, s (ISO default 1000 ms)."""
    n_cr: float = 1.0
    """N_Cr: how long the receiver waits for the next consecutive frame, s (ISO default 1000 ms)."""
    max_wait_frames: int = 10
    """N_WFTmax: flow-control WAIT frames accepted in a row before the transmission is aborted."""
    max_rx: int = MAX_MESSAGE
    """Longest message accepted; a longer first frame is answered with FC overflow."""
    max_burst: int = 8
    """CFs sent in one :meth:`IsoTpLink.poll` when the peer's STmin is 0: bounds the work per 1 ms tick."""

    def __post_init__(self) -> None:
        if not 0 <= self.block_size <= 255:
            raise ConfigError(f"ISO-TP block size must be 0..255, got {self.block_size}")
        if not (math.isfinite(self.st_min) and 0 <= self.st_min <= 0.127):
            raise ConfigError(f"ISO-TP STmin must be 0..0.127 s, got {self.st_min}")
        if not 0 <= self.padding <= 255:
            raise ConfigError(f"ISO-TP padding must be a byte, got {self.padding}")
        for name in ("n_bs", "n_cr"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ISO-TP {name} must be a positive number of seconds, got {v}")
        if not 8 <= self.max_rx <= MAX_MESSAGE or self.max_burst < 1 or self.max_wait_frames < 0:
            raise ConfigError("ISO-TP max_rx must be 8..4095, max_burst >= 1, max_wait_frames >= 0")


class IsoTpLink:
    """One end of an ISO-TP connection (one request ID in, one response ID out).

    Feed every frame received on the link's receive ID to :meth:`on_frame`, call :meth:`poll` once per
    tick to get the frames to send, take complete messages with :meth:`recv`, queue messages with
    :meth:`send`.  One transmission at a time, as a UDS server needs: :meth:`send` returns False while
    one is in progress.
    """

    COUNT_NAMES = (
        "rx_messages",
        "tx_messages",
        "rx_malformed",
        "rx_unexpected",
        "rx_wrong_sn",
        "rx_timeout",
        "rx_overflow",
        "tx_timeout",
        "tx_aborted",
        "tx_busy",
    )

    def __init__(self, config: IsoTpConfig | None = None) -> None:
        self.config = config or IsoTpConfig()
        self.counts: dict[str, int] = dict.fromkeys(self.COUNT_NAMES, 0)
        """Events by name: messages in and out, frames dropped (malformed, unexpected, wrong sequence
        number), timeouts (N_Cr, N_Bs), overflow, aborted transmissions, sends refused while busy."""
        self._fc_cts = self._frame(bytes([0x30 | FC_CTS, self.config.block_size, stmin_byte(self.config.st_min)]))
        self._fc_overflow = self._frame(bytes([0x30 | FC_OVERFLOW, 0, 0]))
        self.reset()

    def reset(self) -> None:
        """Abort everything in progress and forget received messages (counts are kept)."""
        self._out: list[bytes] = []
        self._inbox: deque[bytes] = deque(maxlen=4)
        # receive side
        self._rx_buf = bytearray()
        self._rx_len = 0
        self._rx_sn = 0
        self._rx_block = 0
        self._rx_deadline = math.inf
        # transmit side: idle / wait_fc / send_cf
        self._tx_state = "idle"
        self._tx_data = b""
        self._tx_pos = 0
        self._tx_sn = 0
        self._tx_bs = 0
        self._tx_block = 0
        self._tx_stmin = 0.0
        self._tx_next = 0.0
        self._tx_last_cf = -math.inf
        self._tx_deadline = math.inf
        self._tx_waits = 0

    # -- helpers ---------------------------------------------------------------------------------------
    def _frame(self, head: bytes) -> bytes:
        return head + bytes([self.config.padding]) * (8 - len(head))

    @property
    def busy(self) -> bool:
        """A transmission is in progress."""
        return self._tx_state != "idle"

    @property
    def receiving(self) -> bool:
        """A segmented reception is in progress."""
        return self._rx_len > 0

    # -- receive ---------------------------------------------------------------------------------------
    def on_frame(self, data: bytes | bytearray, now: float) -> None:
        """Take the data of one frame received at ``now`` (s).  Never raises."""
        if not data:
            self.counts["rx_malformed"] += 1
            return
        kind = data[0] >> 4
        if kind == SF:
            self._on_single(data)
        elif kind == FF:
            self._on_first(data, now)
        elif kind == CF:
            self._on_consecutive(data, now)
        elif kind == FC:
            self._on_flow_control(data, now)
        else:
            self.counts["rx_malformed"] += 1

    def _deliver(self, message: bytes) -> None:
        self._inbox.append(message)
        self.counts["rx_messages"] += 1

    def _abort_rx(self) -> None:
        self._rx_len = 0
        self._rx_buf = bytearray()
        self._rx_deadline = math.inf

    def _on_single(self, data: bytes | bytearray) -> None:
        n = data[0] & 0x0F
        if n == 0 or n > 7 or len(data) < 1 + n:  # 0: the CAN FD escape; longer than the frame: malformed
            self.counts["rx_malformed"] += 1
            return
        if self.receiving:  # a new message aborts the segmented one in progress (ISO 15765-2 9.8.3)
            self.counts["rx_unexpected"] += 1
            self._abort_rx()
        self._deliver(bytes(data[1 : 1 + n]))

    def _on_first(self, data: bytes | bytearray, now: float) -> None:
        n = ((data[0] & 0x0F) << 8) | (data[1] if len(data) > 1 else 0)
        if len(data) < 8 or n < 8:  # a first frame fills its CAN frame; FF_DL < 8 belongs in a SF (or escape)
            self.counts["rx_malformed"] += 1
            return
        if self.receiving:
            self.counts["rx_unexpected"] += 1
            self._abort_rx()
        if n > self.config.max_rx:
            self.counts["rx_overflow"] += 1
            self._out.append(self._fc_overflow)
            return
        self._rx_buf = bytearray(data[2:8])
        self._rx_len = n
        self._rx_sn = 1
        self._rx_block = 0
        self._rx_deadline = now + self.config.n_cr
        self._out.append(self._fc_cts)

    def _on_consecutive(self, data: bytes | bytearray, now: float) -> None:
        if not self.receiving:
            self.counts["rx_unexpected"] += 1
            return
        if (data[0] & 0x0F) != self._rx_sn:
            self.counts["rx_wrong_sn"] += 1
            self._abort_rx()
            return
        need = self._rx_len - len(self._rx_buf)
        chunk = data[1 : 1 + min(7, need)]
        if len(chunk) < min(7, need):  # a short CF that does not carry what the length promised
            self.counts["rx_malformed"] += 1
            self._abort_rx()
            return
        self._rx_buf += chunk
        if len(self._rx_buf) >= self._rx_len:
            message = bytes(self._rx_buf)
            self._abort_rx()
            self._deliver(message)
            return
        self._rx_sn = (self._rx_sn + 1) & 0x0F
        self._rx_deadline = now + self.config.n_cr
        bs = self.config.block_size
        if bs:
            self._rx_block += 1
            if self._rx_block >= bs:
                self._rx_block = 0
                self._out.append(self._fc_cts)

    def _on_flow_control(self, data: bytes | bytearray, now: float) -> None:
        if self._tx_state != "wait_fc":
            self.counts["rx_unexpected"] += 1
            return
        if len(data) < 3:
            self.counts["rx_malformed"] += 1
            return
        status = data[0] & 0x0F
        if status == FC_CTS:
            self._tx_bs = data[1]
            self._tx_block = 0
            self._tx_stmin = stmin_seconds(data[2])
            self._tx_state = "send_cf"
            # STmin holds between any two CFs, across a block boundary too
            self._tx_next = max(now, self._tx_last_cf + self._tx_stmin)
            self._tx_waits = 0
        elif status == FC_WAIT:
            self._tx_waits += 1
            if self._tx_waits > self.config.max_wait_frames:
                self._abort_tx()
            else:
                self._tx_deadline = now + self.config.n_bs
        else:  # overflow, or a reserved status: the peer cannot take the message (ISO 15765-2 9.6.5.2)
            self._abort_tx()

    def recv(self) -> bytes | None:
        """The oldest complete received message, or None."""
        return self._inbox.popleft() if self._inbox else None

    # -- transmit --------------------------------------------------------------------------------------
    def _abort_tx(self) -> None:
        self.counts["tx_aborted"] += 1
        self._tx_state = "idle"
        self._tx_data = b""
        self._tx_deadline = math.inf

    def send(self, message: bytes, now: float) -> bool:
        """Queue ``message`` (1..4095 bytes) at ``now``; False (counted) while a transmission is in
        progress or for a length ISO-TP cannot carry."""
        n = len(message)
        if self.busy or not 1 <= n <= MAX_MESSAGE:
            self.counts["tx_busy"] += 1
            return False
        self.counts["tx_messages"] += 1
        if n <= 7:
            self._out.append(self._frame(bytes([n]) + message))
            return True
        self._out.append(bytes([0x10 | (n >> 8), n & 0xFF]) + message[:6])
        self._tx_data = bytes(message)
        self._tx_pos = 6
        self._tx_sn = 1
        self._tx_state = "wait_fc"
        self._tx_deadline = now + self.config.n_bs
        self._tx_waits = 0
        self._tx_last_cf = -math.inf
        return True

    def poll(self, now: float) -> list[bytes]:
        """Apply the timeouts at ``now`` and return the frames (8 data bytes each) due to be sent."""
        if self.receiving and now > self._rx_deadline:
            self.counts["rx_timeout"] += 1
            self._abort_rx()
        state = self._tx_state
        if state == "wait_fc" and now > self._tx_deadline:
            self.counts["tx_timeout"] += 1
            self._abort_tx()
        elif state == "send_cf":
            self._send_consecutive(now)
        out, self._out = self._out, []
        return out

    def _send_consecutive(self, now: float) -> None:
        burst = 0
        data = self._tx_data
        while self._tx_state == "send_cf" and now >= self._tx_next - 1e-9 and burst < self.config.max_burst:
            chunk = data[self._tx_pos : self._tx_pos + 7]
            self._out.append(self._frame(bytes([0x20 | self._tx_sn]) + chunk))
            self._tx_last_cf = now
            self._tx_pos += len(chunk)
            self._tx_sn = (self._tx_sn + 1) & 0x0F
            burst += 1
            if self._tx_pos >= len(data):
                self._tx_state = "idle"
                self._tx_data = b""
                return
            if self._tx_bs:
                self._tx_block += 1
                if self._tx_block >= self._tx_bs:
                    self._tx_state = "wait_fc"
                    self._tx_deadline = now + self.config.n_bs
                    return
            if self._tx_stmin > 0:
                # a CF per poll at most: the next one no earlier than STmin from this one
                self._tx_next = now + self._tx_stmin
                return

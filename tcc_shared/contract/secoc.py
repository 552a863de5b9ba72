"""SecOC-style authenticated frames (AUTOSAR SecOC Profile 1 layout): AES-128-CMAC truncated to 24 bits
plus an 8-bit truncated freshness value, appended to the DBC payload.

E2E (CRC + alive counter) protects against a faulty but honest sender; its CRC and data IDs are public,
so any node can build frames the receiver accepts.  A MAC over a secret key and a freshness value
defends spoofing and replay (not denial of service: a flood still costs bus time and CPU).

Frame layout of an authenticated message (the DBC says which, attribute ``SecOCKeyId`` > 0, and how long
the frame is, ``SecOCFrameLength``)::

    [ DBC payload (E2E CRC, counter, signals) | FV (1 byte) | MAC (3 bytes) | 0-padding to the CAN FD length ]

* **MAC** = the first 3 bytes of AES-128-CMAC(key[key ID], data ID low, data ID high, DBC payload,
  full freshness value as 4 bytes big-endian).
* **Freshness**: a 32-bit message counter per message, +1 per frame sent, kept by both ends; the low 8
  bits travel.  The receiver takes the smallest value above the last accepted one whose low byte matches
  and tries it and the next ``LOOKAHEAD_EPOCHS - 1`` values 256 apart (up to 1023 lost frames), accepting
  the first that authenticates: a replayed frame never does, because its MAC was made with a freshness
  value at or below the last accepted one.
* **Resync rule**: after ``RESYNC_AFTER`` authentication failures in a row (a gap of more frames than the
  look-ahead, a receiver started after its sender), the receiver searches ``RESYNC_EPOCHS`` further epochs
  ahead for the next frame -- forward only, so a replay still cannot pass -- at most once per
  ``resync_interval`` s, so a flood of bad frames cannot make it search on every frame.  A sender must never
  reuse a freshness value: when it restarts, the receiver restarts too (both start at 0) or the sender
  continues from a stored value.

Keys come from a file (:func:`load_keys`): one ``KEY_ID HEX`` pair per line (32 hex digits, AES-128),
``#`` comments.  A :class:`KeyRing` never shows its keys (``repr``, errors and logs name key IDs only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from tcc_shared.errors import ConfigError

MAC_BYTES = 3
"""24-bit truncated MAC (SecOC Profile 1)."""
FV_BYTES = 1
"""8-bit truncated freshness value."""
TRAILER = FV_BYTES + MAC_BYTES
FV_MODULO = 1 << (8 * FV_BYTES)
FV_MAX = (1 << 32) - 1
LOOKAHEAD_EPOCHS = 4
RESYNC_AFTER = 8
RESYNC_EPOCHS = 64
CANFD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def frame_length(payload_length: int) -> int:
    """Bytes of the authenticated frame: payload + trailer, rounded up to a CAN FD length above 8."""
    n = payload_length + TRAILER
    return next(x for x in CANFD_LENGTHS if x >= n)


class KeyRing:
    """AES-128 keys by key ID, each with its CMAC context prepared once (the per-frame cost is the copy
    and the two AES blocks, not the key schedule)."""

    __slots__ = ("_keys",)

    def __init__(self, keys: dict[int, bytes]) -> None:
        try:
            from cryptography.hazmat.primitives.ciphers import algorithms
            from cryptography.hazmat.primitives.cmac import CMAC
        except ImportError as exc:  # pragma: no cover - the package is a dependency
            raise ConfigError("SecOC needs the 'cryptography' package (pip install cryptography)") from exc
        self._keys = {}
        for key_id, key in keys.items():
            if not (isinstance(key_id, int) and 1 <= key_id <= 255):
                raise ConfigError(f"SecOC key ID must be 1..255, got {key_id!r}")
            if len(key) != 16:
                raise ConfigError(f"SecOC key {key_id}: AES-128 needs 16 bytes, got {len(key)}")
            self._keys[key_id] = CMAC(algorithms.AES(bytes(key)))

    def __repr__(self) -> str:
        return f"KeyRing(key IDs {sorted(self._keys)})"

    def __contains__(self, key_id: object) -> bool:
        return key_id in self._keys

    @property
    def key_ids(self) -> tuple[int, ...]:
        return tuple(sorted(self._keys))

    def mac(self, key_id: int, data_id: int, payload: bytes | bytearray, fv: int) -> bytes:
        """The truncated MAC (``MAC_BYTES``) of ``payload`` with full freshness value ``fv``."""
        c = self._keys[key_id].copy()
        c.update(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)) + bytes(payload) + (fv & FV_MAX).to_bytes(4, "big"))
        return c.finalize()[:MAC_BYTES]


def load_keys(path: str | Path) -> KeyRing:
    """Read a key file (``KEY_ID HEX`` per line).  Errors name the file and line, never a key."""
    p = Path(path)
    try:
        text = p.read_text(encoding="ascii")
    except FileNotFoundError:
        raise ConfigError(f"SecOC key file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read SecOC key file {p}: {type(exc).__name__}") from None
    keys: dict[int, bytes] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2 or not parts[0].isdigit():
            raise ConfigError(f"SecOC key file {p}, line {n}: expected 'KEY_ID HEX' (32 hex digits)")
        try:
            key = bytes.fromhex(parts[1])
        except ValueError:
            raise ConfigError(f"SecOC key file {p}, line {n}: the key is not hexadecimal") from None
        if len(key) != 16:
            raise ConfigError(f"SecOC key file {p}, line {n}: AES-128 needs 32 hex digits")
        key_id = int(parts[0])
        if key_id in keys:
            raise ConfigError(f"SecOC key file {p}, line {n}: key ID {key_id} given twice")
        keys[key_id] = key
    if not keys:
        raise ConfigError(f"SecOC key file {p} holds no key")
    return KeyRing(keys)


class SecOCSender:
    """Appends freshness and MAC to payloads of one message; the full freshness value is kept here."""

    __slots__ = ("data_id", "fv", "key_id", "keys", "length")

    def __init__(self, keys: KeyRing, key_id: int, data_id: int, length: int, initial_fv: int = 0) -> None:
        self.keys, self.key_id, self.data_id, self.length = keys, key_id, data_id, length
        self.fv = initial_fv

    def protect(self, payload: bytes | bytearray) -> bytes:
        fv = self.fv
        self.fv = fv + 1 if fv < FV_MAX else fv
        mac = self.keys.mac(self.key_id, self.data_id, payload, fv)
        out = bytes(payload) + bytes((fv % FV_MODULO,)) + mac
        return out + bytes(self.length - len(out))


@dataclass
class SecOCReceiver:
    """Verifies one message's frames: freshness reconstruction, look-ahead and the resync rule."""

    keys: KeyRing
    key_id: int
    data_id: int
    payload_length: int
    resync_interval: float = 0.1
    last_fv: int = -1
    failures_in_row: int = 0
    last_resync: float = -math.inf
    resyncs: int = 0
    counts: dict[str, int] = field(default_factory=lambda: {"ok": 0, "bad_mac": 0})

    def reset(self) -> None:
        self.last_fv = -1
        self.failures_in_row = 0
        self.last_resync = -math.inf

    def _first_candidate(self, tfv: int) -> int:
        base = self.last_fv + 1
        return base + ((tfv - base) % FV_MODULO)

    def verify(self, data: bytes | bytearray, now: float) -> bool:
        """Whether ``data`` (the whole frame) authenticates with a freshness value above the last one."""
        n = self.payload_length
        payload = data[:n]
        tfv = data[n]
        mac = bytes(data[n + 1 : n + 1 + MAC_BYTES])
        first = self._first_candidate(tfv)
        epochs = LOOKAHEAD_EPOCHS
        if self.failures_in_row >= RESYNC_AFTER and now - self.last_resync >= self.resync_interval:
            self.last_resync = now
            epochs = LOOKAHEAD_EPOCHS + RESYNC_EPOCHS
        mac_of = self.keys.mac
        for j in range(epochs):
            fv = first + j * FV_MODULO
            if fv > FV_MAX:
                break
            if mac_of(self.key_id, self.data_id, payload, fv) == mac:
                if j >= LOOKAHEAD_EPOCHS:
                    self.resyncs += 1
                self.last_fv = fv
                self.failures_in_row = 0
                self.counts["ok"] += 1
                return True
        self.failures_in_row += 1
        self.counts["bad_mac"] += 1
        return False

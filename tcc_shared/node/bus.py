"""Opening buses and logs the way python-can users expect, with errors a user can act on.

Log time base (one per file): every frame a log holds carries seconds since the Unix epoch, as python-can
and can-utils expect.  Real-time runs stamp their frames on the epoch already (the scheduler anchors its
monotonic clock at the wall-clock time it starts); simulated-time runs (lockstep, ``tcc-study run``) open
their log with ``simulated=True``: a frame at simulated time t is written at :data:`SIM_START_EPOCH` + t.
Direction markers (T/R, Tx/Rx) come from ``Message.is_rx``, which the scheduler sets from the node's point
of view: frames it sent are ``is_rx=False``, frames it received ``is_rx=True``.

Own frames: a node never receives the frames it sent (python-can's default, ``receive_own_messages=False``,
what SocketCAN and ``virtual`` do).  ``udp_multicast`` cannot keep to that by itself -- the group's loopback,
which the other processes on the host need, hands every datagram back to the socket that sent it -- so
:func:`open_bus` drops those echoes there (:class:`OwnEchoFilter`).
"""

from __future__ import annotations

import errno
import os
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus

from tcc_shared.errors import BusError, ConfigError

LOG_SUFFIXES = (".log", ".asc", ".blf", ".trc", ".csv", ".txt", ".mf4", ".db")


def open_bus(
    interface: str | None = None, channel: str | None = None, bitrate: int | None = None, **kwargs: Any
) -> can.BusABC:
    """``can.Bus`` with python-can's own configuration lookup (config file, ``CAN_INTERFACE``,
    ``CAN_CHANNEL``) for whatever is not given.  Raises :class:`BusError` with a one-line reason."""
    options: dict[str, Any] = dict(kwargs)
    if interface is not None:
        options["interface"] = interface
    if channel is not None:
        options["channel"] = channel
    if bitrate is not None:
        if not (isinstance(bitrate, int) and 10_000 <= bitrate <= 8_000_000):
            raise ConfigError(f"bitrate must be a whole number of bit/s in 10000..8000000, got {bitrate!r}")
        options["bitrate"] = bitrate
    if "interface" not in options and not _python_can_configured():
        raise ConfigError(
            "no CAN interface given: use --interface (e.g. --interface socketcan --channel vcan0), set "
            f"CAN_INTERFACE, or write a python-can config file ({' or '.join(can.util.CONFIG_FILES)}) "
            "with a [default] section naming the interface"
        )
    if options.get("interface") in (None, "virtual"):
        options.setdefault("preserve_timestamps", True)
    if options.get("interface") != "socketcan":
        # only SocketCAN filters in the kernel; python-can filters every other interface in recv(), whose
        # timeout=0 poll returns None at the first frame filtered out, so a node draining its queue with
        # it would fall behind a flood -- the Receiver classifies and drops unknown IDs itself instead
        options.pop("can_filters", None)
    if options.get("interface") == "socketcan":
        if not options.get("channel"):
            raise ConfigError("--channel is required with the socketcan interface (e.g. vcan0 or can0)")
        options.pop("bitrate", None)  # SocketCAN bitrate is set with `ip link`, not per socket
    try:
        bus = can.Bus(**options)
    except can.CanInterfaceNotImplementedError as exc:
        if options.get("interface") == "socketcan" and _no_kernel_can(exc):
            raise BusError(_NO_CAN_HINT) from exc
        raise BusError(f"CAN interface not available: {exc}") from exc
    except can.CanInitializationError as exc:
        raise BusError(f"cannot open CAN bus {options.get('interface')}:{options.get('channel')}: {exc}") from exc
    except (OSError, ValueError, TypeError, ImportError, NotImplementedError) as exc:
        if options.get("interface") == "socketcan" and _no_kernel_can(exc):
            raise BusError(_NO_CAN_HINT) from exc
        iface = options.get("interface", "(from python-can config)")
        chan = options.get("channel", "(none)")
        raise BusError(f"cannot open CAN bus interface={iface} channel={chan}: {exc}") from exc
    if isinstance(bus, UdpMulticastBus):
        try:
            drop_own_echoes(bus)
        except BusError:
            bus.shutdown()
            raise
    return bus


class OwnEchoFilter:
    """Stands in for ``UdpMulticastBus``'s datagram socket handler (python-can 4.x, ``bus._multicast``):
    remembers every datagram the bus sends and drops its loopback copy when it comes back, so the node
    neither processes nor counts its own frames.

    A datagram is the msgpack of the whole frame, the sender's timestamp included, so its bytes identify
    the frame; another node's frame with the same bytes would need the same ID, data and timestamp to the
    last bit.  Each datagram sent cancels one copy received, the oldest first (the loopback keeps a
    socket's order; copies the socket dropped on overflow are skipped).  At most ``keep`` datagrams are
    remembered: a node that reads nothing for that long does not grow without bound."""

    def __init__(self, inner: Any, keep: int = 4096) -> None:
        self._inner = inner
        self._sent: deque[bytes] = deque()
        self._pending: Counter[bytes] = Counter()
        self._keep = keep
        self.echoes_dropped = 0

    def send(self, data: bytes, timeout: float | None = None) -> None:
        self._sent.append(data)
        self._pending[data] += 1
        if len(self._sent) > self._keep:
            self._forget(self._sent.popleft())
        self._inner.send(data, timeout)

    def _forget(self, data: bytes) -> None:
        n = self._pending[data] - 1
        if n > 0:
            self._pending[data] = n
        else:
            del self._pending[data]

    def recv(self, timeout: float | None) -> tuple[bytes, Any, float] | None:
        """The next datagram that is not an echo of this bus's own, waiting up to ``timeout`` s in all
        (None: no limit).  Echoes are consumed here, so ``recv(timeout=0)`` does not stop at one (the
        reason :func:`open_bus` drops ``can_filters`` off SocketCAN)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        wait = timeout
        while True:
            result = self._inner.recv(wait)
            if not result:
                return None
            data = result[0]
            if data not in self._pending:
                return result
            while True:  # the oldest pending datagram is normally this one; older ones lost their copy
                old = self._sent.popleft()
                self._forget(old)
                if old == data:
                    break
            self.echoes_dropped += 1
            if deadline is not None:
                wait = max(0.0, deadline - time.monotonic())

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def drop_own_echoes(bus: can.BusABC) -> OwnEchoFilter:
    """Make a python-can ``udp_multicast`` bus drop the copies of its own frames that the multicast
    loopback hands back (python-can offers ``receive_own_messages=True`` only, unsupported there, and no
    way to recognise its own frames after unpacking)."""
    inner = getattr(bus, "_multicast", None)
    if inner is None:
        raise BusError("udp_multicast: this python-can version has no datagram handler to filter own frames in")
    if isinstance(inner, OwnEchoFilter):
        return inner
    echo_filter = OwnEchoFilter(inner)
    bus._multicast = echo_filter  # type: ignore[attr-defined]
    return echo_filter


_NO_CAN_HINT = (
    "this kernel has no SocketCAN support (AF_CAN unavailable): load it with `sudo modprobe vcan` and create "
    "vcan0 (`sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0`), or run the command inside "
    "tools/vcan-sandbox"
)


def _no_kernel_can(exc: BaseException | None) -> bool:
    """Whether opening socketcan failed because the kernel has no CAN at all (errno 97: no AF_CAN)."""
    seen = 0
    while exc is not None and seen < 5:
        if isinstance(exc, OSError) and exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return True
        if "Address family not supported" in str(exc):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def _python_can_configured() -> bool:
    """Whether python-can's own configuration (``CAN_INTERFACE`` or a config file) names an interface."""
    if os.environ.get("CAN_INTERFACE"):
        return True
    try:
        config = can.util.load_config()
    except can.CanInterfaceNotImplementedError as exc:
        return "None" not in str(exc)  # python-can's words for "no interface configured anywhere"
    except Exception:  # a broken config file: let can.Bus report it in its own words
        return True
    return bool(config.get("interface"))


def check_log_path(path: str | Path) -> Path:
    """Validate a log file name before anything is opened."""
    p = Path(path)
    if p.suffix.lower() not in LOG_SUFFIXES:
        raise ConfigError(f"log file {p}: unknown format {p.suffix!r}; use one of {', '.join(LOG_SUFFIXES)}")
    if not p.parent.exists():
        raise ConfigError(f"log file {p}: folder {p.parent} does not exist")
    return p


class EpochLogger(can.Listener):
    """A python-can writer whose frames carry simulated time: each is written (as a copy, the frame
    itself untouched) at ``start_epoch + msg.timestamp``, so the file has one epoch-anchored time base
    (candump/canplayer, ``log2asc`` and the ``.asc`` header's date all expect seconds since the epoch)."""

    def __init__(self, writer: can.Listener, start_epoch: float) -> None:
        self.writer = writer
        self.start_epoch = float(start_epoch)

    def on_message_received(self, msg: can.Message) -> None:
        self.writer.on_message_received(
            can.Message(
                timestamp=self.start_epoch + (msg.timestamp or 0.0),
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=msg.channel,
                dlc=msg.dlc,
                data=msg.data,
                is_fd=msg.is_fd,
                is_rx=msg.is_rx,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
                check=False,
            )
        )

    def on_error(self, exc: Exception) -> None:
        self.writer.on_error(exc)

    def stop(self) -> None:
        self.writer.stop()


SIM_START_EPOCH = 1767225600.0
"""2026-01-01T00:00:00Z: where a simulated-time log's t = 0 is written.  Fixed, so that a seeded run gives a
byte-identical trace, and so that the logs of the two processes of a lockstep run line up."""


def open_logger(path: str | Path, simulated: bool = False, start_epoch: float = SIM_START_EPOCH) -> can.Listener:
    """A python-can writer chosen by extension (``.log`` = candump -L).

    ``simulated``: the frames carry simulated time (s from the start of the run, lockstep); each is written
    at ``start_epoch + t``.  Otherwise the frames are already on the epoch (real time)."""
    p = check_log_path(path)
    try:
        writer = can.Logger(str(p))
    except (ImportError, NotImplementedError) as exc:  # an optional writer's package is missing
        raise ConfigError(f"cannot write {p}: {str(exc).rstrip('.')}{_install_hint(p)}") from exc
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot open log file {p}: {exc}{_install_hint(p)}") from exc
    return EpochLogger(writer, start_epoch) if simulated else writer


def _install_hint(p: Path) -> str:
    return " (.mf4 needs asammdf: pip install 'python-can[mf4]')" if p.suffix.lower() == ".mf4" else ""

"""Opening buses and logs the way python-can users expect, with errors a user can act on."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can

from tcu.errors import BusError, ConfigError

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
    if options.get("interface") in (None, "virtual"):
        options.setdefault("preserve_timestamps", True)
    if options.get("interface") == "socketcan":
        if not options.get("channel"):
            raise ConfigError("--channel is required with the socketcan interface (e.g. vcan0 or can0)")
        options.pop("bitrate", None)  # SocketCAN bitrate is set with `ip link`, not per socket
    try:
        return can.Bus(**options)
    except can.CanInterfaceNotImplementedError as exc:
        raise BusError(f"CAN interface not available: {exc}") from exc
    except can.CanInitializationError as exc:
        raise BusError(f"cannot open CAN bus {options.get('interface')}:{options.get('channel')}: {exc}") from exc
    except (OSError, ValueError, TypeError, ImportError, NotImplementedError) as exc:
        iface = options.get("interface", "(from python-can config)")
        chan = options.get("channel", "(none)")
        raise BusError(f"cannot open CAN bus interface={iface} channel={chan}: {exc}") from exc


def check_log_path(path: str | Path) -> Path:
    """Validate a log file name before anything is opened."""
    p = Path(path)
    if p.suffix.lower() not in LOG_SUFFIXES:
        raise ConfigError(f"log file {p}: unknown format {p.suffix!r}; use one of {', '.join(LOG_SUFFIXES)}")
    if not p.parent.exists():
        raise ConfigError(f"log file {p}: folder {p.parent} does not exist")
    return p


def open_logger(path: str | Path) -> can.Listener:
    """A python-can writer chosen by extension (``.log`` = candump -L)."""
    p = check_log_path(path)
    try:
        return can.Logger(str(p))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot open log file {p}: {exc}") from exc

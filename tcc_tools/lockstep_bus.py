"""An in-process CAN bus for lockstep runs, registered as the python-can interface ``tcc-lockstep``.

    bus = can.Bus(interface="tcc-lockstep", channel="rig-0")

Every bus opened on the same channel in the same process sees the frames the others send, in send
order, like python-can's ``virtual`` interface, with three differences that make it cheap enough for
the 1 ms lockstep loop:

* **The frame is shared, not copied.**  :meth:`LockstepBus.send` appends the sender's own
  :class:`can.Message` to one deque per receiver; no deep copy, no queue lock, no per-frame logging.
  A receiver gets that object as the sender left it (timestamp, ``channel`` and ``is_rx`` unchanged:
  the timestamps are the sender's, as ``virtual`` with ``preserve_timestamps=True``).  A node must
  therefore not change a frame's data in place after sending it, nor a received frame's data.
  :func:`tcc_shared.node.scheduler.deliver` re-stamps received frames, which is harmless in lockstep: every
  participant is stamped with the same simulated time.
* **Filters act at the sender**, as a kernel's acceptance filter does: a frame that matches none of a
  receiver's ``can_filters`` never enters its queue, so ``recv(timeout=0)`` returns the next *matching*
  frame (python-can's generic ``recv`` returns None at the first filtered one).
* **No clock in the hot path.**  ``recv`` pops the queue when it holds a frame; only an empty queue
  with a non-zero timeout waits, on a condition the senders notify only while someone is waiting.

Sending and receiving from several threads is safe (``deque.append``/``popleft`` are atomic), so the
real-time scheduler runs on it too; the bus exists only inside one process -- separate processes talk
over SocketCAN or ``udp_multicast``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import can
from can.typechecking import CanFilters, Channel

__all__ = ["LockstepBus"]


class _Channel:
    """The buses on one channel, and the condition an empty receiver waits on."""

    __slots__ = ("buses", "cond", "waiting")

    def __init__(self) -> None:
        self.buses: list[LockstepBus] = []
        self.cond = threading.Condition()
        self.waiting = 0


_channels: dict[Channel, _Channel] = {}
_channels_lock = threading.Lock()


class LockstepBus(can.BusABC):
    """One participant of an in-process lockstep channel (see the module doc).

    Parameters
    ----------
    channel
        Any hashable name; buses with equal names share frames.
    can_filters
        python-can acceptance filters, applied when a frame is sent.
    receive_own_messages
        Also queue this bus's own frames for itself.
    **kwargs
        Accepted and ignored (e.g. ``preserve_timestamps``, ``bitrate``), so that options meant for
        ``virtual`` open this interface unchanged.
    """

    def __init__(
        self,
        channel: Channel = "tcc-lockstep-0",
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        self.channel_id = channel
        self.channel_info = f"tcc-lockstep channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self._queue: deque[can.Message] = deque()
        self._targets: tuple[deque[can.Message], ...] = ()
        self._filtered_targets: tuple[tuple[LockstepBus, deque[can.Message]], ...] = ()
        self._open = True
        self._can_protocol = can.CanProtocol.CAN_FD  # carries classic and FD frames alike
        with _channels_lock:
            self._channel = _channels.setdefault(channel, _Channel())
            self._channel.buses.append(self)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self._rewire()

    # -- wiring ------------------------------------------------------------------------------------
    def _rewire(self) -> None:
        """Recompute every sender's receiver lists on this channel (a bus joined, left or refiltered)."""
        with _channels_lock:
            buses = list(self._channel.buses)
        for sender in buses:
            plain, filtered = [], []
            for rx in buses:
                if rx is sender and not sender.receive_own_messages:
                    continue
                if getattr(rx, "_filters", None) is None:
                    plain.append(rx._queue)
                else:
                    filtered.append((rx, rx._queue))
            sender._targets = tuple(plain)
            sender._filtered_targets = tuple(filtered)

    def _apply_filters(self, filters: CanFilters | None) -> None:
        # filters act at the senders, so they must learn about the change
        if hasattr(self, "_channel"):
            self._rewire()

    # -- I/O ---------------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue ``msg`` itself (not a copy) for every other bus on the channel whose filters match.

        Raises
        ------
        can.CanOperationError
            The bus is shut down.
        """
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        for q in self._targets:
            q.append(msg)
        for rx, q in self._filtered_targets:
            if rx._matches_filters(msg):
                q.append(msg)
        ch = self._channel
        if ch.waiting:
            with ch.cond:
                ch.cond.notify_all()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The oldest queued frame; with an empty queue wait up to ``timeout`` s (None: forever).

        Raises
        ------
        can.CanOperationError
            The bus is shut down.
        """
        q = self._queue
        if q:
            return q.popleft()
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        if timeout is not None and timeout <= 0.0:
            return None
        return self._wait(timeout)

    def _wait(self, timeout: float | None) -> can.Message | None:
        q, ch = self._queue, self._channel
        deadline = None if timeout is None else time.monotonic() + timeout
        with ch.cond:
            ch.waiting += 1
            try:
                while not q and self._open:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0.0:
                        return None
                    ch.cond.wait(left)
            finally:
                ch.waiting -= 1
        return q.popleft() if q else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True  # filtered at the sender

    def pending(self) -> int:
        """Frames queued for this bus."""
        return len(self._queue)

    def shutdown(self) -> None:
        """Leave the channel (the last bus removes it); further sends raise."""
        if self._open:
            self._open = False
            with _channels_lock:
                self._channel.buses.remove(self)
                if not self._channel.buses:
                    _channels.pop(self.channel_id, None)
            self._rewire()
            with self._channel.cond:
                self._channel.cond.notify_all()
        super().shutdown()

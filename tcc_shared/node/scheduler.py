"""Schedulers: the only code that reads the clock.

* :class:`RealtimeScheduler` -- a fixed-period loop on drift-free monotonic deadlines
  (``due += period``, as python-can's broadcast manager and openpilot's Ratekeeper).  A stall skips the
  missed ticks instead of bursting to catch up, counts them, and the node gets the real elapsed time.
* :func:`deliver` / :class:`LockstepScheduler` -- simulated time: one tick per received trigger frame
  (the TCU ticks on each sensor sample), time = samples x period.  Deterministic, faster than real time.
* :func:`deliver_in_process` / :func:`send_in_process` -- the same delivery for a loop whose every node
  and bus live in one process (``tcc_tools.runner``): no clock reads, no error handling per frame.

Nodes have ``on_frame(msg, now)`` and ``tick(now) -> frames``; nothing below reads a clock.

Frames handed to listeners (logs, recorders) are marked from the node's point of view: sent ones
``is_rx=False``, received ones ``is_rx=True`` (SocketCAN marks every frame from the local host as not
received, which on vcan0 is every frame).  Their timestamps are on one base per run: simulated time in
lockstep (a log adds its start epoch, :func:`tcc_shared.node.bus.open_logger`), the epoch in real time.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import can


class Node(Protocol):
    def on_frame(self, msg: can.Message, now: float) -> Any: ...

    def tick(self, now: float) -> list[can.Message]: ...

    def report_bus_error(self, now: float) -> None: ...

    def report_overruns(self, missed: int) -> None: ...


@dataclass
class TickStats:
    """Compute time per tick (s), kept as a bounded reservoir, plus counts."""

    samples: list[float] = field(default_factory=list)
    ticks: int = 0
    missed: int = 0
    send_failures: int = 0
    limit: int = 200_000

    def add(self, seconds: float) -> None:
        self.ticks += 1
        if len(self.samples) < self.limit:
            self.samples.append(seconds)

    def median_us(self) -> float:
        return statistics.median(self.samples) * 1e6 if self.samples else float("nan")

    def p99_us(self) -> float:
        if not self.samples:
            return float("nan")
        s = sorted(self.samples)
        return s[min(len(s) - 1, int(0.99 * len(s)))] * 1e6


def send_all(
    bus: can.BusABC,
    node: Node,
    frames: Iterable[can.Message],
    now: float,
    listeners: Iterable[can.Listener] = (),
    stats: TickStats | None = None,
    timestamp: float | None = None,
) -> None:
    """Send frames; a failed send is counted and reported to the node (bus error), never raised.

    Each frame is stamped ``timestamp`` (default ``now``: the node's time base) and marked transmitted."""
    stamp = now if timestamp is None else timestamp
    for msg in frames:
        msg.timestamp = stamp
        msg.is_rx = False
        try:
            bus.send(msg)
        except (can.CanError, OSError, ValueError):
            node.report_bus_error(now)
            if stats is not None:
                stats.send_failures += 1
            continue
        for listener in listeners:
            listener.on_message_received(msg)


def _feed(node: Node, listeners: Iterable[can.Listener], msg: can.Message, now: float) -> None:
    """One received frame to the node, then to the listeners (logs, recorders), marked received."""
    node.on_frame(msg, now)
    msg.is_rx = True
    for listener in listeners:
        listener.on_message_received(msg)


def deliver(
    bus: can.BusABC,
    node: Node,
    now: float,
    listeners: Iterable[can.Listener] = (),
    timestamp: float | None = None,
    until: Callable[[can.Message], bool] | None = None,
    timeout: float = 0.0,
    restamp: Callable[[can.Message, float], None] | None = None,
) -> int:
    """Feed every pending frame of ``bus`` to ``node``.  With ``until``, keep waiting (up to ``timeout``
    s of wall time, blocking in ``recv``) until a frame satisfying it arrived.  Returns frames fed.

    ``timestamp`` overwrites each frame's timestamp (simulated time); ``restamp(msg, now)`` instead
    corrects it in place (the real-time scheduler's one time base)."""
    n = 0
    waiting = until is not None
    deadline = time.monotonic() + timeout
    while True:
        wait = max(0.0, deadline - time.monotonic()) if waiting else 0.0
        try:
            msg = bus.recv(timeout=wait)
        except (can.CanError, OSError):
            node.report_bus_error(now)
            msg = None
        if msg is None:
            if not waiting or time.monotonic() >= deadline:
                return n
            continue
        if timestamp is not None:
            msg.timestamp = timestamp
        elif restamp is not None:
            restamp(msg, now)
        _feed(node, listeners, msg, now)
        n += 1
        if waiting and until is not None and until(msg):
            waiting = False


def deliver_in_process(bus: can.BusABC, node: Node, now: float) -> int:
    """Feed every queued frame of an in-process bus to ``node``, stamped ``now`` and marked received.

    For a lockstep loop in one process (``tcc-lockstep`` or python-can's ``virtual``): no clock is read
    and no error is caught per frame, since an in-process ``recv(timeout=0)`` returns at once and raises
    only on a bus that was shut down.  Otherwise :func:`deliver` with ``timestamp=now`` and no
    listeners.  Returns the number of frames fed."""
    recv, on_frame = bus.recv, node.on_frame
    n = 0
    msg = recv(0.0)
    while msg is not None:
        msg.timestamp = now
        on_frame(msg, now)
        msg.is_rx = True
        n += 1
        msg = recv(0.0)
    return n


def send_in_process(
    bus: can.BusABC, frames: Iterable[can.Message], now: float, record: Callable[[can.Message], Any]
) -> None:
    """Send ``frames`` on an in-process bus, each stamped ``now`` and marked transmitted, then handed to
    ``record`` (e.g. ``list.append``; the frame itself, so it must not change afterwards).

    :func:`send_all` for a lockstep loop in one process: an in-process ``send`` fails only on a bus
    that was shut down, so a failure is raised instead of reported to the node."""
    send = bus.send
    for msg in frames:
        msg.timestamp = now
        msg.is_rx = False
        send(msg)
        record(msg)


class RealtimeScheduler:
    """Run ``node`` every ``period`` s against ``bus`` until ``stop`` is set or ``duration`` elapsed.

    The node sees ``now`` = seconds since :meth:`run` started (monotonic).  Frames carry epoch time, the
    time base python-can documents for ``Message.timestamp``: sent frames ``epoch0 + now``, with
    ``epoch0`` the wall clock when the loop started; received frames keep the interface's timestamp
    when it is on that base (within ``EPOCH_TOLERANCE`` s) and get ``epoch0 + now`` when it is not (an
    adapter counting from its own power-up, a peer's relative clock), so a log has one time base.
    """

    EPOCH_TOLERANCE = 5.0

    def __init__(
        self,
        bus: can.BusABC,
        node: Node,
        period: float = 1e-3,
        listeners: Iterable[can.Listener] = (),
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.bus = bus
        self.node = node
        self.period = period
        self.listeners = list(listeners)
        self.clock = clock
        self.wall_clock = wall_clock
        self.stop = threading.Event()
        self.stats = TickStats()
        self.start_time = 0.0
        self.epoch0 = 0.0
        self.restamped = 0
        """Received frames whose interface timestamp was not on the epoch base (re-stamped)."""

    def now(self) -> float:
        return self.clock() - self.start_time

    def restamp(self, msg: can.Message, now: float) -> None:
        """Put a received frame's timestamp on the run's epoch base (see the class doc)."""
        t = self.epoch0 + now
        ts = msg.timestamp
        if not (ts == ts and abs(ts - t) <= self.EPOCH_TOLERANCE):  # also NaN
            msg.timestamp = t
            self.restamped += 1

    def run(self, duration: float | None = None) -> TickStats:
        # Clock reads are kept to three per tick plus one per received frame: on a platform where a system
        # call is expensive (User-Mode Linux: ~60 us each) they are a large part of the budget.
        period, clock, stats = self.period, self.clock, self.stats
        self.start_time = start = clock()
        self.epoch0 = epoch0 = self.wall_clock()
        set_epoch = getattr(self.node, "set_frame_epoch", None)
        if set_epoch is not None:  # the node judges each frame's age from its timestamp (STALE after a stall)
            set_epoch(epoch0)
        restamp = self.restamp
        due = now = 0.0
        drained = True  # the last recv found the queue empty
        while not self.stop.is_set():
            if duration is not None and now >= duration:
                break
            if now < due:
                # wait for frames until the deadline (recv blocks, so no busy loop)
                try:
                    msg = self.bus.recv(timeout=due - now)
                except (can.CanError, OSError):
                    # a failing interface is the node's to judge (bus error -> safe state), never a crash;
                    # wait out the tick instead of retrying at once
                    self.node.report_bus_error(now)
                    msg = None
                    time.sleep(max(0.0, due - now))
                now = clock() - start
                drained = msg is None
                if msg is not None:
                    restamp(msg, now)
                    _feed(self.node, self.listeners, msg, now)
                continue
            late = now - due
            if late >= period:
                missed = int(late // period)
                self.node.report_overruns(missed)
                stats.missed += missed
                due += missed * period  # skip, do not burst
            if not drained:
                # no recv has seen the queue empty since the last tick (an overrun left no time to wait, or a
                # frame arrived just at the deadline): read what queued up first, so that a node which runs
                # behind still sees all of its input -- a sensor frame queued behind another is not "late"
                deliver(self.bus, self.node, now, self.listeners, restamp=restamp)
                now = clock() - start
            frames = self.node.tick(now)
            stats.add(clock() - start - now)
            send_all(self.bus, self.node, frames, now, self.listeners, stats, timestamp=epoch0 + now)
            due += period
            drained = False
            now = clock() - start
        return stats


class LockstepScheduler:
    """Tick ``node`` once per received frame with ID ``trigger_id``; time = ticks x period.

    ``announce`` gives frames to repeat every 0.2 s until the first trigger arrives, so that a peer which
    starts later and waits for us (the lockstep emulator) sees that we are there.
    """

    def __init__(
        self,
        bus: can.BusABC,
        node: Node,
        trigger_id: int,
        period: float = 1e-3,
        listeners: Iterable[can.Listener] = (),
        idle_timeout: float = 2.0,
        announce: Callable[[float], list[can.Message]] | None = None,
    ) -> None:
        self.bus = bus
        self.node = node
        self.trigger_id = trigger_id
        self.period = period
        self.listeners = list(listeners)
        self.idle_timeout = idle_timeout
        self.announce = announce
        self.stop = threading.Event()
        self.stats = TickStats()
        self.sim_time = 0.0
        self._triggered = False

    def _is_trigger(self, m: can.Message) -> bool:
        hit = m.arbitration_id == self.trigger_id and not m.is_error_frame
        self._triggered |= hit
        return hit

    def _wait_first(self, first_timeout: float) -> bool:
        deadline = time.monotonic() + first_timeout
        while not self.stop.is_set() and time.monotonic() < deadline:
            if self.announce is not None:
                send_all(self.bus, self.node, self.announce(0.0), 0.0, self.listeners)
            deliver(
                self.bus,
                self.node,
                0.0,
                self.listeners,
                timestamp=0.0,
                until=self._is_trigger,
                timeout=min(0.2, max(deadline - time.monotonic(), 0.0)),
            )
            if self._triggered:
                return True
        return False

    def run(self, duration: float | None = None, first_timeout: float = 30.0) -> TickStats:
        k = 0
        while not self.stop.is_set():
            now = k * self.period
            if duration is not None and now >= duration:
                break
            self._triggered = False
            if k == 0:
                if not self._wait_first(first_timeout):
                    break
            else:
                deliver(
                    self.bus,
                    self.node,
                    now,
                    self.listeners,
                    timestamp=now,
                    until=self._is_trigger,
                    timeout=self.idle_timeout,
                )
                if not self._triggered:
                    break  # the peer went quiet: lockstep ends
            t0 = time.perf_counter()
            frames = self.node.tick(now)
            self.stats.add(time.perf_counter() - t0)
            send_all(self.bus, self.node, frames, now, self.listeners, self.stats)
            self.sim_time = now
            k += 1
        return self.stats

"""udp_multicast hands a node its own frames back (the group's loopback); :func:`tcc_shared.node.bus.open_bus` drops
them, so a TCU neither processes nor counts its own sends.  Measured on a real multicast group on this
host; skipped only when the group does not carry a frame between two sockets here."""

from __future__ import annotations

import random
import time
from typing import Any

import can
import pytest

from tcc_shared.contract.codec import Classification, Contract, Transmitter
from tcc_shared.errors import BusError
from tcc_shared.node.bus import OwnEchoFilter, open_bus
from tcc_shared.node.scheduler import deliver, send_all
from tcu.service import TcuConfig, TcuCore

GROUP = "239.74.163.2"


@pytest.fixture
def port() -> int:
    """A multicast port of this test's own (SO_REUSEPORT: another run on the default port would mix in)."""
    pytest.importorskip("msgpack", reason="udp_multicast needs msgpack: pip install 'tcc-hil[multicast]'")
    p = random.randrange(40000, 60000)
    try:
        a = can.Bus(interface="udp_multicast", channel=GROUP, port=p)
        b = can.Bus(interface="udp_multicast", channel=GROUP, port=p)
    except (can.CanError, OSError) as exc:
        pytest.skip(f"udp_multicast unavailable here: cannot open {GROUP}:{p}: {exc}")
    try:
        a.send(can.Message(arbitration_id=0x7FF, data=b"probe", is_extended_id=False))
        got = b.recv(2.0)
    finally:
        a.shutdown()
        b.shutdown()
    if got is None:
        pytest.skip(f"udp_multicast unavailable here: a frame sent to {GROUP}:{p} did not reach a second socket in 2 s")
    return p


def _drain(bus: can.BusABC, want: int, timeout: float = 5.0) -> list[can.Message]:
    """Frames from ``bus`` until ``want`` arrived or ``timeout`` s passed (no timing is asserted)."""
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < want:
        msg = bus.recv(min(0.1, max(0.0, deadline - time.monotonic())))
        if msg is not None:
            out.append(msg)
        elif time.monotonic() >= deadline:
            break
    return out


def test_a_tcu_on_udp_multicast_counts_none_of_its_own_frames(contract: Contract, port: int) -> None:
    """Pass: 300 ticks of a TCU on udp_multicast: a peer receives every frame it sent, the TCU rejects
    none (before: each own frame came back as FOREIGN_TX, 336 in 300 ticks, and raised FOREIGN_COMMAND),
    and the peer's frames still reach it."""
    tcu_bus = open_bus("udp_multicast", GROUP, port=port)
    peer = open_bus("udp_multicast", GROUP, port=port)
    try:
        echo_filter = tcu_bus._multicast  # type: ignore[attr-defined]
        assert isinstance(echo_filter, OwnEchoFilter)
        core = TcuCore(TcuConfig(), contract)
        tester = Transmitter(contract, ["TESTER_REQUEST"])
        sent = 0
        heard: list[can.Message] = []
        for k in range(300):  # both sockets read every tick: a UDP receive buffer holds ~250 such frames
            now = k * 1e-3
            deliver(tcu_bus, core, now)
            frames = core.tick(now)
            send_all(tcu_bus, core, frames, now, [])
            sent += len(frames)
            if k % 100 == 0:
                peer.send(tester.frame("TESTER_REQUEST", {"SlipControlEnable": 0.0, "SlipTargetRequest": 50.0}))
            heard += _drain(peer, 10**6, timeout=0.0)
        heard += _drain(peer, sent - len(heard))
        assert len(heard) == sent  # the frames did go out on the group
        deadline = time.monotonic() + 5.0
        while echo_filter.echoes_dropped < sent and time.monotonic() < deadline:
            deliver(tcu_bus, core, 0.3)
            time.sleep(0.01)
        deliver(tcu_bus, core, 0.3)
        counts = {c.name: n for c, n in core.rx.counts.items() if n}
        print(f"udp_multicast: {sent} frames sent, {echo_filter.echoes_dropped} echoes dropped, TCU counted {counts}")
        assert echo_filter.echoes_dropped == sent  # they did come back, and were dropped before the TCU
        assert core.rx.rejected_total == 0 and core.counters.foreign_commands == 0, counts
        assert core.rx.counts[Classification.OK] == 3  # the peer's three tester frames
    finally:
        tcu_bus.shutdown()
        peer.shutdown()


class _FakeSocket:
    """The datagram handler's interface: queued datagrams out of ``recv``, sent ones recorded."""

    def __init__(self) -> None:
        self.queue: list[bytes] = []
        self.sent: list[bytes] = []

    def send(self, data: bytes, timeout: float | None = None) -> None:
        self.sent.append(data)

    def recv(self, timeout: float | None) -> tuple[bytes, Any, float] | None:
        return (self.queue.pop(0), ("host", 1), 0.0) if self.queue else None


def test_the_echo_filter_drops_each_own_datagram_once_and_drains_past_echoes() -> None:
    """Pass: echoes are dropped within one ``recv(0)`` call (a draining node does not stop at one); a copy
    lost on the way is skipped; a foreign datagram equal to an own one already echoed passes."""
    sock = _FakeSocket()
    f = OwnEchoFilter(sock, keep=3)
    for d in (b"a", b"b", b"c"):
        f.send(d)
    assert sock.sent == [b"a", b"b", b"c"]
    sock.queue = [b"a", b"c", b"x", b"a"]  # b's copy lost; then a foreign x, then a second a (foreign)
    assert f.recv(0.0) == (b"x", ("host", 1), 0.0)
    assert f.recv(0.0) == (b"a", ("host", 1), 0.0)
    assert f.recv(0.0) is None and f.echoes_dropped == 2
    for d in (b"1", b"2", b"3", b"4"):  # never read back: only the last `keep` are remembered
        f.send(d)
    sock.queue = [b"1"]
    assert f.recv(0.0) == (b"1", ("host", 1), 0.0)


def test_open_bus_refuses_a_udp_multicast_bus_it_cannot_filter(monkeypatch: pytest.MonkeyPatch) -> None:
    """A python-can whose udp_multicast bus has no datagram handler to wrap: a one-line BusError, bus closed."""
    pytest.importorskip("msgpack")
    from can.interfaces.udp_multicast import UdpMulticastBus

    closed = []

    class Bare(UdpMulticastBus):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            pass

        def shutdown(self) -> None:
            closed.append(True)

    monkeypatch.setattr(can, "Bus", lambda **kw: Bare())
    with pytest.raises(BusError, match="own frames"):
        open_bus("udp_multicast", GROUP)
    assert closed == [True]

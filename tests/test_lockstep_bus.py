"""The in-process lockstep bus (``tcc-lockstep``) as a python-can interface, and closed-loop runs on it
against python-can's ``virtual`` bus: same seed, same numbers."""

import math
import threading
import time

import can
import numpy as np
import pytest

from tcc_shared.errors import ConfigError
from tcc_tools.lockstep_bus import LockstepBus
from tcc_tools.runner import BUSES, RunSpec, run_closed_loop
from tcc_tools.study_cli import main as study_main

TIMING = {"tick_us_median", "tick_us_p99", "realtime_factor"}
"""Metrics that measure the machine, not the run."""


@pytest.fixture
def channel(request):
    return f"test-{request.node.name}-{time.monotonic_ns()}"


def _open(channel, n=2, **kwargs):
    return [can.Bus(interface="tcc-lockstep", channel=channel, **kwargs) for _ in range(n)]


def test_the_interface_is_found_by_name_through_the_entry_point(channel):
    (bus,) = _open(channel, 1)
    try:
        assert isinstance(bus, LockstepBus)
        assert "tcc-lockstep" in can.interfaces.VALID_INTERFACES
    finally:
        bus.shutdown()


def test_frames_reach_every_other_bus_in_order_as_the_same_object(channel):
    a, b, c = _open(channel, 3)
    try:
        sent = [can.Message(arbitration_id=0x100 + i, data=bytes([i]), is_extended_id=False) for i in range(5)]
        for m in sent:
            a.send(m)
        for rx in (b, c):
            got = [rx.recv(timeout=0) for _ in range(5)]
            assert all(g is m for g, m in zip(got, sent, strict=True))  # no copy
            assert rx.recv(timeout=0) is None
        assert a.recv(timeout=0) is None  # not its own frames
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_receive_own_messages(channel):
    (a,) = _open(channel, 1, receive_own_messages=True)
    try:
        m = can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False)
        a.send(m)
        assert a.recv(timeout=0) is m
    finally:
        a.shutdown()


def test_filters_act_at_the_sender_and_recv_skips_nothing(channel):
    """A filtered-out frame never enters the queue: a matching frame behind it is returned at once
    (python-can's generic recv(timeout=0) gives None at the first filtered frame)."""
    a, b = _open(channel, 2)
    try:
        b.set_filters([{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}])
        a.send(can.Message(arbitration_id=0x100, is_extended_id=False))
        a.send(can.Message(arbitration_id=0x200, is_extended_id=False))
        assert b.pending() == 1
        assert b.recv(timeout=0).arbitration_id == 0x200
        b.set_filters(None)
        a.send(can.Message(arbitration_id=0x100, is_extended_id=False))
        assert b.recv(timeout=0).arbitration_id == 0x100
    finally:
        a.shutdown()
        b.shutdown()


def test_recv_waits_for_a_frame_from_another_thread(channel):
    a, b = _open(channel, 2)
    try:
        got = []
        th = threading.Thread(target=lambda: got.append(b.recv(timeout=30.0)))
        th.start()
        time.sleep(0.05)
        m = can.Message(arbitration_id=7, is_extended_id=False)
        a.send(m)
        th.join(30.0)
        assert got == [m]
        assert b.recv(timeout=0.01) is None  # an empty queue times out
    finally:
        a.shutdown()
        b.shutdown()


def test_a_shut_down_bus_refuses_and_leaves_the_channel(channel):
    a, b = _open(channel, 2)
    b.shutdown()
    a.send(can.Message(arbitration_id=1, is_extended_id=False))  # nobody listens: no error
    with pytest.raises(can.CanOperationError):
        b.send(can.Message(arbitration_id=1, is_extended_id=False))
    with pytest.raises(can.CanOperationError):
        b.recv(timeout=0)
    (c,) = _open(channel, 1)
    try:
        a.send(can.Message(arbitration_id=2, is_extended_id=False))
        assert c.recv(timeout=0).arbitration_id == 2
    finally:
        a.shutdown()
        c.shutdown()


def test_an_unknown_bus_is_refused():
    with pytest.raises(ConfigError, match="bus"):
        run_closed_loop(RunSpec(duration=0.1), bus="socketcan")


def _same(a, b, path=""):
    """Equal, NaN equal to NaN, recursively; the first difference in the message."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), path
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), path
    else:
        assert a == b, path


@pytest.mark.parametrize(
    "spec",
    [
        RunSpec(controller="idobc", level_pct=25.0, seed=0),
        RunSpec(controller="ddobc", scenario="cruise", duration=3.0, uds=True, seed=1),
        RunSpec(controller="pi", level_pct=10.0, seed=2, duration=6.5, faults="delay"),
    ],
    ids=["thesis-idobc-25", "uds-tester", "faults"],
)
def test_both_buses_give_bit_identical_runs(tmp_path, spec):
    """Same seed on ``tcc-lockstep`` and on ``virtual``: every metric, every recorded sample and the
    trace file byte for byte (tolerance zero: both buses deliver the same frames in the same order)."""
    runs = {}
    for bus in BUSES:
        trace = tmp_path / f"{bus}.log"
        res = run_closed_loop(spec, trace=trace, bus=bus)
        runs[bus] = (res, trace.read_bytes())
    (a, trace_a), (b, trace_b) = runs.values()
    assert math.isfinite(a.metrics["engaged_at_s"])  # the loop closed: slip control was reached
    _same(
        {k: v for k, v in a.metrics.items() if k not in TIMING},
        {k: v for k, v in b.metrics.items() if k not in TIMING},
    )
    _same(a.data, b.data)
    assert len(a.data["t"]) > 1000
    assert trace_a == trace_b


def test_study_run_takes_the_bus_option(capsys):
    import json

    out = {}
    for bus in BUSES:
        assert study_main(["run", "--duration", "1.5", "--seed", "3", "--json", "--bus", bus]) == 0
        out[bus] = json.loads(capsys.readouterr().out)
    a, b = out.values()
    for k in TIMING:
        a.pop(k), b.pop(k)
    assert a == b
    with pytest.raises(SystemExit):
        study_main(["run", "--bus", "pcan"])


def test_realtime_services_close_the_loop_on_it(contract, channel):
    """The real-time scheduler in two threads on ``tcc-lockstep`` (blocking recv with a timeout, sends
    from the other thread).  Function, never timing: only that the loop closes."""
    from plant_emulator.scenario import load_scenario
    from plant_emulator.service import EmulatorConfig, EmulatorCore
    from tcc_shared.node.scheduler import RealtimeScheduler
    from tcu.service import TccState, TcuConfig, TcuCore

    tcu_bus, emu_bus = _open(channel, 2)
    tcu = TcuCore(TcuConfig(controller="pi"), contract)
    emu = EmulatorCore(EmulatorConfig(scenario=load_scenario("cruise", duration=60.0)), contract)
    scheds = [RealtimeScheduler(emu_bus, emu), RealtimeScheduler(tcu_bus, tcu)]
    threads = [threading.Thread(target=s.run, args=(60.0,), daemon=True) for s in scheds]
    for th in threads:
        th.start()
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and not (tcu.state == TccState.SLIP and emu.k > 2500):
        time.sleep(0.05)
    for s in scheds:
        s.stop.set()
    for th in threads:
        th.join(5.0)
    tcu_bus.shutdown()
    emu_bus.shutdown()
    assert tcu.state == TccState.SLIP
    assert sum(n for c, n in emu.rx.counts.items() if c.accepted) >= tcu.counters.ticks - 5

"""Logs have one epoch-anchored time base per file and correct direction markers (own frames T / Tx,
received frames R / Rx), checked by reading them back with python-can's ``can.LogReader`` (and
can-utils' ``log2asc`` where installed)."""

import itertools
import shutil
import subprocess
import sys
import time

import can
import pytest

from tcc_shared.node.bus import SIM_START_EPOCH, open_logger
from tcc_shared.node.scheduler import RealtimeScheduler
from tcc_tools.runner import RunSpec, run_closed_loop


@pytest.fixture(scope="module")
def study_traces(tmp_path_factory):
    d = tmp_path_factory.mktemp("timebase")
    paths = {}
    for suffix in (".log", ".asc", ".blf"):
        paths[suffix] = d / f"run{suffix}"
        run_closed_loop(RunSpec(controller="pi", duration=0.5), trace=paths[suffix])
    return paths


def test_study_trace_starts_at_the_stated_epoch_with_one_time_base(study_traces):
    frames = list(can.LogReader(str(study_traces[".log"])))
    assert len(frames) > 1000
    ts = [m.timestamp for m in frames]
    assert ts[0] == pytest.approx(SIM_START_EPOCH)  # simulated t = 0
    assert all(b >= a for a, b in itertools.pairwise(ts))
    assert ts[-1] - ts[0] == pytest.approx(0.5, abs=1e-6)  # simulated time, offset from the start epoch
    assert not any(m.is_rx for m in frames)  # every frame of the study trace was sent by a simulated node
    assert all(line.endswith(" T") for line in study_traces[".log"].read_text().splitlines())


def test_study_trace_asc_and_blf_are_dated_from_the_start_epoch(study_traces):
    header = study_traces[".asc"].read_text().splitlines()[:5]
    trigger = next(line for line in header if line.startswith("Begin Triggerblock"))
    assert "1970" not in trigger and "2026" in trigger, header
    asc = list(can.LogReader(str(study_traces[".asc"])))
    assert asc[0].is_rx is False and "Tx" in study_traces[".asc"].read_text().splitlines()[5]
    blf = can.BLFReader(str(study_traces[".blf"]))
    frames = list(blf)
    assert abs(blf.start_timestamp - SIM_START_EPOCH) < 86400  # header date: the start epoch's day, not 1970
    assert frames[0].timestamp == pytest.approx(SIM_START_EPOCH, abs=86400)
    assert not any(m.is_rx for m in frames)


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils' log2asc not installed")
def test_log2asc_writes_one_header_then_one_line_per_frame(study_traces, tmp_path):
    src = study_traces[".log"]
    n = len(src.read_text().splitlines())
    out = subprocess.run(["log2asc", "-I", str(src), "vcan0"], capture_output=True, text=True, check=True).stdout
    lines = out.splitlines()
    print(f"log2asc: {len(lines)} lines for {n} frames")
    assert n < len(lines) <= n + 5
    assert sum(line.startswith("date ") for line in lines) == 1


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


WALL0 = 1.8e9  # the wall clock when the loop starts (seconds since the epoch)


class _Bus:
    """Frames arrive with the interface's own timestamps: one on the epoch (as SocketCAN stamps), one on
    a clock of its own (an adapter counting from power-up, a peer's relative clock)."""

    def __init__(self, clock: _Clock) -> None:
        self.clock = clock
        self.queue = [
            can.Message(timestamp=WALL0 + 0.0004, arbitration_id=0x0C8, data=bytes(6), is_extended_id=False),
            can.Message(timestamp=12.5, arbitration_id=0x0D0, data=bytes(4), is_extended_id=False),
        ]
        for m in self.queue:
            m.is_rx = False  # as SocketCAN marks every frame from this host, e.g. on vcan0
        self.sent: list[can.Message] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.queue:
            return self.queue.pop(0)
        self.clock.t += max(timeout or 0.0, 1e-6)
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)


class _Node:
    def on_frame(self, msg: can.Message, now: float) -> None:
        pass

    def tick(self, now: float) -> list[can.Message]:
        return [can.Message(arbitration_id=0x100, data=bytes(4), is_extended_id=False)]

    def report_bus_error(self, now: float) -> None:
        pass

    def report_overruns(self, missed: int) -> None:
        pass


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_realtime_log_has_one_epoch_time_base_and_tx_rx_markers(tmp_path, suffix):
    clock = _Clock()
    path = tmp_path / f"tcu{suffix}"
    writer = open_logger(path)
    sched = RealtimeScheduler(_Bus(clock), _Node(), listeners=[writer], clock=clock, wall_clock=lambda: WALL0)  # type: ignore[arg-type]
    sched.run(duration=0.01)
    writer.stop()
    frames = list(can.LogReader(str(path)))
    assert len(frames) == 12  # 2 received + 10 ticks x 1 sent
    received = [m for m in frames if m.arbitration_id in (0x0C8, 0x0D0)]
    sent = [m for m in frames if m.arbitration_id == 0x100]
    assert all(m.is_rx for m in received) and not any(m.is_rx for m in sent)
    if suffix != ".asc":  # python-can's ASC reader returns times relative to the first frame
        assert all(WALL0 <= m.timestamp <= WALL0 + 0.011 for m in frames), [m.timestamp for m in frames]
    span = max(m.timestamp for m in frames) - min(m.timestamp for m in frames)
    assert span <= 0.011  # no gap between the two clocks
    assert sched.restamped == 1  # the frame stamped on the adapter's own clock


def test_tcu_realtime_log_over_virtual_bus_is_on_the_epoch(tmp_path):
    log = tmp_path / "tcu.log"
    before = time.time()
    r = subprocess.run(
        [sys.executable, "-m", "tcu.cli", "-i", "virtual", "--duration", "0.3", "--log", str(log)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    frames = list(can.LogReader(str(log)))
    assert frames and not any(m.is_rx for m in frames)
    ts = [m.timestamp for m in frames]
    assert all(b >= a for a, b in itertools.pairwise(ts))
    assert before - 60 < ts[0] < time.time() + 60  # epoch time, not seconds since the scheduler started

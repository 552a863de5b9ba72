"""Flood on a real SocketCAN vcan0: the TCU's acceptance filter (from the DBC, applied in the kernel)
keeps a 0x000 flood at the bus' physical maximum (~10^4 frames/s at 500 kbit/s) out of its loop.

Benchmark, not a timing assertion: the tick figures are printed (BENCHMARKS.md, "Reliability and security"); the test
asserts that the TCU ran and stopped cleanly and that none of the flood reached its receiver.
Run:  TCC_REQUIRE_VCAN=1 tools/vcan-sandbox -- .venv/bin/python -m pytest -q -m vcan tests/test_vcan_attack.py
"""

import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest

from tcc_tools.pytest_plugin import require_vcan, wait_for_frame

pytestmark = pytest.mark.vcan


require_vcan()


def _flood(stop: threading.Event, rate: float, sent: list[int]) -> None:
    """Raw AF_CAN sender of ID 0x000, 8 zero bytes, at ``rate`` frames/s (paced in 1 ms batches)."""
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.bind(("vcan0",))
    frame = struct.pack("=IB3x8s", 0x000, 8, bytes(8))
    per_ms = max(1, round(rate / 1000))
    due = time.monotonic()
    while not stop.is_set():
        for _ in range(per_ms):
            try:
                s.send(frame)
                sent[0] += 1
            except OSError:
                pass  # ENOBUFS: the queue is full, as on a saturated bus
        due += 1e-3
        time.sleep(max(0.0, due - time.monotonic()))
    s.close()


def _wait_for_first_command(timeout: float = 120.0) -> None:
    """Block until the TCU sends its first TCC_COMMAND: a SIGTERM before its handler is installed would
    kill it (exit -15) instead of stopping it."""
    from tcc_shared.contract.codec import Contract

    wait_for_frame(Contract().spec("TCC_COMMAND").frame_id, timeout=timeout)


def _run_tcu(seconds: float, rate: float) -> tuple[str, int]:
    stop = threading.Event()
    sent = [0]
    tcu = subprocess.Popen(
        [sys.executable, "-m", "tcu.cli", "--interface", "socketcan", "--channel", "vcan0", "--no-tester", "-v"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_for_first_command()  # Python start-up inside User-Mode Linux takes seconds, and varies
    flooder = threading.Thread(target=_flood, args=(stop, rate, sent), daemon=True)
    if rate > 0:
        flooder.start()
    time.sleep(seconds)
    stop.set()
    tcu.send_signal(signal.SIGTERM)
    _out, err = tcu.communicate(timeout=60)
    assert tcu.returncode == 0, err
    return err, sent[0]


def test_tick_under_a_zero_id_flood_with_the_dbc_acceptance_filter():
    base, _ = _run_tcu(4.0, 0.0)
    flood, sent = _run_tcu(4.0, 10_000.0)
    pat = re.compile(r"step median ([\d.]+) us, p99 ([\d.]+) us.*frames received (\d+), rejected (\d+)")
    b, f = pat.search(base), pat.search(flood)
    assert b and f, (base, flood)
    print(
        f"\nvcan0 tick, no flood: median {b[1]} us, p99 {b[2]} us; 0x000 flood of {sent} frames in 4 s: "
        f"median {f[1]} us, p99 {f[2]} us, frames reaching the TCU {f[3]}, rejected {f[4]}"
    )
    assert sent > 10_000
    assert int(f[4]) == 0  # none of the flood passed the kernel filter into the TCU's receiver

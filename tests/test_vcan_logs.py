"""Logs written on a real SocketCAN vcan0 replay with can-utils' canplayer: one epoch time base per file
(no giant gap between the TCU's own and the received frames) and T/R markers from the TCU's point of
view.

Run through the sandbox where the kernel has no CAN:
    TCC_REQUIRE_VCAN=1 tools/vcan-sandbox -- .venv/bin/python -m pytest -q -m vcan tests/test_vcan_logs.py
They skip without vcan0, unless TCC_REQUIRE_VCAN=1 (CI), where a missing vcan0 is a failure.
"""

import itertools
import signal
import subprocess
import sys
import time

import can
import pytest

from tcc_tools.pytest_plugin import require_vcan, wait_for_frame

pytestmark = pytest.mark.vcan


require_vcan("canplayer")

BUS = ["--interface", "socketcan", "--channel", "vcan0"]


def wait_for_id(frame_id, timeout=120.0):
    wait_for_frame(frame_id, timeout=timeout)


@pytest.fixture(scope="module")
def tcu_realtime_log(tmp_path_factory):
    """The README's two processes in real time on vcan0, the TCU writing its own --log."""
    from tcc_shared.contract.codec import Contract

    contract = Contract()
    log = tmp_path_factory.mktemp("vcanlogs") / "tcu.log"
    tcu = subprocess.Popen(
        [sys.executable, "-m", "tcu.cli", *BUS, "--log", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for_id(contract.spec("TCC_COMMAND").frame_id)
    emu = subprocess.run(
        [sys.executable, "-m", "plant_emulator.cli", *BUS, "--scenario", "cruise", "--duration", "1.5"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    time.sleep(0.3)
    tcu.send_signal(signal.SIGTERM)
    _out, err = tcu.communicate(timeout=60)
    assert emu.returncode == 0, emu.stderr
    assert tcu.returncode == 0, err
    return contract, log


def test_realtime_log_has_one_time_base_and_tcu_point_of_view_markers(tcu_realtime_log):
    contract, log = tcu_realtime_log
    frames = list(can.LogReader(str(log)))
    own = contract.tx_ids("TCU")
    sent = [m for m in frames if m.arbitration_id in own]
    received = [m for m in frames if m.arbitration_id not in own]
    assert sent and received
    assert not any(m.is_rx for m in sent), "own frames must be T"
    assert all(m.is_rx for m in received), "received frames must be R (SocketCAN marks them as from this host)"
    ts = sorted(m.timestamp for m in frames)
    gaps = [b - a for a, b in itertools.pairwise(ts)]
    print(f"tcu --log on vcan0: {len(sent)} T, {len(received)} R frames, largest gap {max(gaps) * 1e3:.1f} ms")
    assert max(gaps) < 60.0  # one time base: no 1.8e9 s jump between the scheduler's and the kernel's clock
    assert abs(ts[0] - time.time()) < 24 * 3600  # epoch time


def test_canplayer_replays_the_whole_realtime_log(tcu_realtime_log):
    _contract, log = tcu_realtime_log
    n = len(log.read_text().splitlines())
    # with two time bases in one file canplayer sent 3 of 200 frames, then slept for the 1.8e9 s jump;
    # -v prints every frame it sends.  (How many of them a candump inside User-Mode Linux then keeps is
    # the sandbox's business: measured 9594 of 10910, the rest dropped by a reader sharing one CPU.)
    r = subprocess.run(["canplayer", "-v", "-I", str(log)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    sent = [ln for ln in r.stdout.splitlines() if ln.strip()]
    print(f"canplayer -I: sent {len(sent)} of {n} frames (first: {sent[:1]}); stderr: {r.stderr.strip()[:200]}")
    assert len(sent) == n

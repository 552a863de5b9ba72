"""tcc-trace on logs written by python-can and by can-utils' candump, streaming with flat memory."""

import json
import subprocess
import sys
import tracemalloc

import can
import pytest

from tcc_tools.runner import RunSpec, run_closed_loop
from tcc_tools.trace import Inspector, frame_wire_bits, inspect_file, read_log


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("trace") / "run.log"
    result = run_closed_loop(RunSpec(controller="ddobc", level_pct=10, seed=2, duration=6.0), trace=path)
    return path, result.metrics


def test_inspect_python_can_log_reproduces_the_run_metrics(contract, run_log):
    path, metrics = run_log
    report = inspect_file(path, contract)
    assert report["metrics_source"] == "truth frames"
    for k in ("lockup_events", "rms_error_rpm", "tracking_rms_rpm", "min_slip_rpm", "isolation_ratio"):
        assert report["metrics"][k] == pytest.approx(metrics[k], rel=1e-9, abs=1e-9), k
    ids = {r["name"]: r for r in report["ids"]}
    assert ids["SPEED_SENSORS"]["count"] == 6000 and ids["SPEED_SENSORS"]["rate_hz"] == pytest.approx(1000, rel=1e-3)
    assert ids["TCC_COMMAND"]["period_ms"]["p50"] == pytest.approx(1.0, abs=0.01)
    assert all(r["crc_failures"] == 0 and r["counter_gaps"] == 0 for r in report["ids"])
    assert 0.35 < report["bus_load_production"] < 0.5


def test_candump_format_from_can_utils_and_measured_speed_fallback(contract, tmp_path):
    # lines exactly as `candump -L vcan0` prints them (no truth frames in this capture)
    from tcu.codec import Transmitter

    tx = Transmitter(contract, ["SPEED_SENSORS"])
    lines = []
    for i in range(50):
        f = tx.frame(
            "SPEED_SENSORS", {"PumpSpeed": 1500.0, "TurbineSpeed": 1460.0, "PumpSpeedValid": 1, "TurbineSpeedValid": 1}
        )
        data = bytes(f.data)
        if i == 20:
            data = bytes([data[0] ^ 0x01]) + data[1:]  # one corrupted CRC
        lines.append(f"({1700000000 + i * 0.001:.6f}) vcan0 0C8#{data.hex().upper()}")
    lines.append(f"({1700000000.06:.6f}) vcan0 7FF#DEADBEEF")
    p = tmp_path / "candump.log"
    p.write_text("\n".join(lines) + "\n")
    report = inspect_file(p, contract)
    assert report["metrics_source"].startswith("measured speeds")
    ids = {r["id"]: r for r in report["ids"]}
    assert ids["0x0C8"]["count"] == 50 and ids["0x0C8"]["crc_failures"] == 1
    assert ids["0x7FF"]["classifications"] == {"UNKNOWN_ID": 1}


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc"])
def test_other_python_can_formats(contract, run_log, tmp_path, suffix):
    path, _ = run_log
    out = tmp_path / f"copy{suffix}"
    with can.Logger(str(out)) as writer:
        for i, msg in enumerate(read_log(path)):
            if i >= 3000:
                break
            writer.on_message_received(msg)
    report = inspect_file(out, contract)
    assert report["frames"] == 3000
    assert {r["name"] for r in report["ids"]} >= {"SPEED_SENSORS", "TCC_COMMAND"}


def test_exact_stuff_bits():
    # all-zero payload: maximal stuffing; bits = 47 fixed + 64 data + stuff
    zeros = frame_wire_bits(can.Message(arbitration_id=0, data=b"\0" * 8, is_extended_id=False))
    alt = frame_wire_bits(can.Message(arbitration_id=0x555, data=b"\x55" * 8, is_extended_id=False))
    assert 111 < zeros <= 135  # never above the worst-case formula
    assert alt < zeros


def test_memory_stays_flat_with_log_length(contract, run_log, tmp_path):
    path, _ = run_log
    frames = list(read_log(path))[:10_000]

    def peak(n):
        insp = Inspector(contract)
        tracemalloc.start()
        for k in range(n):
            m = frames[k % len(frames)]
            insp.feed(
                can.Message(
                    timestamp=k * 1e-4,
                    arbitration_id=m.arbitration_id,
                    data=m.data,
                    is_extended_id=m.is_extended_id,
                    dlc=m.dlc,
                )
            )
        insp.report()
        p = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return p

    small, large = peak(2_000), peak(20_000)
    print(f"inspect peak traced memory: {small / 1e6:.2f} MB at 2e3 frames, {large / 1e6:.2f} MB at 2e4")
    assert large < 1.3 * small


def test_cli_inspect_json_and_plot(run_log, tmp_path):
    path, _ = run_log
    r = subprocess.run(
        [sys.executable, "-m", "tcc_tools.trace_cli", "inspect", str(path), "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(r.stdout)["frames"] > 20_000
    png = tmp_path / "run.png"
    subprocess.run(
        [sys.executable, "-m", "tcc_tools.trace_cli", "plot", str(path), "-o", str(png)],
        check=True,
        capture_output=True,
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000
    bad = subprocess.run(
        [sys.executable, "-m", "tcc_tools.trace_cli", "inspect", str(tmp_path / "none.log")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "does not exist" in bad.stderr

"""tcc-trace on logs written by python-can and by can-utils' candump, streaming with flat memory."""

import json
import subprocess
import sys
import tracemalloc

import can
import pytest

from tcc_tools.runner import RunSpec, run_closed_loop
from tcc_tools.trace import Inspector, TraceFilter, frame_wire_bits, inspect_file, read_log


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
    from tcc_shared.contract.codec import Transmitter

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


# -- bad files, filters, channels, FD and error frames, strict JSON --------------------------------------


def trace_cli(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "tcc_tools.trace_cli", *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def one_line_exit_2(r, needle=""):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle in lines[0], r.stderr


@pytest.fixture(scope="module")
def good_blf(tmp_path_factory, run_log):
    path, _ = run_log
    out = tmp_path_factory.mktemp("blf") / "good.blf"
    with can.Logger(str(out)) as writer:
        for i, msg in enumerate(read_log(path)):
            if i >= 20_000:
                break
            writer.on_message_received(msg)
    return out


def _bad_files(tmp_path, good_blf):
    import random

    rnd = random.Random(1)
    data = good_blf.read_bytes()
    corrupted = bytearray(data)
    corrupted[400:420] = bytes(rnd.randrange(256) for _ in range(20))
    files = {
        "empty": b"",
        "random": bytes(rnd.randrange(256) for _ in range(5000)),
        "header-plus-garbage": data[:144] + bytes(rnd.randrange(256) for _ in range(3000)),
        "corrupted": bytes(corrupted),
    }
    out = {}
    for name, content in files.items():
        p = tmp_path / f"{name}.blf"
        p.write_bytes(content)
        out[name] = p
    return out


@pytest.mark.parametrize("case", ["empty", "random", "header-plus-garbage", "corrupted"])
def test_bad_blf_is_exit_2_one_line(tmp_path, good_blf, case):
    p = _bad_files(tmp_path, good_blf)[case]
    one_line_exit_2(trace_cli("inspect", p), str(p))


def test_binary_garbage_in_text_formats_is_exit_2_one_line(tmp_path):
    for suffix in (".log", ".asc", ".trc", ".csv"):
        p = tmp_path / f"garbage{suffix}"
        p.write_bytes(bytes(range(256)) * 20)
        one_line_exit_2(trace_cli("inspect", p), str(p))


def test_truncated_blf_warns(tmp_path, good_blf, contract):
    data = good_blf.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) * 2 // 3])
    report = inspect_file(cut, contract)
    assert any("truncated" in w for w in report["warnings"]), report["warnings"]
    assert 0 < report["frames"] < 20_000
    assert not inspect_file(good_blf, contract)["warnings"]
    r = trace_cli("inspect", cut)
    assert r.returncode == 0 and "warning:" in r.stderr and "truncated" in r.stderr


def _candump(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def test_nan_timestamp_in_candump_log_is_exit_2(tmp_path):
    p = _candump(tmp_path / "nan.log", ["(1700000000.000000) vcan0 0C8#00", "(nan) vcan0 0C8#00"])
    one_line_exit_2(trace_cli("inspect", p), "non-finite timestamp")
    one_line_exit_2(trace_cli("plot", p, "-o", tmp_path / "x.png"), "non-finite timestamp")


def test_time_running_backwards_is_warned(tmp_path, contract):
    lines = [f"({1700000000 + i * 0.001:.6f}) vcan0 123#00" for i in range(10)]
    lines.insert(5, "(1699999999.500000) vcan0 123#00")
    report = inspect_file(_candump(tmp_path / "back.log", lines), contract)
    assert report["time_backwards"] == 1
    assert any("backwards" in w for w in report["warnings"])


def test_bus_load_is_per_channel_and_filters_select_frames(tmp_path, contract):
    # the same 1 kHz 8-byte frame on two channels, 1 s: each bus carries its own load, they are not added
    lines = []
    for i in range(1000):
        t = 1700000000 + i * 0.001
        lines.append(f"({t:.6f}) can0 123#5555555555555555")
        lines.append(f"({t + 0.0002:.6f}) can1 123#5555555555555555")
        if i % 10 == 0:
            lines.append(f"({t + 0.0004:.6f}) can1 456#00")
    p = _candump(tmp_path / "two.log", lines)
    report = inspect_file(p, contract)
    chans = {c["channel"]: c for c in report["channels"]}
    assert set(chans) == {"can0", "can1"} and report["bus_load"] is None
    bits = frame_wire_bits(can.Message(arbitration_id=0x123, data=b"\x55" * 8, is_extended_id=False))
    assert chans["can0"]["bus_load"] == pytest.approx(1000 * bits / 500_000 / report["duration_s"], rel=1e-9)
    assert chans["can1"]["bus_load"] > chans["can0"]["bus_load"]
    rows = {(r["channel"], r["id"]): r for r in report["ids"]}
    assert rows["can0", "0x123"]["count"] == rows["can1", "0x123"]["count"] == 1000
    assert rows["can0", "0x123"]["period_ms"]["p50"] == pytest.approx(1.0, abs=0.01)  # not merged: 1 ms, not 0.2
    only = inspect_file(
        p,
        contract,
        selection=TraceFilter(channels=frozenset({"can1"}), ids=frozenset({0x456})),
    )
    assert only["frames"] == 100 and [r["id"] for r in only["ids"]] == ["0x456"]
    r = trace_cli("inspect", p, "--channel", "can0", "--start", "0.5", "--end", "0.7", "--json")
    assert r.returncode == 0, r.stderr
    sel = json.loads(r.stdout)
    assert [c["channel"] for c in sel["channels"]] == ["can0"] and 195 <= sel["frames"] <= 202
    one_line_exit_2(trace_cli("inspect", p, "--id", "zz"), "--id")
    one_line_exit_2(trace_cli("inspect", p, "--start", "2", "--end", "1"), "--end")
    one_line_exit_2(trace_cli("inspect", p, "--channel", "can9"), "no frame matches")


def test_fd_and_error_frames_and_strict_json(tmp_path, contract):
    out = tmp_path / "fd.log"
    with can.Logger(str(out)) as w:
        for i in range(100):
            w.on_message_received(
                can.Message(
                    timestamp=1700000000 + i * 0.01,
                    arbitration_id=0x123,
                    is_extended_id=False,
                    is_fd=True,
                    bitrate_switch=True,
                    data=bytes(range(12)),
                    channel="can0",
                )
            )
        w.on_message_received(can.Message(timestamp=1700000001.0, is_error_frame=True, channel="can0"))
        w.on_message_received(
            can.Message(timestamp=1700000001.001, arbitration_id=0x123, is_extended_id=False, channel="can0")
        )
    report = inspect_file(out, contract)
    assert [r["id"] for r in report["ids"]] == ["0x123"]  # one row for 0x123, no error-frame row
    row = report["ids"][0]
    assert row["fd_frames"] == 100 and row["count"] == 101
    assert report["error_frames"] == 1 and report["channels"][0]["error_frames"] == 1
    # an FD frame with BRS occupies less time than its bits at the nominal rate
    fd = can.Message(arbitration_id=0x123, is_fd=True, bitrate_switch=True, data=bytes(12), is_extended_id=False)
    from tcc_tools.trace import fd_frame_bits, frame_wire_time

    arb, data = fd_frame_bits(fd)
    assert 25 < arb < 40 and 12 * 8 < data < 12 * 8 + 60
    assert frame_wire_time(fd, 500_000, 2_000_000) < (arb + data) / 500_000
    r = trace_cli("inspect", out, "--json")
    assert r.returncode == 0 and "NaN" not in r.stdout
    parsed = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert parsed["metrics"]["rms_error_rpm"] is None  # no speed frames: undefined is null
    text = trace_cli("inspect", out)
    assert text.returncode == 0 and "0x00000000" not in text.stdout and "[FD]" in text.stdout


def test_mf4_without_asammdf_gives_the_install_hint(tmp_path):
    pytest.importorskip("can")
    try:
        import asammdf  # noqa: F401

        pytest.skip("asammdf is installed")
    except ImportError:
        pass
    p = tmp_path / "x.mf4"
    p.write_bytes(b"MDF     4.10    ")
    one_line_exit_2(trace_cli("inspect", p), "pip install 'python-can[mf4]'")
    one_line_exit_2(trace_cli("record", "-i", "virtual", "-o", p, "--duration", "0.1"), "pip install 'python-can[mf4]'")


def test_plot_output_checked_before_any_work_and_slip_not_clipped(tmp_path, run_log):
    path, _ = run_log
    missing = tmp_path / "nope" / "x.png"
    one_line_exit_2(trace_cli("plot", path, "-o", missing), "does not exist")
    one_line_exit_2(trace_cli("plot", path, "-o", tmp_path / "x.xyz"), "unknown format")
    # checked before the trace is even read: an unreadable trace does not come first
    one_line_exit_2(trace_cli("plot", tmp_path / "none.log", "-o", tmp_path / "x.xyz"), "unknown format")
    import numpy as np

    from tcc_tools.trace import plot_trace, slip_control_window

    t = np.arange(0, 4, 0.001)
    mode = np.where(t > 1.0, 2.0, 1.0)
    slip = np.where(t < 1.0, 900.0 - 800 * t, 40.0 + 3 * np.sin(40 * t))
    data = {
        "t": t,
        "pump_rpm": 1500 + slip,
        "turbine_rpm": np.full_like(t, 1500.0),
        "enabled": np.ones_like(t),
        "target_rpm": np.full_like(t, 40.0),
        "mode": mode,
        "pressure_cmd_kpa": np.full_like(t, 150.0),
        "clutch_pressure_kpa": np.full_like(t, np.nan),
    }
    assert slip_control_window(t, mode) == pytest.approx((1.001, 3.999), abs=1e-6)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    saved = {}
    real_savefig = plt.Figure.savefig

    def capture(fig, *a, **k):
        saved["axes"] = fig.axes
        return real_savefig(fig, *a, **k)

    plt.Figure.savefig = capture
    try:
        plot_trace(data, tmp_path / "p.png")
    finally:
        plt.Figure.savefig = real_savefig
    full, zoom = saved["axes"][1], saved["axes"][2]
    assert full.get_ylim()[1] >= 900  # the 900 RPM start is shown, not clipped at 400
    assert zoom.get_xlim()[0] > 0.9 and zoom.get_ylim()[1] < 100  # zoomed on the slip-control phase


def test_record_rejects_bad_durations(tmp_path):
    for bad in ("nan", "-1", "0", "inf"):
        one_line_exit_2(trace_cli("record", "-i", "virtual", "-o", tmp_path / "r.log", "--duration", bad), "--duration")

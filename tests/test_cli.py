"""Bad input gets a one-line error naming the problem, exit status 2, no traceback."""

import json
import subprocess
import sys

import pytest

CASES = [
    (["tcu", "--interface", "nosuch"], "interface"),
    (["tcu", "--interface", "socketcan"], "--channel"),
    (["tcu", "--dbc", "/nonexistent/tcc.dbc"], "DBC file not found"),
    (["tcu", "--slip-target", "nan"], "--slip-target"),
    (["tcu", "--cylinders", "0"], "--cylinders"),
    (["tcu", "--interface", "virtual", "--log", "/nonexistent/x.log"], "folder"),
    (["plant-emulator", "--level", "nan"], "--level"),
    (["plant-emulator", "--scenario", "no-such-scenario"], "neither a built-in"),
    (["plant-emulator", "--faults", "no-such-set"], "unknown fault set"),
    (["plant-emulator", "--interface", "virtual", "--mode", "lockstep", "--faults", "loss10"], "clock a lockstep"),
    (["tcc-study", "run", "--faults", "no-such-set"], "unknown fault set"),
    (["tcc-study", "run", "--level", "inf"], "--level"),
    (["tcc-study", "run", "--mismatch", "150"], "mismatch"),
    (["tcc-study", "margins", "--pump-rpm", "100"], "--pump-rpm"),
]


def run(argv):
    module = {"tcu": "tcu.cli", "plant-emulator": "plant_emulator.cli", "tcc-study": "tcc_tools.study_cli"}[argv[0]]
    return subprocess.run(
        [sys.executable, "-m", module, *argv[1:], *(["--duration", "0.1"] if argv[0] == "tcu" else [])],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(("argv", "needle"), CASES)
def test_bad_input_is_one_line_exit_2(argv, needle):
    r = run(argv)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_malformed_scenario_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"duration": 5, "slip_target": [[0, "x"]], "slip_control": [[0, True]]}))
    r = run(["plant-emulator", "--scenario", str(bad)])
    assert r.returncode == 2 and "slip_target[0]" in r.stderr and "Traceback" not in r.stderr
    broken = tmp_path / "broken.json"
    broken.write_text("{ not json")
    r = run(["plant-emulator", "--scenario", str(broken)])
    assert r.returncode == 2 and "invalid JSON" in r.stderr


def test_study_run_prints_json_metrics():
    r = subprocess.run(
        [sys.executable, "-m", "tcc_tools.study_cli", "run", "--controller", "pi", "--duration", "5.5", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    m = json.loads(r.stdout)
    for key in (
        "controller",
        "level_pct",
        "seed",
        "duration_s",
        "lockup_events",
        "lockup_time_s",
        "coupled_time_s",
        "rms_error_rpm",
        "max_abs_error_rpm",
        "tracking_rms_rpm",
        "isolation_ratio",
        "min_slip_rpm",
        "pressure_max_kpa",
        "tick_us_median",
        "realtime_factor",
    ):
        assert key in m
    assert m["controller"] == "pi" and m["duration_s"] == 5.5


# -- tcu shell: interface hints, --version, -v transitions, the virtual-bus warning ---------------------

REPO = __import__("pathlib").Path(__file__).resolve().parent.parent


def test_no_interface_anywhere_says_how_to_give_one(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)  # no ~/.canrc
    r = subprocess.run(
        [sys.executable, "-m", "tcu.cli", "--duration", "0.1"], capture_output=True, text=True, timeout=60, env=env
    )
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "--interface" in lines[0] and "CAN_INTERFACE" in lines[0] and "config file" in lines[0]
    assert "None" not in lines[0]


def test_socketcan_without_kernel_can_hints_at_vcan():
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        pytest.skip("this kernel has CAN")
    except (OSError, AttributeError):
        pass
    r = run(["tcu", "--interface", "socketcan", "--channel", "vcan0"])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "modprobe vcan" in lines[0] and "tools/vcan-sandbox" in lines[0]


@pytest.mark.parametrize("module", ["tcu.cli", "plant_emulator.cli", "tcc_tools.trace_cli"])
def test_version(module):
    from importlib.metadata import version

    r = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and version("tcc-hil") in r.stdout, r.stdout + r.stderr


def test_bench_rejects_zero_steps():
    r = subprocess.run(
        [sys.executable, str(REPO / "tools" / "bench.py"), "--steps", "0"], capture_output=True, text=True, timeout=60
    )
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "--steps" in lines[0], r.stderr


def _closed_loop(watched, contract, seconds, emulator=True):
    """Frames between a watched TCU and the emulator core, no bus: one tick each per ms."""
    from plant_emulator.scenario import load_scenario
    from plant_emulator.service import EmulatorConfig, EmulatorCore

    emu = EmulatorCore(EmulatorConfig(scenario=load_scenario("cruise", seconds)), contract) if emulator else None
    for k in range(round(seconds / 1e-3)):
        now = k * 1e-3
        if emu is not None:
            for f in emu.tick(now):
                watched.on_frame(f, now)
        for f in watched.tick(now):
            if emu is not None:
                emu.on_frame(f, now)


def test_verbose_logs_each_state_transition_with_time_and_cause(contract, caplog):
    import logging

    from tcu.cli import WatchedTcu
    from tcu.service import TcuConfig, TcuCore

    core = TcuCore(TcuConfig(controller="pi"), contract)
    watched = WatchedTcu(core)
    with caplog.at_level(logging.INFO, logger="tcu"):
        _closed_loop(watched, contract, 2.5)
    states = [(a, b) for _t, a, b, _c in watched.transitions]
    assert ("OPEN", "ENGAGING") in states and ("ENGAGING", "SLIP") in states, states
    msgs = [r.getMessage() for r in caplog.records if r.name == "tcu"]
    assert len(msgs) == len(watched.transitions)
    assert any(m.startswith("t=") and "OPEN -> ENGAGING: slip control requested" in m for m in msgs), msgs
    assert any("ENGAGING -> SLIP: slip" in m and "RPM near the target" in m for m in msgs), msgs


def test_virtual_bus_without_sensor_frames_warns_once(contract, caplog):
    import logging

    from tcu.cli import WatchedTcu
    from tcu.service import TcuConfig, TcuCore

    watched = WatchedTcu(TcuCore(TcuConfig(), contract), warn_virtual=True, silent_after=0.5)
    with caplog.at_level(logging.WARNING, logger="tcu"):
        _closed_loop(watched, contract, 1.2, emulator=False)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "udp_multicast" in warnings[0] and "same" in warnings[0], warnings
    caplog.clear()
    heard = WatchedTcu(TcuCore(TcuConfig(), contract), warn_virtual=True, silent_after=0.5)
    with caplog.at_level(logging.WARNING, logger="tcu"):
        _closed_loop(heard, contract, 1.2)
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]


_SIGNAL_SCRIPT = """
import os, signal, sys
# a shell without job control starts background jobs with SIGINT ignored, and the child inherits that:
# restore Python's own handler, as a terminal's Ctrl-C finds it
signal.signal(signal.SIGINT, signal.default_int_handler)
import plant_emulator.cli as cli
real = cli.deliver
def deliver(*a, **k):  # the signal arrives while the emulator waits for its TCU
    os.kill(os.getpid(), signal.SIG{sig})
    return real(*a, **k)
cli.deliver = deliver
sys.exit(cli.main(["-i", "virtual", "--mode", "lockstep", "--log", sys.argv[1]]))
"""


@pytest.mark.parametrize("sig", ["TERM", "INT"])
def test_lockstep_emulator_stops_cleanly_on_sigterm_and_sigint(tmp_path, sig):
    log = tmp_path / "emu.log"
    r = subprocess.run(
        [sys.executable, "-c", _SIGNAL_SCRIPT.format(sig=sig), str(log)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr
    assert log.exists()  # the log was closed in order


def test_study_run_names_what_drove_the_safe_state(capsys):
    """A run that ends in FAIL_SAFE says so and why, in the text and in the JSON (``failsafe_causes``)."""
    from tcc_tools.study_cli import main as study_main

    assert study_main(["run", "--faults", "sensor-stop", "--duration", "7.5"]) == 0
    assert "failsafe_entries     1 (clutch released; causes: SENSOR_INVALID 1)" in capsys.readouterr().out
    assert study_main(["run", "--faults", "sensor-stop", "--duration", "7.5", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["failsafe_entries"] == 1 and m["failsafe_causes"] == {"SENSOR_INVALID": 1}
    assert study_main(["run", "--duration", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["failsafe_causes"] == {}
